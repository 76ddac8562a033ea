"""The exploration loop's HDF5 record, crash safety and exact resume."""

import json

import h5py
import numpy as np
import pytest

from lssm_cli.errors import DatasetError, UsageError
from lssm_cli.explore.explorers import EG_TIE_TOL, first_best
from lssm_cli.explore.grid import parse_grid
from lssm_cli.explore.run import ExplorationRun, ExploreConfig, read_config, run_to_file, start_or_resume, summarise

# small, stochastic (action noise) and with a prison state, so every RNG path is used
TINY = """\
name: tiny
action-noise: up=0.2 left=0.4
######
#S..L#
#....#
#....#
######
"""


@pytest.fixture
def world():
    return parse_grid(TINY)


def _records(path):
    with h5py.File(path, "r") as f:
        return {k: f[k][()] for k in ("states", "actions", "next_states", "resets", "scores", "decision_steps", "choices")}


def test_run_file_holds_visits_actions_counts_scores_and_config(tmp_path, world):
    cfg = ExploreConfig(criterion="eg", horizon=2, steps=120, seed=4)
    run = ExplorationRun(world, cfg, layout_path="tiny.txt")
    run_to_file(run, tmp_path / "r.h5")
    with h5py.File(tmp_path / "r.h5", "r") as f:
        a = f.attrs
        assert a["format"] == "lssm-explore" and a["format_version"] == 1
        assert a["criterion"] == "eg" and a["horizon"] == 2 and a["seed"] == 4 and a["samples_used"] == 10
        assert bool(a["complete"]) and a["completed_steps"] == 120 and a["log_base"] == "e"
        assert json.loads(a["config"])["steps"] == 120 and a["layout"] == TINY
        visits, counts = f["visits"][()], f["counts"][()]
        states, actions, nxt = f["states"][()], f["actions"][()], f["next_states"][()]
        assert visits.sum() == 120 and visits[world.start] >= 1 and counts.sum() == 120
        np.testing.assert_array_equal(visits, np.bincount(states, minlength=world.num_states))
        assert counts[states[0], actions[0], nxt[0]] >= 1
        assert f["scores"].shape == (120, 5) and f["candidates"].shape == (5, 1)
        # ties to the first; EG's gains within EG_TIE_TOL tie (step 1: right and down, equal by
        # the map's symmetry, differ by 1e-16 in rounding)
        assert [first_best(row, EG_TIE_TOL) for row in f["scores"][()]] == list(f["choices"][()])
        assert f["cells"].shape == (world.num_states, 2) and f["lava"][()].sum() == 1
        assert f["reference_ig/visits"][()].sum() == 120  # lava map: the IG reference run
        resets = f["resets"][()]
        assert resets.sum() == visits[world.lava].sum()  # one step in lava, then a reset
        assert np.all(nxt[resets] == states[resets])  # observed as lava -> lava
    assert read_config(tmp_path / "r.h5") == cfg
    s = summarise(run, tmp_path / "r.h5")
    assert s["visits"] == visits.tolist() and s["lava"]["ratio_vs_ig"] is not None


def _uninterrupted(world, cfg):
    run = ExplorationRun(world, cfg)
    run.advance()
    return run


@pytest.mark.parametrize(
    "criterion, horizon, extra",
    [
        ("eg", 1, {}),
        ("eg", 2, {}),
        ("eg", 2, {"sequences": True}),
        ("eg", 2, {"warm_start": True}),
        ("ig", 1, {}),
        ("novelty", 1, {}),
        ("surprise", 1, {}),
    ],
)
def test_interrupt_mid_step_then_resume_is_exact(tmp_path, world, criterion, horizon, extra):
    cfg = ExploreConfig(criterion=criterion, horizon=horizon, steps=90, seed=7, **extra)
    ref = _uninterrupted(world, cfg)
    out = tmp_path / "r.h5"
    run = ExplorationRun(world, cfg)
    real_step, calls = run.env.step, [0]

    def flaky_step(a):  # raise inside step 41, after the decision consumed random numbers
        calls[0] += 1
        if calls[0] == 41:
            raise KeyboardInterrupt
        return real_step(a)

    run.env.step = flaky_step
    with pytest.raises(KeyboardInterrupt):
        run_to_file(run, out)
    with h5py.File(out, "r") as f:
        assert not f.attrs["complete"] and f.attrs["completed_steps"] == 40
    resumed = start_or_resume(world, cfg, out, resume=True)
    assert resumed.t == 40
    run_to_file(resumed, out)
    got = _records(out)
    for k in ("states", "actions", "next_states", "resets"):
        np.testing.assert_array_equal(got[k], getattr(ref, k), err_msg=k)
    for k in ("scores", "decision_steps", "choices"):
        np.testing.assert_array_equal(got[k], getattr(ref, k)[: ref.decisions], err_msg=k)


def test_interrupt_between_steps_and_extend_with_more_steps(tmp_path, world):
    cfg = ExploreConfig(criterion="eg", horizon=1, steps=150, seed=3)
    ref = _uninterrupted(world, cfg)
    out = tmp_path / "r.h5"
    run = ExplorationRun(world, ExploreConfig(criterion="eg", horizon=1, steps=60, seed=3))

    def stop_at_25(done, total, rate):
        if done == 25:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run.advance(on_progress=stop_at_25, checkpoint=lambda: run.save(out), checkpoint_every=0.0, progress_every=0.0)
    run.save(out)
    r2 = start_or_resume(world, ExploreConfig(criterion="eg", horizon=1, steps=60, seed=3), out, resume=True)
    run_to_file(r2, out)
    r3 = start_or_resume(world, cfg, out, resume=True)  # a longer budget continues the same rollout
    assert r3.t == 60 and r3.reference_ig_visits is None
    run_to_file(r3, out)
    np.testing.assert_array_equal(_records(out)["actions"], ref.actions)
    np.testing.assert_array_equal(_records(out)["scores"], ref.scores)


def test_resume_refuses_other_settings_or_layouts(tmp_path, world):
    out = tmp_path / "r.h5"
    run_to_file(ExplorationRun(world, ExploreConfig(criterion="ig", steps=20, seed=1)), out)
    with pytest.raises(UsageError, match="criterion='ig'"):
        start_or_resume(world, ExploreConfig(criterion="eg", steps=30, seed=1), out, resume=True)
    with pytest.raises(UsageError, match="seed=1"):
        start_or_resume(world, ExploreConfig(criterion="ig", steps=30, seed=2), out, resume=True)
    other = parse_grid(TINY.replace("#....#\n######", "#...L#\n######"))
    with pytest.raises(UsageError, match="another layout"):
        start_or_resume(other, ExploreConfig(criterion="ig", steps=30, seed=1), out, resume=True)
    with pytest.raises(UsageError, match="below"):
        start_or_resume(world, ExploreConfig(criterion="ig", steps=10, seed=1), out, resume=True)
    bad = tmp_path / "bad.h5"
    with h5py.File(bad, "w") as f:
        f["x"] = 1
    with pytest.raises(DatasetError, match="not an lssm exploration run"):
        ExplorationRun.load(bad)


def test_warm_start_runs_and_records_its_setting(tmp_path, world):
    cfg = ExploreConfig(criterion="eg", horizon=2, steps=40, seed=0, warm_start=True)
    run = ExplorationRun(world, cfg)
    run.advance()
    assert run.visit_counts().sum() == 40
    with pytest.raises(UsageError, match="warm_start applies to criterion eg only"):
        ExploreConfig.of(criterion="ig", warm_start=True)
