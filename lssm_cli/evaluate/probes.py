"""Latent probes: how well simple read-outs recover recorded hidden quantities from a model's
filtered state (thesis 2.4.1, 2.4.2, figure 2.10).

A probe key names a per-step series of the episodes' ``infos`` (velocities, physics
parameters, contact flags). The model filters every episode (posterior means, ``filter``
with ``sample=False``); the state after observing x_{0..t} is paired with ``infos[key][t]``,
from the state that has seen ``skip`` observations on (the filter settles first). Read-outs are fitted on the
training episodes and scored on held-out ones, from each part of the state
(``LatentModel.state_parts``: z, s and [z, s] for the SLDS-DVBF) and, as the reference of
what the latent adds, from the raw observation x_t:

- continuous targets: ridge regression in closed form on standardised features, scored by
  R² = 1 - SSE / SST on the held-out steps (SST about their own mean, so predicting the
  training mean scores about 0 and a perfect read-out 1);
- binary targets (booleans, or values all 0 or 1): logistic regression, class-balanced (a
  rare event otherwise pulls every prediction to "no"), L2-regularised, full-batch Adam
  in numpy;
  scored by F1 of the positive class at probability 0.5; and, as the thesis's maze
  read-out (2.4.1), a class-balanced decision tree (``tree_f1``: CART on the Gini
  impurity, depth ``TREE_DEPTH``), which can carve out the regions near walls that no
  linear read-out of a position can (``tree_scores``).

For continuous targets also the Pearson correlation of each dimension of s (the whole
state for a model without switching variables) with the target on the held-out steps,
figure 2.10's per-dimension encoding.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from lssm_cli.data.sequences import Sequences
from lssm_cli.errors import UsageError
from lssm_cli.evaluate.split import evaluation_split
from lssm_cli.models.base import LatentModel
from lssm_cli.models.checkpoint import ModelMeta

RIDGE = 1e-3
"""Ridge penalty per row on standardised features (small: a read-out, not a smoother)."""

LOGISTIC_STEPS, LOGISTIC_LR, LOGISTIC_L2 = 300, 0.05, 1e-4
"""The classifier's full-batch Adam steps, step size and L2 penalty (standardised features)."""

TREE_DEPTH, TREE_MIN_LEAF, TREE_THRESHOLDS = 6, 20, 32
"""The decision tree's depth, least training rows per leaf, and candidate thresholds per
feature and node (its quantiles)."""

OBSERVATIONS = "observations"
"""The read-out from the raw (normalised) observation x_t: the reference."""


@dataclass
class ProbeData:
    """Features and targets of one side (training or held-out episodes), steps pooled:
    ``features[name]`` (N, d) per state part and ``observations``, ``targets[key]`` (N,),
    ``episodes`` and ``steps`` each row's episode position and step, for plots."""

    features: dict[str, np.ndarray]
    targets: dict[str, np.ndarray]
    episodes: np.ndarray
    steps: np.ndarray


def is_binary(y: np.ndarray) -> bool:
    """Whether a target is an event flag: booleans, or values all 0 or 1."""
    return y.dtype == bool or bool(np.isin(np.unique(y), (0, 1)).all())


def _standardise(train: np.ndarray, test: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean, std = train.mean(0), train.std(0)
    std = np.where(std > 1e-8, std, 1.0)
    return (train - mean) / std, (test - mean) / std


def ridge_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray, ridge: float = RIDGE) -> float:
    """Held-out R² of ridge regression y ~ w x + b (closed form, standardised features,
    penalty ``ridge`` per training row; the intercept unpenalised)."""
    a, b = _standardise(x_train.astype(np.float64), x_test.astype(np.float64))
    y = y_train.astype(np.float64)
    y_mean = y.mean()
    gram = a.T @ a + ridge * len(a) * np.eye(a.shape[1])
    w = np.linalg.solve(gram, a.T @ (y - y_mean))
    pred = b @ w + y_mean
    t = y_test.astype(np.float64)
    if _constant(t):
        return float("nan")  # a constant target on the held-out steps: R² undefined
    sst = ((t - t.mean()) ** 2).sum()
    return float(1 - ((t - pred) ** 2).sum() / sst)


