"""Model evaluation: metric keys and types, the static baseline, calibration, plots, and the
SLDS-DVBF against the exact Kalman predictor on a partially observed linear system."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.sequences import Sequences
from lssm_cli.data.store import DatasetWriter, Episode
from lssm_cli.evaluate.kalman import LinearGaussianSystem, kalman_filter, kalman_predict
from lssm_cli.evaluate.model_eval import evaluate_model, evaluation_windows, prediction_examples
from lssm_cli.models.base import LatentModel
from lssm_cli.models.slds import SLDSDVBF
from lssm_cli.models.train import FitConfig, fit, load_model

DT = 0.1


pytestmark = pytest.mark.usefixtures("one_thread")  # tiny networks: one thread is faster and robust to load


# -- the linear system ---------------------------------------------------------------------
def point_masses(k: float = 4.0, c: float = 0.4, gain: float = 2.0, q: float = 0.03, r: float = 0.02) -> LinearGaussianSystem:
    """Two independent damped spring-masses, state (p1, v1, p2, v2), positions observed with
    noise std ``r``, velocity noise std ``q`` per step; semi-implicit Euler with DT:
    v' = v + DT (-k p - c v + gain u), p' = p + DT v'."""
    a = np.array([[1 - DT**2 * k, DT * (1 - c * DT)], [-DT * k, 1 - c * DT]])
    b = np.array([[DT**2 * gain], [DT * gain]])
    bq = np.array([[DT], [1.0]]) * q  # the velocity noise also moves p' = p + DT v'
    A = np.kron(np.eye(2), a)
    B = np.kron(np.eye(2), b)
    C = np.kron(np.eye(2), np.array([[1.0, 0.0]]))
    Q = np.kron(np.eye(2), bq @ bq.T)
    R = np.eye(2) * r**2
    return LinearGaussianSystem(A, B, C, Q, R)


def ou_actions(rng: np.random.Generator, steps: int, theta: float = 0.3, sigma: float = 0.45) -> np.ndarray:
    u = np.zeros((steps, 2))
    for t in range(1, steps):
        u[t] = (1 - theta) * u[t - 1] + sigma * rng.standard_normal(2)
    return np.clip(u, -1, 1)


def simulate(sys: LinearGaussianSystem, episodes: int, steps: int, seed: int):
    """States (E, T+1, 4), observations (E, T+1, 2) and actions (E, T, 2) in raw units."""
    rng = np.random.default_rng(seed)
    xs, ys, us = [], [], []
    for _ in range(episodes):
        x0 = np.array([rng.uniform(-0.5, 0.5), rng.normal(0, 0.5), rng.uniform(-0.5, 0.5), rng.normal(0, 0.5)])
        u = ou_actions(rng, steps)
        x, y = sys.simulate(x0, u, rng)
        xs.append(x)
        ys.append(y)
        us.append(u)
    return np.array(xs), np.array(ys), np.array(us)


def linear_robot(pos_range: float) -> RobotConfig:
    return RobotConfig(
        name="point-masses",
        control_period=DT,
        actions=[{"name": "f1", "low": -1.0, "high": 1.0}, {"name": "f2", "low": -1.0, "high": 1.0}],
        streams=[{"name": "position", "dim": 2, "period": DT, "unit": "m",
                  "ranges": [[-pos_range, pos_range]] * 2, "labels": ["p1", "p2"]}],
    )


def write_dataset(path, robot: RobotConfig, ys: np.ndarray, us: np.ndarray) -> None:
    steps = us.shape[1]
    with DatasetWriter(path, robot_config=robot, env_id="point-masses", policy="ou", seed=0, durable=False) as w:
        for y, u in zip(ys, us):
            trunc = np.zeros(steps, bool)
            trunc[-1] = True
            w.add(Episode(observations={"position": y}, actions=u.astype(np.float32), rewards=np.zeros(steps),
                          terminations=np.zeros(steps, bool), truncations=trunc))


