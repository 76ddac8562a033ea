import json

import pytest
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.data import read_header

runner = CliRunner()
SETTINGS = ["--set", "loop.initial_steps=100", "--set", "loop.collect_steps=20", "--set", "loop.iterations=10",
            "--set", "loop.initial_model_steps=20", "--set", "loop.eval_every=40", "--set", "loop.eval_episodes=2"]


def test_train_loop_runs_and_resumes(tmp_path):
    out = tmp_path / "run"
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--env-steps", "140", "-q", "--json", *SETTINGS])
    assert r.exit_code == 0, r.output
    last = json.loads(r.stdout)
    assert last["env_steps"] == 140 and "eval_return_mean" in last
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    loop_lines = [x for x in lines if "cycle" in x]  # model and policy fits log beside them
    assert [x["env_steps"] for x in loop_lines] == [100, 120, 140]
    h = read_header(out / "data.h5")
    assert [c["policy"] for c in h.collections] == ["random", "mbac", "mbac"]
    # a second call with a larger budget resumes from the files, keeping the settings
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--env-steps", "160", "-q", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["env_steps"] == 160
    assert read_header(out / "data.h5").total_steps == 160
    assert json.loads((out / "loop.json").read_text())["params"]["collect_steps"] == 20


def _records(out):
    return [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]


def test_reruns_and_resumes_log_each_cycle_and_step_once_and_a_locked_run_is_refused(tmp_path, lock_holder):
    out = tmp_path / "run"
    args = ["train", "--env", "point-mass", "--out", str(out), "-q", "--json"]
    r = runner.invoke(app, [*args, "--env-steps", "100", *SETTINGS])
    assert r.exit_code == 0, r.output
    last = json.loads(r.stdout)
    before = _records(out)
    r = runner.invoke(app, args)  # the budget is reached: nothing to do, nothing logged
    same = lambda a, b: {k: v for k, v in a.items() if k != "seconds"} == {k: v for k, v in b.items() if k != "seconds"}  # noqa: E731
    assert r.exit_code == 0 and same(json.loads(r.stdout), last), r.output
    assert _records(out) == before
    # as if killed after logging the last cycle but before saving that it did: logged again, once
    state = json.loads((out / "loop.json").read_text())
    del state["logged"]
    (out / "loop.json").write_text(json.dumps(state))
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    cycles = [x["cycle"] for x in _records(out) if "cycle" in x]
    assert cycles == [0]
    for name in ("model.ckpt", "policy.ckpt"):
        steps = [x["step"] for x in _records(out) if x.get("checkpoint") == name]
        assert len(steps) == len(set(steps)) and steps == sorted(steps), (name, steps)
    lock_holder(out)
    r = runner.invoke(app, args)
    assert r.exit_code == 1 and r.output.strip() == f"error: another lssm process is writing {out}", r.output


def test_train_refuses_new_settings_on_resume_and_finishes_a_killed_collection(tmp_path):
    out = tmp_path / "run"
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--env-steps", "120", "-q", *SETTINGS])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--set", "loop.iterations=5"])
    assert r.exit_code == 2 and "own settings" in r.output
    # as if killed in the middle of the next collection: loop.json says where it was going
    state = json.loads((out / "loop.json").read_text())
    episodes = read_header(out / "data.h5").total_episodes
    state["collect_until"] = episodes + 1
    state["params"]["env_steps"] = 160
    (out / "loop.json").write_text(json.dumps(state))
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "-q", "--json"])
    assert r.exit_code == 0, r.output
    state = json.loads((out / "loop.json").read_text())
    assert state["collect_until"] is None and state["cycle"] >= 2
    assert read_header(out / "data.h5").total_steps == 160


def test_train_fits_on_a_replay_buffer_of_the_latest_steps(tmp_path):
    from lssm_cli.data.sequences import Sequences
    from lssm_cli.models.checkpoint import read_checkpoint

    out = tmp_path / "run"
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--env-steps", "140", "-q",
                            *SETTINGS, "--set", "loop.buffer_capacity=60"])
    assert r.exit_code == 0, r.output
    seqs = Sequences.from_datasets([out / "data.h5"])
    meta = read_checkpoint(out / "model.ckpt").meta  # the last fit ran on the final dataset
    buffer = seqs.latest(60)
    assert len(buffer) < len(seqs) and buffer.num_steps <= 60
    assert meta.train_episodes + meta.val_episodes == len(buffer)


