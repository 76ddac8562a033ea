"""End-to-end: `lssm fit-policy` (MBAC), `lssm evaluate POLICY --env`, `lssm collect --policy`."""

import json

import pytest
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.data import load_episodes, read_header

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    d = tmp_path_factory.mktemp("pipe")
    assert invoke("collect", "--env", "point-mass", "-n", 20, "--out", d / "d.h5", "--seed", 0, "-q").exit_code == 0
    assert invoke("fit-model", d / "d.h5", "--out", d / "m.ckpt", "--steps", 30, "-q").exit_code == 0
    r = invoke("fit-policy", d / "m.ckpt", "--data", d / "d.h5", "--out", d / "p.ckpt", "--steps", 20, "--set", "mbac.log_every=10", "--json")
    assert r.exit_code == 0, r.output
    return d, json.loads(r.stdout)


def test_fit_policy_summary(pipeline):
    d, summary = pipeline
    assert summary["steps"] == 20 and summary["algo"] == "mbac" and "imagined_return" in summary
    info = json.loads(invoke("info", d / "p.ckpt", "--json").stdout)
    assert info["kind"] == "mbac-policy" and info["step"] == 20


def test_evaluate_policy_and_scripted_baseline(pipeline):
    d, _ = pipeline
    r = invoke("evaluate", d / "p.ckpt", "--episodes", 3, "--seed", 4, "--json")
    assert r.exit_code == 0, r.output
    m = json.loads(r.stdout)
    assert m["env"] == "lssm/PointMass-v0" and len(m["returns"]) == 3 and "return_mean" in m
    assert 0 <= m["success"]["rate"] <= 1 and m["final_position_error_cm"]["mean"] >= 0
    again = json.loads(invoke("evaluate", d / "p.ckpt", "--episodes", 3, "--seed", 4, "--json").stdout)
    assert again["returns"] == m["returns"], "evaluation seeds must fix the episodes"
    rnd = invoke("evaluate", "random", "--env", "point-mass", "--episodes", 3, "--seed", 4, "--json")
    assert rnd.exit_code == 0 and len(json.loads(rnd.stdout)["returns"]) == 3
    assert invoke("evaluate", "random", "--episodes", 3).exit_code == 2


def test_collect_with_the_learned_policy(pipeline):
    d, _ = pipeline
    out = d / "more.h5"
    r = invoke("collect", "--env", "point-mass", "--policy", d / "p.ckpt", "-n", 2, "--workers", 2, "--out", out, "--seed", 1, "--json")
    assert r.exit_code == 0, r.output
    h = read_header(out)
    assert h.collection_policy == "mbac" and h.collection_policy_params["checkpoint"] == str(d / "p.ckpt")
    assert all(abs(e.actions).max() <= 1.0 for e in load_episodes(out))
    # appending learned-policy episodes to the training data, as a cron job would
    r = invoke("collect", "--env", "point-mass", "--policy", d / "p.ckpt", "-n", 1, "--out", d / "d.h5", "--append", "-q")
    assert r.exit_code == 0, r.output
    assert read_header(d / "d.h5").total_episodes == 21


def test_collect_plans_with_mppi_repeatably_and_records_the_planner(pipeline, tmp_path):
    d, _ = pipeline
    plan = ["--set", "policy.planner=mppi", "--set", 'policy.planner_settings={"samples": 8, "policy_samples": 2, "elites": 4, "iterations": 1}']

    def run(name, *extra):
        r = invoke("collect", "--env", "point-mass", "--policy", d / "p.ckpt", "-n", 2, "--out", tmp_path / name, "--seed", 3, "-q", *extra)
        assert r.exit_code == 0, r.output
        return [e.actions for e in load_episodes(tmp_path / name)]

    planned, again, pooled, plain = run("a.h5", *plan), run("b.h5", *plan), run("c.h5", "--workers", 2, *plan), run("d.h5")
    assert all((x == y).all() and (x == z).all() for x, y, z in zip(planned, again, pooled))  # seeded from (seed, i)
    assert any((x != y).any() for x, y in zip(planned, plain))  # the planner chose other actions than the policy
    params = read_header(tmp_path / "a.h5").collection_policy_params
    assert params["planner"]["name"] == "mppi" and params["planner"]["samples"] == 8
    bad = invoke("collect", "--env", "point-mass", "--policy", d / "p.ckpt", "-n", 1, "--out", tmp_path / "e.h5",
                 "--set", 'policy.planner_settings={"sample": 8}')
    assert bad.exit_code == 2 and "sample" in bad.stderr and bad.stderr.count("\n") == 1