def kalman_mse(sys, states, ys, us, spans, k: int, horizons, scale: float, window_prior: bool = True) -> dict[str, float]:
    """Normalised MSE of the exact Kalman k-step predictor on the evaluation windows.

    ``window_prior``: filter only the window's first K observations (what the model sees),
    from the empirical distribution of the true states; else the episode's whole past from
    the true initial distribution (a slightly lower floor)."""
    hmax = max(horizons)
    flat = states.reshape(-1, states.shape[-1])
    m_w, P_w = flat.mean(0), np.cov(flat.T)
    m_0 = np.zeros(4)
    P_0 = np.diag([1 / 12, 0.25, 1 / 12, 0.25])  # x0 of ``simulate``
    sq = np.zeros(hmax)
    for e, s in spans:
        if window_prior:
            m, P = kalman_filter(sys, ys[e, s : s + k], us[e, s : s + k], m_w, P_w)
        else:
            m, P = kalman_filter(sys, ys[e, : s + k], us[e, : s + k], m_0, P_0)
        mean, _ = kalman_predict(sys, m[-1], P[-1], us[e, s + k - 1 : s + k - 1 + hmax])
        truth = ys[e, s + k : s + k + hmax]
        sq += (((mean - truth) * scale) ** 2).mean(-1)
    return {str(h): float(sq[h - 1] / len(spans)) for h in horizons}


# -- a model with known predictions ------------------------------------------------------
class HoldModel(LatentModel):
    """State = last observation; imagine holds it; decoder std ``sigma``: predicts exactly
    the static baseline, with a known spread."""

    name = "hold"
    Params = None
    presets = {}

    def __init__(self, obs_dim: int, act_dim: int, sigma: float = 0.1):
        torch.nn.Module.__init__(self)
        self.params = None
        self.obs_dim, self.act_dim, self.goal_dim = obs_dim, act_dim, 0
        self.sigma = sigma
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    @property
    def state_dim(self):
        return self.obs_dim

    def loss(self, batch, step=0):
        raise NotImplementedError

    def filter(self, x, u, sample=False):
        return x.clone()

    def initial_belief(self, batch_size):
        raise NotImplementedError

    def filter_step(self, belief, u_prev, x, sample=False):
        raise NotImplementedError

    def imagine(self, state, u, sample=True):
        return state

    def decode(self, state):
        return state, torch.full_like(state, self.sigma)

    def reward(self, state, u, g):
        return state.new_zeros(state.shape[:-1])


def sequences(robot: RobotConfig, ys: np.ndarray, us: np.ndarray) -> Sequences:
    eps = []
    for y, u in zip(ys, us):
        n = len(u)
        eps.append(Episode(observations={"position": y}, actions=u, rewards=np.zeros(n),
                           terminations=np.zeros(n, bool), truncations=np.zeros(n, bool)))
    return Sequences.from_episodes(robot, eps)


def test_static_baseline_and_calibration_by_hand():
    # ramps x_t = slope * t (normalised, range 1): static error at horizon h is (slope h)^2
    robot = linear_robot(1.0)
    slope = np.array([0.01, -0.02])
    ys = np.stack([np.outer(np.arange(31), slope) + 0.1 * e for e in range(3)])
    us = np.zeros((3, 30, 2))
    data = sequences(robot, ys, us)
    model = HoldModel(2, 2, sigma=0.07)
    m = evaluate_model(model, data, filter_steps=5, horizons=(1, 5, 10), samples=3, max_windows=1000)
    assert m["windows"] == 3 * (31 - 15 + 1)
    for h in (1, 5, 10):
        want = float(np.mean((slope * h) ** 2))
        assert m["static"]["mse"][str(h)] == pytest.approx(want, rel=1e-5)
        assert m["model"]["mse"][str(h)] == pytest.approx(want, rel=1e-5)  # it holds x_{K-1}
        assert m["static"]["rmse"][str(h)] == pytest.approx(math.sqrt(want), rel=1e-5)
        assert m["static"]["per_stream"]["position"]["mse"][str(h)] == pytest.approx(want, rel=1e-5)
        # |error| = |slope_i| h against sigma 0.07: dimension 1 within 1 std up to h=7,
        # dimension 2 up to h=3; within 2 std up to h=14 and 7
        inside1 = np.mean(np.abs(slope) * h <= 0.07 + 1e-9)
        inside2 = np.mean(np.abs(slope) * h <= 0.14 + 1e-9)
        assert m["calibration"]["within_1std"][str(h)] == pytest.approx(inside1)
        assert m["calibration"]["within_2std"][str(h)] == pytest.approx(inside2)
        assert m["calibration"]["mean_std"][str(h)] == pytest.approx(0.07, rel=1e-5)
    assert m["filter"]["mse"] == 0.0


def test_constant_data_has_zero_static_error():
    robot = linear_robot(1.0)
    ys = np.tile(np.array([0.3, -0.2]), (4, 26, 1))
    data = sequences(robot, ys, np.zeros((4, 25, 2)))
    model = SLDSDVBF(SLDSDVBF.Params(**SLDSDVBF.presets["small"]), 2, 2, 0)
    m = evaluate_model(model, data, filter_steps=4, horizons=(1, 3), samples=2)
    assert m["static"]["mse"] == {"1": 0.0, "3": 0.0}
    assert m["model"]["mse"]["3"] > 0


