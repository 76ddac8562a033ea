import json

from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.data import read_header

runner = CliRunner()
SETTINGS = ["--set", "initial_steps=100", "--set", "collect_steps=20", "--set", "iterations=10",
            "--set", "initial_model_steps=20", "--set", "eval_every=40", "--set", "eval_episodes=2"]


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


def test_train_refuses_new_settings_on_resume_and_finishes_a_killed_collection(tmp_path):
    out = tmp_path / "run"
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--env-steps", "120", "-q", *SETTINGS])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--set", "iterations=5"])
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
                            *SETTINGS, "--set", "buffer_capacity=60"])
    assert r.exit_code == 0, r.output
    seqs = Sequences.from_datasets([out / "data.h5"])
    meta = read_checkpoint(out / "model.ckpt").meta  # the last fit ran on the final dataset
    buffer = seqs.latest(60)
    assert len(buffer) < len(seqs) and buffer.num_steps <= 60
    assert meta["train_episodes"] + meta["val_episodes"] == len(buffer)


def test_train_passes_policy_settings_and_refuses_bad_ones(tmp_path):
    from lssm_cli.models.checkpoint import read_checkpoint

    out = tmp_path / "run"
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(out), "--env-steps", "100", "-q",
                            *SETTINGS, "--set", 'policy={"horizon": 3, "gamma": 0.9}'])
    assert r.exit_code == 0, r.output
    params = read_checkpoint(out / "policy.ckpt").meta["params"]
    assert params["horizon"] == 3 and params["gamma"] == 0.9
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(tmp_path / "bad"), "--env-steps", "100",
                            *SETTINGS, "--set", 'policy={"horizon": 0}'])
    assert r.exit_code == 2 and "horizon" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "bad" / "data.h5").exists()


def test_train_on_drone_sim_starts_from_pid_flights_and_reads_through_a_config(tmp_path):
    from pathlib import Path

    from lssm_cli.models.checkpoint import read_checkpoint

    out = tmp_path / "run"
    mocap = Path(__file__).resolve().parents[2] / "examples" / "robots" / "drone-mocap.yaml"
    r = runner.invoke(app, ["train", "--env", "drone-sim", "--out", str(out), "--env-steps", "1600", "-q",
                            "--set", "initial_steps=800", "--set", "initial_policy=\"pid\"", "--set", f"robot=\"{mocap}\"",
                            "--set", "iterations=3", "--set", "initial_model_steps=3", "--set", "eval_every=100000",
                            "--set", "eval_episodes=1", "--set", 'model_params={"z_dim": 4}'])
    assert r.exit_code == 0, r.output
    h = read_header(out / "data.h5")
    assert [c["policy"] for c in h.collections] == ["pid", "mbac"] and h.total_steps == 2 * 833
    meta = read_checkpoint(out / "model.ckpt").meta
    assert meta["robot_config"]["name"] == "drone-mocap" and meta["fit_config"]["params"]["z_dim"] == 4
    assert read_checkpoint(out / "policy.ckpt").meta["params"]["prev_actions"] == 2