@pytest.mark.parametrize("args, message", [
    (["--critic", "both"], "--critic"),
    (["--set", "mbac.horizon=0"], "--set mbac.horizon=0: Input should be greater than or equal to 1"),
    (["--algo", "ppo"], "unknown --algo"),
])
def test_fit_policy_usage_errors(pipeline, tmp_path, args, message):
    d, _ = pipeline
    r = invoke("fit-policy", d / "m.ckpt", "--data", d / "d.h5", "--out", tmp_path / "x.ckpt", "--steps", 2, *args)
    assert r.exit_code == 2 and message in r.output, r.output
    assert not (tmp_path / "x.ckpt").exists()


def test_outputs_that_are_inputs_are_refused(pipeline, tmp_path):
    d, _ = pipeline
    before = {p: p.read_bytes() for p in (d / "d.h5", d / "m.ckpt", d / "p.ckpt")}
    for out in (d / "d.h5", d / "m.ckpt"):
        for flag in ("--overwrite", "--resume"):
            r = invoke("fit-policy", d / "m.ckpt", "--data", d / "d.h5", "--out", out, "--steps", 2, flag)
            assert r.exit_code == 2 and "is also an input of this command" in r.output, r.output
    r = invoke("collect", "--env", "point-mass", "--policy", d / "p.ckpt", "-n", 1, "--out", d / "p.ckpt", "--overwrite")
    assert r.exit_code == 2 and "is also an input" in r.output, r.output
    r = invoke("evaluate", d / "m.ckpt", "--data", d / "d.h5", "--plots", d / "d.h5")
    assert r.exit_code == 2 and "is also an input" in r.output, r.output
    (tmp_path / "taken.png").write_bytes(b"png")
    r = invoke("evaluate", d / "p.ckpt", "--episodes", 1, "--plots", tmp_path / "taken.png")
    assert r.exit_code == 2 and "is a file, not a directory" in r.output and len(r.output.strip().splitlines()) == 1
    assert {p: p.read_bytes() for p in before} == before