def test_train_passes_policy_settings_and_refuses_bad_ones(tmp_path):
    from lssm_cli.models.checkpoint import read_checkpoint

    out = tmp_path / "run"
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--env-steps", "100", "-q",
                            *SETTINGS, "--set", "mbac.horizon=3", "--set", "mbac.gamma=0.9"])
    assert r.exit_code == 0, r.output
    params = read_checkpoint(out / "policy.ckpt").meta.params
    assert params["horizon"] == 3 and params["gamma"] == 0.9
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(tmp_path / "bad"), "--env-steps", "100",
                            *SETTINGS, "--set", "mbac.horizon=0"])
    assert r.exit_code == 2 and "horizon" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "bad" / "data.h5").exists()


@pytest.mark.slow
def test_train_on_drone_sim_starts_from_pid_flights_and_reads_through_a_config(tmp_path):
    from pathlib import Path

    from lssm_cli.models.checkpoint import read_checkpoint

    out = tmp_path / "run"
    mocap = Path(__file__).resolve().parents[2] / "examples" / "robots" / "drone-mocap.yaml"
    r = runner.invoke(app, ["train", "--env", "drone-sim", "--out", str(out), "--env-steps", "1600", "-q",
                            "--set", "loop.initial_steps=800", "--set", "loop.initial_policy=pid", "--set", f"loop.robot={mocap}",
                            "--set", "loop.iterations=3", "--set", "loop.initial_model_steps=3", "--set", "loop.eval_every=100000",
                            "--set", "loop.eval_episodes=1", "--set", "model.z_dim=4"])
    assert r.exit_code == 0, r.output
    h = read_header(out / "data.h5")
    assert [c["policy"] for c in h.collections] == ["pid", "mbac"] and h.total_steps == 2 * 833
    meta = read_checkpoint(out / "model.ckpt").meta
    assert meta.robot.name == "drone-mocap" and meta.fit_config["params"]["z_dim"] == 4
    assert read_checkpoint(out / "policy.ckpt").meta.params["prev_actions"] == 2


def test_train_keeps_to_its_budget_and_ends_with_a_summary(tmp_path):
    """The last collection takes only what the budget has left (whole 20-step episodes):
    120 asked, 120 run (before: 140, a full 40-step collection); a budget below the initial
    dataset caps that too."""
    out = tmp_path / "run"
    settings = [s.replace("loop.collect_steps=20", "loop.collect_steps=40") for s in SETTINGS]
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--env-steps", "120", *settings])
    assert r.exit_code == 0, r.output
    assert read_header(out / "data.h5").total_steps == 120
    summary = r.stderr.strip().splitlines()[-1]
    assert summary.startswith("train on lssm/PointMass-v0: 120 env steps of 120 after cycle 1") and str(out) in summary
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(tmp_path / "small"), "--env-steps", "60", "-q", "--json", *settings])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["env_steps"] == 60 and s["budget"] == 60 and s["cycle"] == 0 and "eval_return_mean" in s
    assert s["files"]["model"] == str(tmp_path / "small" / "model.ckpt") and s["seconds"] > 0
    assert read_header(tmp_path / "small" / "data.h5").total_steps == 60


def test_run_loop_reports_progress_from_the_start(tmp_path):
    from lssm_cli.run.loop import LoopParams, run_loop

    seen = []
    params = LoopParams(env_steps=100, initial_steps=100, collect_steps=20, iterations=5, initial_model_steps=10,
                        eval_every=100, eval_episodes=2)
    run_loop("point-mass", tmp_path / "run", params, on_progress=lambda phase, done, total: seen.append((phase, done, total)))
    assert seen[0] == ("collect (random policy)", 1, 5) and ("collect (random policy)", 5, 5) in seen
    assert ("cycle 0: fit model", 15, 15) in seen and ("cycle 0: fit policy", 5, 5) in seen
    assert ("cycle 0: evaluate", 2, 2) in seen