def logistic_f1(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
                steps: int = LOGISTIC_STEPS) -> float:
    """Held-out F1 of class-balanced logistic regression (standardised features, ``steps``
    full-batch Adam steps from zero weights, L2 ``LOGISTIC_L2``; numpy, deterministic); 0
    when it predicts no event correctly, NaN when the held-out steps hold no event and it
    predicts none."""
    a, b = _standardise(x_train.astype(np.float64), x_test.astype(np.float64))
    y = y_train.astype(np.float64)
    pos = y.sum()
    if pos == 0 or pos == len(y):
        return f1_score(y_test.astype(bool), np.full(len(b), pos > 0))
    weight = np.where(y > 0, 0.5 / pos, 0.5 / (len(y) - pos))  # each class half the loss
    a1 = np.concatenate([a, np.ones((len(a), 1))], 1)
    w = np.zeros(a1.shape[1])
    m, v = np.zeros_like(w), np.zeros_like(w)
    b1, b2 = 0.9, 0.999
    for i in range(1, steps + 1):
        p = 0.5 * (1 + np.tanh(0.5 * (a1 @ w)))  # the logistic function, without overflow
        grad = a1.T @ (weight * (p - y)) + 2 * LOGISTIC_L2 * np.r_[w[:-1], 0.0]
        m = b1 * m + (1 - b1) * grad
        v = b2 * v + (1 - b2) * grad**2
        w -= LOGISTIC_LR * (m / (1 - b1**i)) / (np.sqrt(v / (1 - b2**i)) + 1e-8)
    pred = b @ w[:-1] + w[-1] > 0
    return f1_score(y_test.astype(bool), pred)


def _tree(x: np.ndarray, y: np.ndarray, w: np.ndarray, depth: int, min_leaf: int):
    """A CART node on rows (x, y, weights w): a leaf's prediction (bool) or (feature,
    threshold, left, right), the split that most lowers the weighted Gini impurity."""
    wpos, wall = float(w @ y), float(w.sum())
    leaf = wpos > 0.5 * wall
    if depth == 0 or len(y) < 2 * min_leaf or wpos in (0.0, wall):
        return leaf
    best, best_gain = None, 1e-12 * wall
    parent = 2 * wpos * (1 - wpos / wall)
    for f in range(x.shape[1]):
        thresholds = np.unique(np.quantile(x[:, f], np.linspace(0, 1, TREE_THRESHOLDS + 2)[1:-1]))
        left = x[:, f, None] <= thresholds[None]  # (rows, thresholds)
        n_left = left.sum(0)
        lw, lp = w @ left, (w * y) @ left
        rw, rp = wall - lw, wpos - lp
        with np.errstate(divide="ignore", invalid="ignore"):
            child = np.where(lw > 0, 2 * lp * (1 - lp / lw), 0.0) + np.where(rw > 0, 2 * rp * (1 - rp / rw), 0.0)
        gain = np.where((n_left >= min_leaf) & (len(y) - n_left >= min_leaf), parent - child, -np.inf)
        k = int(np.argmax(gain))
        if gain[k] > best_gain:
            best, best_gain = (f, float(thresholds[k])), gain[k]
    if best is None:
        return leaf
    f, t = best
    go = x[:, f] <= t
    return (f, t, _tree(x[go], y[go], w[go], depth - 1, min_leaf), _tree(x[~go], y[~go], w[~go], depth - 1, min_leaf))


def _tree_predict(node, x: np.ndarray) -> np.ndarray:
    if not isinstance(node, tuple):
        return np.full(len(x), bool(node))
    f, t, left, right = node
    go = x[:, f] <= t
    out = np.empty(len(x), bool)
    out[go], out[~go] = _tree_predict(left, x[go]), _tree_predict(right, x[~go])
    return out


