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
