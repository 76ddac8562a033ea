"""Latent probes: the read-outs against closed forms, and ``lssm evaluate --probe`` end to end."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.evaluate.probes import correlations, f1_score, is_binary, logistic_f1, ridge_r2, tree_f1

runner = CliRunner()


def _features(rng, n=2000, d=6):
    return rng.standard_normal((n, d)), rng.standard_normal((n, d))


def test_ridge_recovers_a_planted_linear_signal_and_not_a_random_one():
    rng = np.random.default_rng(0)
    a, b = _features(rng)
    w = rng.standard_normal(6)
    assert ridge_r2(a, a @ w + 3 + 0.01 * rng.standard_normal(len(a)), b, b @ w + 3) > 0.99
    assert abs(ridge_r2(a, rng.standard_normal(len(a)), b, rng.standard_normal(len(b)))) < 0.02
    # a parameter constant on the held-out steps (summed, it differs in the last bits): undefined, not -1e30
    assert np.isnan(ridge_r2(a, a @ w, b, np.full(len(b), 0.1 * 3)))


def test_logistic_f1_on_a_planted_event():
    rng = np.random.default_rng(1)
    a, b = _features(rng)
    w = rng.standard_normal(6)
    event = lambda x: x @ w > 1.5  # noqa: E731  a rare event (about 10% of steps)
    assert 0.03 < event(a).mean() < 0.3
    assert logistic_f1(a, event(a), b, event(b)) > 0.85
    random = logistic_f1(a, rng.random(len(a)) < 0.1, b, rng.random(len(b)) < 0.1)
    assert random < 0.3


def test_tree_f1_carves_out_a_band_no_linear_read_out_can():
    # the event "within 0.1 of a wall at x0 = 0", as near a maze's inner wall: a band, rare
    rng = np.random.default_rng(2)
    a, b = _features(rng, n=4000)
    event = lambda x: np.abs(x[:, 0]) < 0.1  # noqa: E731
    assert 0.03 < event(a).mean() < 0.2
    assert tree_f1(a, event(a), b, event(b)) > 0.9
    assert logistic_f1(a, event(a), b, event(b)) < 0.4
    assert tree_f1(a, rng.random(len(a)) < 0.1, b, rng.random(len(b)) < 0.1) < 0.3
    assert tree_f1(a, np.zeros(len(a), bool), b, event(b)) == 0.0  # never an event in training: predicts none


def test_f1_and_correlations_closed_forms():
    t = np.array([1, 1, 0, 0, 1], bool)
    p = np.array([1, 0, 1, 0, 1], bool)
    assert f1_score(t, p) == pytest.approx(2 * 2 / (3 + 3))
    assert np.isnan(f1_score(np.zeros(3, bool), np.zeros(3, bool)))
    x = np.stack([np.arange(5.0), -np.arange(5.0), np.ones(5)], 1)
    assert correlations(x, np.arange(5.0)) == pytest.approx([1, -1, 0])
    assert correlations(x, np.full(5, 0.1 * 3)) == pytest.approx([0, 0, 0])
    assert is_binary(np.array([0.0, 1.0, 1.0])) and is_binary(np.zeros(3, bool)) and not is_binary(np.array([0.0, 0.5]))


@pytest.fixture
def probed(tmp_path, panda_config, make_episode):
    """A panda-sim dataset whose infos plant ``linear`` (an affine function of the recorded
    observation of the same step), ``noise`` (independent of everything) and ``event``
    (the planted signal above a threshold), and a tiny model fitted on it."""
    from lssm_cli.data import DatasetWriter

    rng = np.random.default_rng(0)
    lo, hi = np.asarray(panda_config.stream("joint_angles").ranges).T
    path = tmp_path / "d.h5"
    with DatasetWriter(path, robot_config=panda_config, env_id="lssm/PandaReach-v0", policy="random") as w:
        for _ in range(8):
            ep = make_episode(panda_config, 30, rng)
            ep.observations["joint_angles"] = lo + (hi - lo) * rng.uniform(0.05, 0.95, (31, len(lo)))  # inside the range: not clipped
            lin = ep.observations["joint_angles"] @ np.linspace(-1, 1, len(lo))
            ep.infos = {"linear": lin, "noise": rng.standard_normal(len(lin)), "event": lin > np.quantile(lin, 0.8)}
            w.add(ep)
    ckpt = tmp_path / "m.ckpt"
    r = runner.invoke(app, ["fit-model", str(path), "--out", str(ckpt), "--steps", "4", "--set", "train.val_fraction=0.4", "-q"])
    assert r.exit_code == 0, r.output
    return path, ckpt


def test_evaluate_probe_json(tmp_path, probed):
    data, ckpt = probed
    args = ["evaluate", str(ckpt), "--data", str(data), "--filter-steps", "3", "--horizons", "1", "--samples", "2"]
    r = runner.invoke(app, [*args, "--probe", "linear", "--probe", "noise", "--probe", "event", "--json"])
    assert r.exit_code == 0, r.output
    p = json.loads(r.stdout)["probes"]
    assert "training episodes" in p["split"] and p["skip"] == 3
    lin, noise, event = (p["keys"][k] for k in ("linear", "noise", "event"))
    assert set(lin["scores"]) == {"z", "s", "z,s", "observations"}
    # the observation of the same step holds the planted signal exactly: infos line up with the states' steps
    assert lin["metric"] == "r2" and lin["scores"]["observations"] > 0.99
    assert abs(noise["scores"]["observations"]) < 0.2 and noise["test_steps"] == lin["test_steps"] > 0
    assert event["kind"] == "classification" and event["scores"]["observations"] > 0.7
    assert set(event["tree_scores"]) == set(event["scores"]) and event["tree_scores"]["observations"] > 0.5
    assert "tree_scores" not in lin
    assert 0.1 < event["event_rate"]["test"] < 0.3
    c = lin["correlation"]
    assert c["part"] == "s" and len(c["dims"]) == 4 and abs(c["best"]) == pytest.approx(max(map(abs, c["dims"])))
    human = runner.invoke(app, [*args, "--probe", "linear", "--probe", "event"])
    assert human.exit_code == 0 and "latent probes" in human.stdout and "most correlated s[" in human.stdout
    assert "F1 (tree)" in human.stdout


def test_evaluate_probe_plot(tmp_path, probed):
    pytest.importorskip("matplotlib")
    data, ckpt = probed
    r = runner.invoke(app, ["evaluate", str(ckpt), "--data", str(data), "--filter-steps", "3", "--horizons", "1", "--samples", "2",
                            "--probe", "linear", "--probe", "event", "--plots", str(tmp_path / "p"), "--json"])
    assert r.exit_code == 0, r.output
    plots = json.loads(r.stdout)["plots"]
    assert str(tmp_path / "p" / "probe_linear.png") in plots and not any("event" in p for p in plots)


def test_evaluate_probe_unknown_key(probed):
    data, ckpt = probed
    r = runner.invoke(app, ["evaluate", str(ckpt), "--data", str(data), "--filter-steps", "3", "--horizons", "1", "--probe", "velocity"])
    assert r.exit_code == 2 and "records no info 'velocity'" in r.output and "linear" in r.output
    assert len(r.output.strip().splitlines()) == 1