def tree_f1(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray, depth: int = TREE_DEPTH,
            min_leaf: int = TREE_MIN_LEAF) -> float:
    """Held-out F1 of a class-balanced decision tree (CART, Gini impurity, each class half
    the weight, depth ``depth``, at least ``min_leaf`` training rows per leaf; deterministic)."""
    y = y_train.astype(bool)
    pos = y.sum()
    if pos == 0 or pos == len(y):
        return f1_score(y_test.astype(bool), np.full(len(x_test), pos > 0))
    w = np.where(y, 0.5 / pos, 0.5 / (len(y) - pos))
    node = _tree(x_train.astype(np.float64), y.astype(np.float64), w, depth, min_leaf)
    return f1_score(y_test.astype(bool), _tree_predict(node, x_test.astype(np.float64)))


def f1_score(truth: np.ndarray, pred: np.ndarray) -> float:
    """F1 of the positive class; NaN when there is neither a true nor a predicted event."""
    tp = float((truth & pred).sum())
    denom = float(truth.sum() + pred.sum())
    return float("nan") if denom == 0 else 2 * tp / denom


def _constant(v: np.ndarray, axis=None) -> np.ndarray | bool:
    """Whether values are constant up to rounding (float sums of equal values differ in the
    last bits, which would make R² and correlations of a constant huge or random)."""
    return np.ptp(v, axis=axis) <= 1e-9 * np.maximum(1.0, np.abs(v).max(axis=axis))


