"""End-to-end tests of `lssm evaluate` on a model checkpoint."""

import json

import pytest
from typer.testing import CliRunner

from lssm_cli.cli.main import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def trained(tmp_path, write_dataset):
    data = write_dataset(tmp_path / "d.h5", episodes=4)
    ckpt = tmp_path / "m.ckpt"
    assert invoke("fit-model", data, "--out", ckpt, "--steps", 4, "-q").exit_code == 0
    return data, ckpt


def test_evaluate_json(tmp_path, trained):
    data, ckpt = trained
    r = invoke("evaluate", ckpt, "--data", data, "--filter-steps", 5, "--horizons", "1,3", "--samples", 2, "--json")
    assert r.exit_code == 0, r.output
    m = json.loads(r.stdout)
    assert set(m["model"]["mse"]) == {"1", "3"} and set(m["static"]["rmse"]) == {"1", "3"}
    assert "joint_angles" in m["model"]["per_stream"] and "goal_position" not in m["model"]["per_stream"]
    assert 0 <= m["calibration"]["within_1std"]["1"] <= 1
    human = invoke("evaluate", ckpt, "--data", data, "--filter-steps", 5, "--horizons", "2", "--samples", 2)
    assert human.exit_code == 0 and "static MSE" in human.stdout


def test_evaluate_plots(tmp_path, trained):
    pytest.importorskip("matplotlib")
    data, ckpt = trained
    r = invoke("evaluate", ckpt, "--data", data, "--filter-steps", 5, "--horizons", "4", "--samples", 2, "--plots", tmp_path / "p", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["plots"] and all(p.endswith(".png") for p in json.loads(r.stdout)["plots"])


@pytest.mark.parametrize("args, code, message", [
    (["--horizons", "a,b"], 2, "--horizons"),
    (["--horizons", "0"], 2, "positive"),
    (["--filter-steps", "50"], 2, ""),
])
def test_evaluate_usage_errors(trained, args, code, message):
    data, ckpt = trained
    r = invoke("evaluate", ckpt, "--data", data, *args)
    assert r.exit_code == code, r.output
    assert message in r.output and len(r.output.strip().splitlines()) == 1


def test_evaluate_refuses_a_dataset_file_as_checkpoint(trained):
    data, _ = trained
    r = invoke("evaluate", data, "--data", data)
    assert r.exit_code == 1 and "not an lssm checkpoint" in r.output


def test_evaluate_on_bad_samples(trained, poison):
    import math

    data, ckpt = trained
    poison(data, {"episode_3/observations/joint_angles": ((4, 0), math.inf)})
    args = ("evaluate", ckpt, "--data", data, "--filter-steps", 5, "--horizons", "1", "--samples", 2, "--json")
    r = invoke(*args)
    assert r.exit_code == 1 and "episode 3: observations/joint_angles holds inf at step 4" in r.stderr
    assert r.stdout == ""
    r = invoke(*args, "--on-bad-sample", "drop")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["dropped_episodes"] == 1 and "dropped 1 episode" in r.stderr