def test_fit_policy_resume_without_a_checkpoint_starts_a_fresh_fit(pipeline, tmp_path):
    d, _ = pipeline
    out = tmp_path / "q.ckpt"
    r = invoke("fit-policy", "--data", d / "d.h5", "--out", out, "--resume", "--steps", 2)
    assert r.exit_code == 2 and "give the model checkpoint to start one" in r.output
    r = invoke("fit-policy", d / "m.ckpt", "--data", d / "d.h5", "--out", out, "--resume", "--steps", 2, "--json")
    assert r.exit_code == 0, r.output
    assert "no policy checkpoint yet; starting a fresh fit" in " ".join(r.stderr.split())
    assert json.loads(r.stdout)["steps"] == 2
    r = invoke("fit-policy", d / "m.ckpt", "--data", d / "d.h5", "--out", out, "--resume", "--steps", 4, "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["resumed_from"] == 2, r.output


@pytest.mark.slow
def test_fit_policy_resume_after_sigkill_goes_on_from_the_last_checkpoint(pipeline, tmp_path, kill_once_saved):
    """Kill a real `lssm fit-policy` mid-run: the checkpoint left loads, --resume goes on from
    it to the same weights whatever ran before in the process (MBAC reseeds its random
    streams from (seed, step) on resume), and each step is logged once."""
    import shutil

    import torch

    from lssm_cli.models.checkpoint import read_checkpoint

    d, _ = pipeline
    out, copy = tmp_path / "killed" / "p.ckpt", tmp_path / "copy" / "p.ckpt"
    out.parent.mkdir()
    copy.parent.mkdir()
    last = kill_once_saved(["fit-policy", d / "m.ckpt", "--data", d / "d.h5", "--out", out, "--steps", 100000,
                            "--set", "mbac.checkpoint_every=5", "--set", "mbac.log_every=2", "-q"], out, 10)
    assert last >= 10 and last % 5 == 0
    shutil.copy(out, copy)
    for path in (out, copy):
        torch.rand(7)  # another state of torch's global generator for each
        r = invoke("fit-policy", "--data", d / "d.h5", "--out", path, "--resume", "--steps", last + 5, "--json")
        assert r.exit_code == 0 and json.loads(r.stdout)["resumed_from"] == last, r.output
    a, b = read_checkpoint(out).model_state, read_checkpoint(copy).model_state
    assert all(torch.equal(a[k], b[k]) for k in b), "the resumed fit depends on more than its checkpoint"
    steps = [json.loads(line)["step"] for line in (out.parent / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted({*range(2, last + 5, 2), last + 5}), "steps logged after the checkpoint were logged twice"
    assert not [q for q in out.parent.iterdir() if q.name.endswith(".tmp")], "stale temp file left"


def test_collect_refuses_a_model_checkpoint_as_policy(pipeline, tmp_path):
    d, _ = pipeline
    r = invoke("collect", "--env", "point-mass", "--policy", d / "m.ckpt", "-n", 1, "--out", tmp_path / "x.h5")
    assert r.exit_code == 2 and "not a policy" in r.output


def test_sac_baseline_fits_evaluates_and_collects(tmp_path):
    pytest.importorskip("stable_baselines3")
    import torch

    torch.set_num_threads(1)
    out = tmp_path / "sac"
    r = invoke("fit-policy", "--algo", "sac", "--env", "point-mass", "--env-steps", 120, "--set", "sac.learning_starts=40",
               "--set", "sac.net_arch=[16, 16]", "--set", "sac.batch_size=32", "--out", out, "--json")
    assert r.exit_code == 0, r.output
    ckpt = out / "policy.ckpt"
    assert json.loads(r.stdout)["env_steps"] == 120 and ckpt.exists()
    m = json.loads(invoke("evaluate", ckpt, "--episodes", 2, "--seed", 4, "--json").stdout)
    assert m["env"] == "lssm/PointMass-v0" and len(m["returns"]) == 2
    r = invoke("collect", "--env", "point-mass", "--policy", ckpt, "-n", 2, "--out", tmp_path / "c.h5", "-q")
    assert r.exit_code == 0, r.output
    assert read_header(tmp_path / "c.h5").collection_policy == "sac"


def test_info_text_on_policy_checkpoints_and_wrong_kinds(pipeline, tmp_path):
    d, _ = pipeline
    r = invoke("info", d / "p.ckpt")
    assert r.exit_code == 0 and "MBAC policy" in r.stdout and "internal error" not in r.output
    r = invoke("fit-model", d / "d.h5", "--out", d / "p.ckpt", "--resume", "--extra-steps", 1)
    assert r.exit_code == 2 and "not a model" in r.output
    r = invoke("fit-policy", d / "p.ckpt", "--data", d / "d.h5", "--out", tmp_path / "q.ckpt", "--steps", 1)
    assert r.exit_code == 2 and "not a model" in r.output
    r = invoke("evaluate", d / "p.ckpt", "--data", d / "d.h5")
    assert r.exit_code == 2 and "datasets with a policy are for the fly-to-marker quiver" in r.output
    r = invoke("fit-policy", d / "m.ckpt", "--data", d / "d.h5", "--out", tmp_path / "no" / "q.ckpt", "--steps", 1)
    assert r.exit_code == 2 and "does not exist" in r.output
    r = invoke("train", "--env", "point-mass", "--out", d / "d.h5")
    assert r.exit_code == 2 and "is a file" in r.output


def test_fit_policy_on_bad_samples(pipeline, tmp_path, poison):
    import math
    import shutil

    d, _ = pipeline
    data = shutil.copy(d / "d.h5", tmp_path / "d.h5")
    poison(data, {"episode_5/rewards": (0, math.nan)})
    args = ("fit-policy", d / "m.ckpt", "--data", data, "--out", tmp_path / "p.ckpt", "--steps", 2)
    r = invoke(*args)
    assert r.exit_code == 1 and "episode 5: rewards holds nan at step 0" in r.stderr
    r = invoke(*args, "--on-bad-sample", "drop", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["dropped_episodes"] == 1 and "dropped 1 episode" in r.stderr


def test_sac_with_her_fits_and_evaluates_and_needs_a_goal_env(tmp_path):
    pytest.importorskip("stable_baselines3")
    small = ["--set", "sac.learning_starts=60", "--set", "sac.net_arch=[16,16]", "--set", "sac.batch_size=16", "--set", "sac.train_freq=50",
             "--set", "sac.gradient_steps=5", "--set", "sac.buffer_size=500", "--set", "sac.her=true"]
    out = tmp_path / "her"
    r = invoke("fit-policy", "--algo", "sac", "--env", "panda-sim", "--env-steps", 100, *small, "--out", out, "--json")
    assert r.exit_code == 0, r.output
    m = json.loads(invoke("evaluate", out / "policy.ckpt", "--episodes", 1, "--seed", 4, "--json").stdout)
    assert m["env"] == "lssm/PandaReach-v0" and len(m["returns"]) == 1
    r = invoke("fit-policy", "--algo", "sac", "--env", "point-mass", "--env-steps", 100, *small, "--out", tmp_path / "pm")
    assert r.exit_code == 2 and r.output.strip() == "error: PointMassEnv offers no goal-env view (goal_vectors, goal_reward)"


def test_evaluate_with_the_mppi_planner_repeats_and_is_refused_without_an_mbac_policy(pipeline):
    d, _ = pipeline
    args = ["evaluate", d / "p.ckpt", "--episodes", 2, "--seed", 4, "--json", "--planner", "mppi",
            "--set", "planner.samples=32", "--set", "planner.policy_samples=4", "--set", "planner.elites=8"]
    runs = [json.loads(invoke(*args).stdout) for _ in range(2)]
    assert runs[0]["returns"] == runs[1]["returns"] and len(runs[0]["returns"]) == 2
    assert runs[0]["planner"]["samples"] == 32 and runs[0]["planner"]["horizon"] == 5
    plain = json.loads(invoke("evaluate", d / "p.ckpt", "--episodes", 2, "--seed", 4, "--json").stdout)
    assert plain["returns"] != runs[0]["returns"] and "planner" not in plain
    for bad in (["evaluate", d / "m.ckpt", "--data", d / "d.h5", "--planner", "mppi"],
                ["evaluate", "random", "--env", "point-mass", "--planner", "mppi"],
                ["evaluate", d / "p.ckpt", "--set", "planner.samples=32"]):
        r = invoke(*bad)
        assert r.exit_code == 2 and r.output.strip() == "error: a planner (mppi or grad, with its settings) is for MBAC policies"
    r = invoke("evaluate", d / "p.ckpt", "--planner", "mppi", "--set", "planner.elites=999")
    assert r.exit_code == 2 and r.output.startswith("error: --set planner: elites (999)")


def test_the_policy_checkpoint_records_the_printed_settings(pipeline, tmp_path):
    from lssm_cli.models.checkpoint import read_checkpoint

    d, _ = pipeline
    fresh = invoke("fit-policy", d / "m.ckpt", "--data", d / "d.h5", "--out", tmp_path / "p.ckpt", "--set", "mbac.log_every=10",
                   "--print-config", "--json")
    assert fresh.exit_code == 0, fresh.output
    recorded = read_checkpoint(d / "p.ckpt").meta.params
    assert json.loads(fresh.stdout)["mbac"] == recorded
    resumed = invoke("fit-policy", d / "m.ckpt", "--data", d / "d.h5", "--out", d / "p.ckpt", "--resume", "--print-config", "--json")
    assert resumed.exit_code == 0 and json.loads(resumed.stdout)["mbac"] == recorded


def test_sac_refuses_to_overwrite_a_snapshot_before_training(tmp_path):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "sac"
    out.mkdir()
    (out / "policy-200.ckpt").write_bytes(b"keep")
    args = ["fit-policy", "--algo", "sac", "--env", "point-mass", "--env-steps", 500, "--set", "sac.save_every=200", "--out", out]
    r = invoke(*args)
    assert r.exit_code == 2 and "policy-200.ckpt: already exists" in r.output
    assert (out / "policy-200.ckpt").read_bytes() == b"keep" and not (out / "policy.ckpt").exists()
    r = invoke(*args[:-2], "--set", "sac.train_freq=150", "--out", out)
    assert r.exit_code == 2 and "multiple of train_freq" in r.output


def test_sac_without_snapshots_ignores_a_file_named_like_one(tmp_path):
    """save_every=0 (the default) writes no snapshot, so none is checked: a stray
    policy-0.ckpt neither blocks the fit nor gets touched."""
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "sac"
    out.mkdir()
    (out / "policy-0.ckpt").write_bytes(b"keep")
    r = invoke("fit-policy", "--algo", "sac", "--env", "point-mass", "--env-steps", 100,
               "--set", "sac.learning_starts=50", "--out", out)
    assert r.exit_code == 0, r.output
    assert (out / "policy.ckpt").exists() and (out / "policy-0.ckpt").read_bytes() == b"keep"