def test_windows_deterministic_and_capped():
    robot = linear_robot(1.0)
    data = sequences(robot, np.zeros((5, 41, 2)), np.zeros((5, 40, 2)))
    all_spans = evaluation_windows(data, 20, max_windows=0)
    assert len(all_spans) == 5 * 22 and all_spans[:2] == [(0, 0), (0, 1)]
    capped = evaluation_windows(data, 20, max_windows=30)
    assert len(capped) == 30 and capped == evaluation_windows(data, 20, max_windows=30)
    assert capped[0] == (0, 0) and capped[-1] == (4, 21) and set(capped) <= set(all_spans)
    assert evaluation_windows(data, 20, max_windows=0, stride=5) == [(e, s) for e in range(5) for s in (0, 5, 10, 15, 20)]
    assert evaluation_windows(data, 42) == []


def test_too_short_episodes_are_a_usage_error():
    from lssm_cli.errors import UsageError

    robot = linear_robot(1.0)
    data = sequences(robot, np.zeros((2, 12, 2)), np.zeros((2, 11, 2)))
    with pytest.raises(UsageError, match="no episode holds"):
        evaluate_model(HoldModel(2, 2), data, filter_steps=10, horizons=(1, 5))


def test_kalman_predictive_variance_matches_its_errors():
    sys = point_masses()
    states, ys, us = simulate(sys, 300, 30, seed=3)
    m0, P0 = np.zeros(4), np.diag([1 / 12, 0.25, 1 / 12, 0.25])
    m, P = kalman_filter(sys, ys[:, :10], us[:, :10], m0, P0)
    assert m.shape == (300, 10, 4) and P.shape == (10, 4, 4)
    # filtered error covariance is what the filter claims
    err = states[:, 9] - m[:, -1]
    assert np.trace(np.cov(err.T)) == pytest.approx(np.trace(P[-1]), rel=0.2)
    mean, cov = kalman_predict(sys, m[:, -1], P[-1], us[:, 9:19])
    assert mean.shape == (300, 10, 2) and cov.shape == (10, 2, 2)
    mse = ((mean - ys[:, 10:20]) ** 2).mean(0).sum(-1)
    claimed = np.trace(cov, axis1=1, axis2=2)
    assert mse == pytest.approx(claimed, rel=0.25)
    assert claimed[-1] > claimed[0]


# -- a fitted model on the linear system ----------------------------------------------------
POS_RANGE = 1.5


@pytest.fixture(scope="module")
def linear_data(tmp_path_factory):
    """``point_masses`` as lssm datasets: 80 training and 20 held-out episodes of 40 steps."""
    sys = point_masses()
    d = tmp_path_factory.mktemp("linear")
    out = {"sys": sys}
    for split, episodes, seed in (("train", 80, 0), ("test", 20, 1)):
        states, ys, us = simulate(sys, episodes, 40, seed=seed)
        assert np.abs(ys).max() < POS_RANGE  # normalised within [-1, 1], no clipping
        path = d / f"{split}.h5"
        write_dataset(path, linear_robot(POS_RANGE), ys, us)
        out[split] = {"path": path, "states": states, "ys": ys, "us": us}
    return out


def fit_linear(linear_data, tmp_path, steps: int, **train):
    out = tmp_path / "slds.pt"
    config = FitConfig(model="slds-dvbf", preset="small", train=train)
    result = fit([linear_data["train"]["path"]], out, config, steps=steps, seed=0)
    model, _ = load_model(out)
    return model, result


def compare_with_kalman(linear_data, model) -> dict:
    """Held-out 10-step MSE (normalised) of the model, the exact Kalman predictor (from the
    same K = 10 observations; and from the episode's whole past) and the static baseline."""
    test = linear_data["test"]
    data = Sequences.from_datasets([test["path"]])
    m = evaluate_model(model, data, filter_steps=10, horizons=(1, 5, 10), samples=20)
    spans = evaluation_windows(data, 20, 256)
    args = (linear_data["sys"], test["states"], test["ys"], test["us"], spans, 10, (1, 5, 10), 1 / POS_RANGE)
    return {"model": m["model"]["mse"], "static": m["static"]["mse"], "kalman": kalman_mse(*args),
            "kalman_full_past": kalman_mse(*args, window_prior=False), "calibration": m["calibration"]}


