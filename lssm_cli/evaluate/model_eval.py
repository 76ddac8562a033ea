"""Open-loop prediction metrics of a latent model on recorded episodes (thesis Table 2.1).

For every evaluation window of ``filter_steps + max(horizons)`` observations the model
filters the first K = ``filter_steps`` observations (posterior means, ``sample=False``),
then predicts x_{K-1+h}, h = 1..H, open loop from the filtered state at K-1 under the
recorded actions u_{K-1..K+H-2}. ``samples`` sampled rollouts give the prediction

    mean  = mean_i mu_i,    var = mean_i sigma_i^2 + var_i mu_i

(mu_i, sigma_i the decoder's mean and std of rollout i): the decoder noise plus the spread
of the rollouts. Errors are on normalised observations ([-1, 1] by the robot config).
Baseline ``static`` repeats the last filtered observation x_{K-1}. Calibration is the share
of true values within 1 and 2 predictive standard deviations (Gaussian: 0.683, 0.954).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.sequences import Sequences
from lssm_cli.errors import UsageError
from lssm_cli.models.base import LatentModel

GAUSSIAN_WITHIN = {"1": 0.6827, "2": 0.9545}
"""Share of a Gaussian within 1 and 2 standard deviations: the calibration ideal."""

_ROWS_PER_CHUNK = 4096  # windows x samples predicted in one batch


def evaluation_windows(data: Sequences, length: int, max_windows: int = 256, stride: int | None = None) -> list[tuple[int, int]]:
    """(episode, start) of the evaluation windows of ``length`` observations (and the
    ``length - 1`` actions between them): every start at ``stride`` (default 1) in every
    episode, then, if more than ``max_windows`` (0: no cap), that many evenly spaced over
    the list. Deterministic."""
    if length < 2:
        raise UsageError("evaluation windows need at least 2 observations")
    stride = stride or 1
    spans = [(e, s) for e, x in enumerate(data.x) for s in range(0, len(x) - length + 1, stride)]
    if max_windows and len(spans) > max_windows:
        idx = np.unique(np.linspace(0, len(spans) - 1, max_windows).round().astype(int))
        spans = [spans[i] for i in idx]
    return spans


def dimension_labels(robot: RobotConfig) -> list[str]:
    """Name of every column of x: ``stream[label]`` for the state streams."""
    out = []
    for s in (s for s in robot.streams if not s.goal):
        n = robot.per_step(s)
        out += [f"{s.name}[{s.label(i)}]" if n == 1 else f"{s.name}[{s.label(i)}, t-{n - 1 - j}]"
                for j in range(n) for i in range(s.feature_dim)]
    return out


def _cut(data: Sequences, spans: Sequence[tuple[int, int]], length: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.stack([data.x[e][s : s + length] for e, s in spans])
    u = np.stack([data.u[e][s : s + length - 1] for e, s in spans])
    return x, u


def model_device(model: LatentModel) -> torch.device:
    """The device of the model's weights (CPU for a model without any)."""
    p = next(model.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


@torch.no_grad()
def _rollouts(model: LatentModel, x: np.ndarray, u: np.ndarray, k: int, horizon: int, samples: int):
    """Filter x[:, :k], predict ``horizon`` steps: filtered reconstruction (B, k, D),
    prediction mean and total std (B, H, D), all numpy."""
    dev = model_device(model)
    xt = torch.from_numpy(x[:, :k]).to(dev)
    ut = torch.from_numpy(u).to(dev)
    states = model.filter(xt, ut[:, :k], sample=False)
    recon, _ = model.decode(states)
    start = states[:, k - 1]
    future = ut[:, k - 1 : k - 1 + horizon]
    b = start.shape[0]
    mu, sd = model.predict(start.repeat_interleave(samples, 0), future.repeat_interleave(samples, 0), sample=True)
    mu = mu.reshape(b, samples, horizon, -1).double()
    sd = sd.reshape(b, samples, horizon, -1).double()
    mean = mu.mean(1)
    var = (sd**2).mean(1) + mu.var(1, unbiased=False)
    return recon.cpu().numpy(), mean.cpu().numpy(), var.sqrt().cpu().numpy()


def check_inputs(model: LatentModel, data: Sequences, filter_steps: int, horizons: Sequence[int], samples: int) -> None:
    """Usage errors for a prediction protocol's settings and data that do not fit the model."""
    if filter_steps < 1:
        raise UsageError("filter_steps must be at least 1")
    if not horizons or min(horizons) < 1:
        raise UsageError("horizons must be positive step counts")
    if samples < 1:
        raise UsageError("samples must be at least 1")
    k_min = getattr(model.params, "init_steps", 1)
    if filter_steps < k_min:
        raise UsageError(f"filter_steps={filter_steps} is below the model's init_steps={k_min}")
    if model.obs_dim != data.obs_dim or model.act_dim != data.act_dim:
        raise UsageError(
            f"model expects obs/act dims {model.obs_dim}/{model.act_dim}, data has {data.obs_dim}/{data.act_dim}"
        )


def _reduce(sse: np.ndarray, count: int, slices: dict[str, slice], horizons: Sequence[int]) -> dict:
    """mse / rmse by horizon, overall and per stream, from summed squared errors (H, D)."""

    def by_h(cols: slice) -> dict[str, float]:
        return {str(h): float(sse[h - 1, cols].sum() / (count * len(range(*cols.indices(sse.shape[1]))))) for h in horizons}

    mse = by_h(slice(None))
    out = {"mse": mse, "rmse": {h: math.sqrt(v) for h, v in mse.items()}, "per_stream": {}}
    for name, cols in slices.items():
        m = by_h(cols)
        out["per_stream"][name] = {"mse": m, "rmse": {h: math.sqrt(v) for h, v in m.items()}}
    return out


def evaluate_model(
    model: LatentModel,
    data: Sequences,
    filter_steps: int = 10,
    horizons: Sequence[int] = (1, 5, 10),
    samples: int = 20,
    seed: int = 0,
    max_windows: int = 256,
    stride: int | None = None,
) -> dict:
    """Prediction, baseline, reconstruction and calibration metrics (module doc), plain
    JSON types. Horizon keys are strings; the error at horizon h is that of x_{K-1+h}
    alone, averaged over windows and dimensions. Torch's global RNG is left untouched; the
    result depends only on the arguments."""
    horizons = sorted({int(h) for h in horizons})
    check_inputs(model, data, filter_steps, horizons, samples)
    k, hmax = filter_steps, max(horizons)
    length = k + hmax
    spans = evaluation_windows(data, length, max_windows, stride)
    if not spans:
        raise UsageError(
            f"no episode holds a window of {length} observations (filter_steps {k} + horizon {hmax}); "
            f"the longest has {max(len(x) for x in data.x)}"
        )
    d = data.obs_dim
    sse_model = np.zeros((hmax, d))
    sse_static = np.zeros((hmax, d))
    within = {"1": np.zeros((hmax, d)), "2": np.zeros((hmax, d))}
    nll = np.zeros((hmax, d))
    std_sum = np.zeros((hmax, d))
    sse_recon = np.zeros(d)
    chunk = max(1, _ROWS_PER_CHUNK // samples)
    was_training = model.training
    model.eval()
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for i in range(0, len(spans), chunk):
                x, u = _cut(data, spans[i : i + chunk], length)
                recon, mean, std = _rollouts(model, x, u, k, hmax, samples)
                truth = x[:, k:].astype(np.float64)
                err = mean - truth
                sse_model += (err**2).sum(0)
                sse_static += ((truth - x[:, k - 1 : k]) ** 2).sum(0)
                sse_recon += ((recon - x[:, :k]) ** 2).sum((0, 1))
                z = np.abs(err) / std
                within["1"] += (z <= 1).sum(0)
                within["2"] += (z <= 2).sum(0)
                nll += (0.5 * z**2 + np.log(std) + 0.5 * math.log(2 * math.pi)).sum(0)
                std_sum += std.sum(0)
    finally:
        model.train(was_training)
    n = len(spans)
    slices = data.stream_slices
    hk = [str(h) for h in horizons]
    return {
        "windows": n,
        "filter_steps": k,
        "horizons": list(horizons),
        "samples": samples,
        "seed": seed,
        "obs_dim": d,
        "model": _reduce(sse_model, n, slices, horizons),
        "static": _reduce(sse_static, n, slices, horizons),
        "filter": {
            "mse": float(sse_recon.sum() / (n * k * d)),
            "per_stream": {name: float(sse_recon[c].sum() / (n * k * (c.stop - c.start))) for name, c in slices.items()},
        },
        "calibration": {
            "within_1std": {h: float(within["1"][int(h) - 1].mean() / n) for h in hk},
            "within_2std": {h: float(within["2"][int(h) - 1].mean() / n) for h in hk},
            "ideal": {"within_1std": GAUSSIAN_WITHIN["1"], "within_2std": GAUSSIAN_WITHIN["2"]},
            "mean_std": {h: float(std_sum[int(h) - 1].mean() / n) for h in hk},
            "nll": {h: float(nll[int(h) - 1].mean() / n) for h in hk},
        },
    }


@dataclass
class PredictionExample:
    """One window for plotting: observations (K+H, D), filtered reconstruction (K, D) of
    the first K, prediction mean and std (H, D) of the last H."""

    episode: int
    start: int
    filter_steps: int
    x: np.ndarray
    filtered: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    labels: list[str]


def prediction_examples(
    model: LatentModel,
    data: Sequences,
    filter_steps: int = 10,
    horizon: int = 10,
    samples: int = 20,
    seed: int = 0,
    windows: int = 3,
) -> list[PredictionExample]:
    """Up to ``windows`` windows for plots, from evenly spaced episodes long enough, each
    starting at the episode's first observation."""
    check_inputs(model, data, filter_steps, [horizon], samples)
    length = filter_steps + horizon
    long_enough = [e for e, x in enumerate(data.x) if len(x) >= length]
    if not long_enough:
        raise UsageError(f"no episode holds {length} observations (filter_steps {filter_steps} + horizon {horizon})")
    pick = np.unique(np.linspace(0, len(long_enough) - 1, min(windows, len(long_enough))).round().astype(int))
    spans = [(long_enough[i], 0) for i in pick]
    x, u = _cut(data, spans, length)
    was_training = model.training
    model.eval()
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            recon, mean, std = _rollouts(model, x, u, filter_steps, horizon, samples)
    finally:
        model.train(was_training)
    labels = dimension_labels(data.robot)
    return [
        PredictionExample(e, s, filter_steps, x[i], recon[i], mean[i], std[i], labels)
        for i, (e, s) in enumerate(spans)
    ]
