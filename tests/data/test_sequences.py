"""Reading datasets into model sequences: episodes with NaN or Inf values."""

import numpy as np
import pytest

from lssm_cli.data.sequences import Sequences
from lssm_cli.errors import NonFiniteDataError, UsageError


@pytest.fixture
def poisoned(tmp_path, write_dataset, poison):
    """A 5-episode dataset whose episodes 1 (NaN observation) and 3 (Inf reward) are bad."""
    path = write_dataset(tmp_path / "d.h5", episodes=5, steps=6)
    return poison(path, {"episode_1/observations/joint_angles": ((2, 0), np.nan), "episode_3/rewards": (5, np.inf)})


def test_bad_samples_are_an_error_by_default(poisoned):
    with pytest.raises(NonFiniteDataError, match="episode 1: observations/joint_angles holds nan at step 2"):
        Sequences.from_datasets([poisoned])


def test_drop_leaves_out_the_bad_episodes_and_counts_them(poisoned, write_dataset, tmp_path):
    seqs = Sequences.from_datasets([poisoned], on_bad_sample="drop", keep_raw=True)
    assert len(seqs) == 3 and seqs.dropped == 2 and seqs.ids == [0, 1, 2]
    assert [e.id for e in seqs.raw] == [0, 2, 4]
    assert all(np.isfinite(x).all() for x in seqs.x) and all(np.isfinite(r).all() for r in seqs.r)
    clean = Sequences.from_datasets([write_dataset(tmp_path / "c.h5", episodes=5, steps=6)], on_bad_sample="drop")
    assert clean.dropped == 0 and len(clean) == 5
    with pytest.raises(UsageError, match="renumbered"):
        seqs.extend_from(poisoned)


def test_unknown_choice_is_a_usage_error(poisoned):
    with pytest.raises(UsageError, match="on_bad_sample"):
        Sequences.from_datasets([poisoned], on_bad_sample="skip")


def _spans_walking_every_episode(data, rng, batch_size, length):
    """``Sequences.sample_spans`` as it was, walking the episodes at every call (reference)."""
    length = max(1, min(length, max(len(u) for u in data.u)))
    counts = np.array([max(len(u) - length + 1, 0) for u in data.u], dtype=float)
    eps = rng.choice(len(data.u), size=batch_size, p=counts / counts.sum())
    return eps, [int(rng.integers(0, counts[e])) for e in eps], length


def test_sampled_spans_are_the_same_with_the_lengths_kept_and_after_episodes_are_added(tmp_path, panda_config, make_episode):
    from lssm_cli.data.store import DatasetWriter

    rng = np.random.default_rng(0)
    path = tmp_path / "d.h5"
    header = {"robot_config": panda_config, "env_id": "lssm/PandaReach-v0", "policy": "random"}
    with DatasetWriter(path, **header) as w:
        for n in (5, 12, 8):
            w.add(make_episode(panda_config, n, rng))
    data = Sequences.from_datasets([path])
    for grow in (False, True):
        if grow:
            with DatasetWriter(path, **header, mode="append") as w:
                w.add(make_episode(panda_config, 30, rng))
            assert data.extend_from(path) == 1
        for length in (4, 10, 40):
            a, b = np.random.default_rng(length), np.random.default_rng(length)
            got, ref = data.sample_spans(a, 6, length), _spans_walking_every_episode(data, b, 6, length)
            assert np.array_equal(got[0], ref[0]) and got[1:] == ref[1:]
    assert data.window_length(40) == 30