def correlations(features: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Pearson correlation of each column of ``features`` (N, d) with ``y`` (N,); 0 where a
    column or the target is constant."""
    f = features.astype(np.float64) - features.mean(0)
    t = y.astype(np.float64) - y.mean()
    if _constant(y.astype(np.float64)):
        return np.zeros(f.shape[1])
    denom = np.sqrt((f**2).sum(0) * (t**2).sum())
    ok = ~_constant(features.astype(np.float64), axis=0) & (denom > 0)
    return np.divide(f.T @ t, denom, out=np.zeros(f.shape[1]), where=ok)


@torch.no_grad()
def probe_data(model: LatentModel, data: Sequences, keys: Sequence[str], skip: int = 1) -> ProbeData:
    """Filter every episode of ``data`` (which must keep its raw episodes: ``keep_raw``) and
    pool its states, observations and ``infos[key]`` from step ``skip - 1`` on."""
    if data.raw is None:
        raise UsageError("probes need the recorded episodes (read the data with keep_raw)")
    if model.obs_dim != data.obs_dim or model.act_dim != data.act_dim:
        raise UsageError(f"model expects obs/act dims {model.obs_dim}/{model.act_dim}, data has {data.obs_dim}/{data.act_dim}")
    parts = model.state_parts()
    feats: dict[str, list[np.ndarray]] = {name: [] for name in (*parts, OBSERVATIONS)}
    targets: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    episodes, steps = [], []
    dev = next(model.parameters()).device
    was_training = model.training
    model.eval()
    try:
        for e, (x, u, i) in enumerate(zip(data.x, data.u, data.ids)):
            infos = data.raw[i].infos
            missing = [k for k in keys if k not in infos]
            if missing:
                known = ", ".join(sorted(infos)) or "none"
                raise UsageError(f"episode {i} records no info {missing[0]!r} (its infos: {known})")
            first = max(skip - 1, 0)
            if len(x) <= first:
                continue
            u_full = np.concatenate([u, np.zeros_like(u[:1])])  # the state after x_T does not use u_T
            states = model.filter(torch.from_numpy(x)[None].to(dev), torch.from_numpy(u_full)[None].to(dev))[0].cpu().numpy()
            for name, cols in parts.items():
                feats[name].append(states[first:, cols])
            feats[OBSERVATIONS].append(x[first:])
            for k in keys:
                targets[k].append(np.asarray(infos[k])[first:])
            episodes.append(np.full(len(x) - first, e))
            steps.append(np.arange(first, len(x)))
    finally:
        model.train(was_training)
    if not episodes:
        raise UsageError(f"no episode is longer than the {skip} steps the probes skip")
    return ProbeData({k: np.concatenate(v) for k, v in feats.items()}, {k: np.concatenate(v) for k, v in targets.items()},
                     np.concatenate(episodes), np.concatenate(steps))


def correlation_part(model: LatentModel) -> str:
    """The state part whose dimensions figure 2.10 correlates with a parameter: s where the
    model has switching variables, else its whole state."""
    parts = model.state_parts()
    return "s" if "s" in parts else list(parts)[-1]


def score_probes(model: LatentModel, train: ProbeData, test: ProbeData) -> dict:
    """Every key's read-out scores (module doc), plain JSON types: per key ``kind``
    (regression or classification), ``metric`` (r2 or f1), ``scores`` by feature set
    (classification: logistic; ``tree_scores`` the decision tree's), row counts, the event rate (classification) or the per-dimension correlations of
    ``correlation_part`` (regression: ``dims``, ``best_dim``, ``best``)."""
    out = {}
    corr_part = correlation_part(model)
    for key, y_train in train.targets.items():
        y_test = test.targets[key]
        binary = is_binary(np.concatenate([y_train, y_test]))
        entry = {"kind": "classification" if binary else "regression", "metric": "f1" if binary else "r2",
                 "train_steps": int(len(y_train)), "test_steps": int(len(y_test)), "scores": {}}
        if binary:
            entry["tree_scores"] = {}
        for name, xs in train.features.items():
            if binary:
                entry["scores"][name] = logistic_f1(xs, y_train.astype(bool), test.features[name], y_test.astype(bool))
                entry["tree_scores"][name] = tree_f1(xs, y_train, test.features[name], y_test)
            else:
                entry["scores"][name] = ridge_r2(xs, y_train, test.features[name], y_test)
        if binary:
            entry["event_rate"] = {"train": float(np.mean(y_train.astype(bool))), "test": float(np.mean(y_test.astype(bool)))}
        else:
            c = correlations(test.features[corr_part], y_test)
            best = int(np.argmax(np.abs(c)))
            entry["correlation"] = {"part": corr_part, "dims": c.tolist(), "best_dim": best, "best": float(c[best])}
        out[key] = entry
    return out


@dataclass
class ProbeSides:
    """The episodes probes are fitted on (``train``) and scored on (``test``), and what to
    tell the user about the choice."""

    train: Sequences
    test: Sequences
    how: str
    warnings: list[str]


def probe_sides(data: Sequences, meta: ModelMeta, seed: int = 0) -> ProbeSides:
    """Fit on the episodes of ``data`` the model trained on, score on those it did not
    (``evaluate.split``); when either side is empty (a file new to the model, or one it
    trained on whole) on halves of the episodes drawn by ``seed`` instead."""
    sides = {}
    for side in ("train", "val"):
        try:
            sides[side] = evaluation_split(data, meta, side).data
        except UsageError:  # no such episodes in data (or a checkpoint without a split record)
            sides[side] = None
    if sides["train"] is not None and sides["val"] is not None:
        return ProbeSides(sides["train"], sides["val"],
                          f"fitted on {len(sides['train'])} training episodes, scored on {len(sides['val'])} held-out ones", [])
    if len(data) < 2:
        raise UsageError("probes need at least 2 episodes (read-outs are fitted on some and scored on others)")
    which = "trained on none of these episodes" if sides["train"] is None else "trained on every episode"
    train, test = data.split(0.5, seed)
    return ProbeSides(train, test, f"fitted on {len(train)} episodes, scored on the other {len(test)}",
                      [f"the model {which}, so the probes split the episodes in halves (seed {seed})"])


def probe_model(model: LatentModel, data: Sequences, meta: ModelMeta, keys: Sequence[str], skip: int = 1,
                seed: int = 0) -> tuple[dict, ProbeData, list[str]]:
    """The probes of ``keys`` on ``data`` (read with ``keep_raw``) for the model of checkpoint
    metadata ``meta``: the metrics (``split``: how the episodes were chosen, ``skip``,
    ``keys``: ``score_probes``), the held-out data (for plots) and warnings."""
    sides = probe_sides(data, meta, seed)
    test = probe_data(model, sides.test, keys, skip=skip)
    scores = score_probes(model, probe_data(model, sides.train, keys, skip=skip), test)
    return {"split": sides.how, "skip": skip, "keys": scores}, test, sides.warnings