def test_slds_near_kalman_on_linear_system_fast(linear_data, tmp_path):
    # 300 steps (~10 s): measured 10-step MSE 2.3e-3 .. 3.3e-3 over fit seeds 0-2 against
    # Kalman 8.7e-4 (2.6-3.8x) and static 0.14
    model, result = fit_linear(linear_data, tmp_path, steps=300, batch_size=32, lr=5e-3)
    r = compare_with_kalman(linear_data, model)
    print(json.dumps({"steps": result.steps, "seconds": round(result.seconds, 1), **r}, indent=1))
    assert r["kalman"]["10"] <= r["model"]["10"] < 6 * r["kalman"]["10"]
    assert r["model"]["10"] < r["static"]["10"] / 20
    assert r["model"]["5"] < r["static"]["5"] / 5


@pytest.mark.slow
def test_slds_near_kalman_on_linear_system(linear_data, tmp_path):
    # 2000 steps (~60 s): measured 10-step MSE 1.15e-3 against Kalman 8.7e-4 (1.3x), static 0.14
    model, result = fit_linear(linear_data, tmp_path, steps=2000, batch_size=32, lr=2e-3)
    r = compare_with_kalman(linear_data, model)
    print(json.dumps({"steps": result.steps, "seconds": round(result.seconds, 1), **r}, indent=1))
    for h in ("1", "5", "10"):
        assert r["model"][h] < 2 * r["kalman"][h], h
    assert r["model"]["10"] < r["static"]["10"] / 50
    assert 0.55 < r["calibration"]["within_1std"]["10"] < 0.9
    assert 0.85 < r["calibration"]["within_2std"]["10"] <= 1.0


def test_metrics_keys_and_types(linear_data, tmp_path):
    model, _ = fit_linear(linear_data, tmp_path, steps=20)
    data = Sequences.from_datasets([linear_data["test"]["path"]])
    state = torch.get_rng_state()
    m = evaluate_model(model, data, filter_steps=10, horizons=(1, 5, 10), samples=5, max_windows=64)
    assert torch.equal(state, torch.get_rng_state())  # the global RNG is untouched
    assert json.loads(json.dumps(m)) == m  # plain JSON types
    assert m["windows"] == 64 and m["horizons"] == [1, 5, 10] and m["obs_dim"] == 2
    for who in ("model", "static"):
        for key in ("mse", "rmse"):
            assert set(m[who][key]) == {"1", "5", "10"}
            assert all(isinstance(v, float) and v >= 0 for v in m[who][key].values())
            assert set(m[who]["per_stream"]) == {"position"}
            # one stream: per-stream equals overall
            assert m[who]["per_stream"]["position"][key] == pytest.approx(m[who][key])
    assert isinstance(m["filter"]["mse"], float) and set(m["filter"]["per_stream"]) == {"position"}
    for key in ("within_1std", "within_2std"):
        assert all(0.0 <= v <= 1.0 for v in m["calibration"][key].values())
    assert all(a <= b for a, b in zip(m["calibration"]["within_1std"].values(), m["calibration"]["within_2std"].values()))
    again = evaluate_model(model, data, filter_steps=10, horizons=(10, 5, 1), samples=5, max_windows=64)
    assert again == m  # deterministic given the seed
    other = evaluate_model(model, data, filter_steps=10, horizons=(1, 5, 10), samples=5, max_windows=64, seed=1)
    assert other["static"] == m["static"] and other["model"] != m["model"]


def test_prediction_plots(linear_data, tmp_path):
    pytest.importorskip("matplotlib")
    from lssm_cli.evaluate.plots import plot_predictions

    data = Sequences.from_datasets([linear_data["test"]["path"]])
    model = SLDSDVBF(SLDSDVBF.Params(**SLDSDVBF.presets["small"]), 2, 2, 0)
    examples = prediction_examples(model, data, filter_steps=10, horizon=15, samples=4, windows=3)
    assert len(examples) == 3 and len({ex.episode for ex in examples}) == 3
    ex = examples[0]
    assert ex.x.shape == (25, 2) and ex.filtered.shape == (10, 2) and ex.mean.shape == ex.std.shape == (15, 2)
    assert ex.labels == ["position[p1]", "position[p2]"] and (ex.std > 0).all()
    paths = plot_predictions(examples, tmp_path / "plots", control_period=DT)
    assert len(paths) == 3
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plots_without_matplotlib(monkeypatch, tmp_path):
    import sys

    from lssm_cli.errors import MissingExtraError
    from lssm_cli.evaluate import plots

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(MissingExtraError, match="pip install 'lssm\\[plots\\]'"):
        plots.plot_predictions([], tmp_path)