def test_one_env_and_the_collection_policy_shared_give_the_same_run(tmp_path, monkeypatch):
    """The loop builds one env for every collection and evaluation and hands collection the
    policy it loaded for the dataset header: the same data and metrics as building both
    afresh for each collection (the loop before)."""
    import numpy as np

    from lssm_cli.data.store import load_episodes
    from lssm_cli.run import loop
    from lssm_cli.run.collect import collect

    from lssm_cli.run import collect as collect_module

    params = loop.LoopParams(env_steps=140, initial_steps=100, collect_steps=20, iterations=10, initial_model_steps=20,
                             eval_every=20, eval_episodes=2)
    built = []
    for module in (loop, collect_module):
        monkeypatch.setattr(module, "make_env", lambda *a, _make=module.make_env, **k: built.append(a) or _make(*a, **k))
    loop.run_loop("point-mass", tmp_path / "shared", params)
    assert len(built) == 1  # before: one to probe, one to evaluate, one per collection
    monkeypatch.undo()
    monkeypatch.setattr(loop, "collect", lambda *a, env=None, policy=None, **k: collect(*a, **k))  # build afresh
    loop.run_loop("point-mass", tmp_path / "fresh", params)
    strip = [{k: v for k, v in r.items() if k not in ("time", "seconds", "steps_per_s")}
             for r in _records(tmp_path / "shared") if "cycle" in r]
    assert strip == [{k: v for k, v in r.items() if k not in ("time", "seconds", "steps_per_s")}
                     for r in _records(tmp_path / "fresh") if "cycle" in r]
    assert sum("eval_return_mean" in r for r in strip) >= 3
    shared, fresh = load_episodes(tmp_path / "shared" / "data.h5"), load_episodes(tmp_path / "fresh" / "data.h5")
    assert len(shared) == len(fresh) == 7
    for a, b in zip(shared, fresh):
        for k in a.observations:
            np.testing.assert_array_equal(a.observations[k], b.observations[k])
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)


def test_the_loop_collects_through_the_planner_it_is_given(tmp_path):
    """``loop.collect_policy.planner=mppi``: the learned policy's collections plan every
    action in the model (recorded with the data); the random start is unchanged."""
    from lssm_cli.data.store import read_header
    from lssm_cli.run import loop

    settings = {"planner": "mppi", "planner_settings": {"samples": 8, "policy_samples": 2, "elites": 4, "iterations": 1}}
    params = loop.LoopParams(env_steps=80, initial_steps=60, collect_steps=20, iterations=5, initial_model_steps=10,
                             eval_every=1000, eval_episodes=1, collect_policy=settings)
    loop.run_loop("point-mass", tmp_path / "run", params)
    runs = read_header(tmp_path / "run" / "data.h5").collections
    assert [r["policy"] for r in runs] == ["random", "mbac"]
    assert runs[1]["params"]["planner"]["name"] == "mppi" and runs[1]["params"]["planner"]["samples"] == 8
    assert "planner" not in runs[0]["params"]


def test_a_resumed_run_keeps_the_mbac_settings_it_started_with(tmp_path, monkeypatch):
    """loop.json pins the resolved MBAC settings: a preset changed by a later release (here
    the small preset's horizon) does not change a run resumed after it."""
    from lssm_cli.config import presets

    out = tmp_path / "run"
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--env-steps", "100", "-q", *SETTINGS])
    assert r.exit_code == 0, r.output
    state = json.loads((out / "loop.json").read_text())
    assert state["params"]["policy"]["horizon"] == presets.MBAC_PRESETS["small"]["horizon"] == state["config"]["mbac"]["horizon"]
    monkeypatch.setitem(presets.MBAC_PRESETS, "small", {**presets.MBAC_PRESETS["small"], "horizon": 2})
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--env-steps", "120", "-q"])
    assert r.exit_code == 0, r.output
    state = json.loads((out / "loop.json").read_text())
    assert state["config"]["mbac"]["horizon"] == state["params"]["policy"]["horizon"] != 2
