"""Adaptation to an unannounced physics change (thesis 2.4.6, figure 2.9).

Episodes whose physics change once, at a known step t_c: the first transition under the new
parameters is x_{t_c} -> x_{t_c+1} (the time-varying envs' ``change_at``; ``change_steps``
reads t_c from the recorded parameters). The model filters each whole episode (posterior
means, ``sample=False``) and from every filter step t predicts h = 1..H steps open loop
under the recorded actions (the mean of ``samples`` sampled rollouts, as ``model_eval``).
The squared error of x_{t+h}, averaged over the observation dimensions and the episodes,
gives per horizon an RMSE curve over the offset r = t - t_c: at r >= 0 the filter has seen
r transitions of the new physics, at -h < r < 0 the prediction crosses the change. Control
episodes without a change give the same curve with nothing to adapt to; the fairest are
the same episodes under the new physics from the start (same seed, start state and actions:
``reset(options={"parameters": ...})`` of the time-varying envs), so that after the change
both curves see the same physics. Baseline ``static`` repeats x_t.

Recovery (``recovery_step``): the first offset r >= 0 from which the curve stays within
(1 + tol) of a reference until the window ends: the control curve at the same offsets, or
the pre-change level (the RMSE pooled over the offsets whose predictions end before the
change, r <= -h). None: not recovered within the window.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from lssm_cli.data.sequences import Sequences
from lssm_cli.data.store import Episode
from lssm_cli.errors import UsageError
from lssm_cli.evaluate.model_eval import check_inputs, model_device
from lssm_cli.models.base import LatentModel

TOL = 0.2
"""Default recovery tolerance: within 20% of the reference."""

_ROWS = 16384  # rollouts predicted in one batch


def change_steps(episodes: Sequence[Episode], keys: Sequence[str]) -> list[int | None]:
    """t_c of every episode: the first step i >= 1 whose recorded parameters ``keys``
    (``infos[key][i]``, in force for the transition x_i -> x_{i+1}) differ from step i-1's;
    None where they never change."""
    out: list[int | None] = []
    for ep in episodes:
        missing = [k for k in keys if k not in ep.infos]
        if missing:
            raise UsageError(f"episode {ep.id}: no recorded {missing[0]!r} in its infos")
        changed = np.zeros(len(ep.infos[keys[0]]) - 1, bool)
        for k in keys:
            v = np.asarray(ep.infos[k])
            changed |= v[1:] != v[:-1]
        idx = np.flatnonzero(changed)
        out.append(int(idx[0]) + 1 if len(idx) else None)
    return out


@torch.no_grad()
def launch_errors(model: LatentModel, data: Sequences, horizons: Sequence[int], samples: int = 20,
                  seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Squared prediction errors from every filter step of every episode: per episode an
    array (T+1-H, len(horizons)), row t the error of x_{t+h} predicted from the state
    filtered up to x_t (mean over the dimensions; NaN for t < the model's init_steps - 1),
    for the model and for the static baseline x_t. H = max(horizons)."""
    horizons = sorted({int(h) for h in horizons})
    init_steps = getattr(model.params, "init_steps", 1)
    check_inputs(model, data, init_steps, horizons, samples)
    hmax, cols, first = max(horizons), [h - 1 for h in horizons], init_steps - 1
    dev = model_device(model)
    lengths = [len(x) for x in data.x]
    if min(lengths) - hmax <= first:
        raise UsageError(f"an episode of {min(lengths)} observations is too short for horizon {hmax}")
    mine: list[np.ndarray] = [np.empty(0)] * len(data)
    was_training = model.training
    model.eval()
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for length in sorted(set(lengths)):  # episodes of one length in batches of ~_ROWS rollouts
                n = length - hmax  # launches t = 0 .. T - H
                same = [e for e, m in enumerate(lengths) if m == length]
                per = max(1, _ROWS // ((n - first) * samples))
                for i in range(0, len(same), per):
                    idx = same[i : i + per]
                    x = np.stack([data.x[e] for e in idx])
                    u = np.stack([data.u[e] for e in idx])
                    states = model.filter(torch.from_numpy(x[:, :n]).to(dev), torch.from_numpy(u[:, :n]).to(dev))
                    launch = np.arange(first, n)
                    future = torch.from_numpy(np.stack([u[:, t : t + hmax] for t in launch], 1)).to(dev)  # (B, L, H, A)
                    b, nl = len(idx), len(launch)
                    start = states[:, first:n].reshape(b * nl, -1).repeat_interleave(samples, 0)
                    mu, _ = model.predict(start, future.reshape(b * nl, hmax, -1).repeat_interleave(samples, 0))
                    mean = mu.reshape(b, nl, samples, hmax, -1).double().mean(2).cpu().numpy()
                    truth = np.stack([x[:, t + 1 : t + 1 + hmax] for t in launch], 1).astype(np.float64)
                    se = np.full((b, n, len(horizons)), np.nan)
                    se[:, first:] = ((mean - truth) ** 2).mean(-1)[..., cols]
                    for j, e in enumerate(idx):
                        mine[e] = se[j]
    finally:
        model.train(was_training)
    static = []
    for x in data.x:
        xs, n = x.astype(np.float64), len(x) - hmax
        static.append(np.stack([((xs[h : h + n] - xs[:n]) ** 2).mean(-1) for h in horizons], 1))
    return mine, static


def _curve(errors: Sequence[np.ndarray], change_at: Sequence[int], offsets: np.ndarray) -> np.ndarray:
    """RMSE (len(offsets), len(horizons)) over the episodes, aligned at their t_c."""
    return np.sqrt(np.mean([e[c + offsets] for e, c in zip(errors, change_at)], axis=0))


def _per_episode(change_at: int | Sequence[int | None], n: int) -> list[int]:
    steps = [change_at] * n if isinstance(change_at, (int, np.integer)) else list(change_at)
    if len(steps) != n:
        raise UsageError(f"{len(steps)} change steps for {n} episodes")
    if any(c is None for c in steps):
        raise UsageError("an episode has no change step (its physics never change)")
    return [int(c) for c in steps]


def adaptation_curves(model: LatentModel, data: Sequences, change_at: int | Sequence[int | None],
                      control: Sequences | None = None, horizons: Sequence[int] = (1, 10), before: int = 30,
                      after: int | None = None, samples: int = 20, seed: int = 0) -> dict:
    """RMSE curves over the offsets r = -before..after from the change (module doc), per
    horizon, for the model and the static baseline, on ``data`` (changed at ``change_at``:
    one step for all episodes or one per episode) and, with ``control``, on its episodes
    aligned at the same steps. ``after`` defaults to the most every episode covers. Plain
    JSON types; horizon keys are strings."""
    horizons = sorted({int(h) for h in horizons})
    hmax = max(horizons) if horizons else 1
    steps = _per_episode(change_at, len(data))
    sets = {"change": (data, steps)}
    if control is not None:  # aligned at the same step, or pairwise at each episode's
        sets["control"] = (control, _per_episode(change_at, len(control)))
    if before <= hmax:
        raise UsageError(f"before={before} leaves no launch whose {hmax}-step prediction ends before the change")
    first = getattr(model.params, "init_steps", 1) - 1
    room = min(len(x) - 1 - hmax - c for d, cs in sets.values() for x, c in zip(d.x, cs))
    after = room if after is None else after
    low = min(c for _, cs in sets.values() for c in cs) - before
    if after < 0 or after > room or low < first:
        raise UsageError(f"the window -{before}..{after} around the change does not fit every episode "
                         f"(launches from step {first}, at most {room} steps after the change)")
    offsets = np.arange(-before, after + 1)
    out: dict = {"offsets": offsets.tolist(), "horizons": horizons, "change_at": steps, "samples": samples,
                 "seed": seed, "model": {}, "static": {}}
    for name, (d, cs) in sets.items():
        mine, static = launch_errors(model, d, horizons, samples, seed)
        out[f"{name}_episodes"] = len(d)
        for key, errs in (("model", mine), ("static", static)):
            rmse = _curve(errs, cs, offsets)
            out[key][name] = {str(h): rmse[:, i].tolist() for i, h in enumerate(horizons)}
    return out


def recovery_step(curve: Sequence[float], reference: float | Sequence[float], tol: float = TOL,
                  atol: float = 0.0) -> int | None:
    """The first index i of ``curve`` (offsets 0, 1, ... after the change) from which every
    value is at most (1 + tol) times ``reference`` (one level, or a curve at the same
    offsets) plus ``atol``; None if the last one is not."""
    c = np.asarray(curve, dtype=np.float64)
    bad = np.flatnonzero(c > (1 + tol) * np.broadcast_to(np.asarray(reference, dtype=np.float64), c.shape) + atol)
    if not len(bad):
        return 0
    return None if bad[-1] == len(c) - 1 else int(bad[-1]) + 1


def _pool(c: np.ndarray, rows: np.ndarray) -> float:
    """The RMSE over the offsets ``rows`` of an RMSE curve (every offset has the same episodes)."""
    return float(np.sqrt(np.mean(c[rows] ** 2)))


def _smooth(c: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average over ``width`` offsets (fewer at the ends)."""
    if width <= 1:
        return c
    kernel = np.ones(width)
    return np.convolve(c, kernel, "same") / np.convolve(np.ones_like(c), kernel, "same")


def adaptation_summary(curves: dict, tol: float = TOL, soon: int = 10, late: int = 20, smooth: int = 1,
                       atol: float = 0.0) -> dict:
    """Per predictor (model, static) and horizon, from ``adaptation_curves``, RMSE pooled over
    windows of offsets: ``before`` (r <= -h: predictions ending before the change), ``after``
    (0 <= r < ``soon``), ``late`` (the last ``late`` offsets), each also on the control
    (``*_control``); ``at_change`` (r = 0), ``peak`` (the largest from r = -h + 1 on) and its
    offset; the recovery step (``recovery_step`` with ``tol``, ``atol``, both curves from r = 0
    on averaged over ``smooth`` offsets first) against the control curve and against the
    pre-change level (``recovery_pre``)."""
    r = np.asarray(curves["offsets"])
    zero = int(np.flatnonzero(r == 0)[0])
    late = min(late, len(r) - zero)  # from the change on at the most
    windows = {"after": (r >= 0) & (r < soon), "late": r >= r[-late]}
    out: dict = {"tol": tol, "atol": atol, "smooth": smooth, "after_offsets": [0, soon - 1],
                 "late_offsets": [int(r[-late]), int(r[-1])]}
    for key in ("model", "static"):
        out[key] = {}
        for h in curves["horizons"]:
            c = np.asarray(curves[key]["change"][str(h)])
            pre, crossing = _pool(c, r <= -h), r > -h
            s = {"before": pre, "at_change": float(c[zero]), "peak": float(c[crossing].max()),
                 "peak_offset": int(r[crossing][np.argmax(c[crossing])]),
                 "recovery_pre": recovery_step(_smooth(c[zero:], smooth), pre, tol, atol)}
            s.update({name: _pool(c, rows) for name, rows in windows.items()})
            if "control" in curves[key]:
                ctl = np.asarray(curves[key]["control"][str(h)])
                s.update({f"{name}_control": _pool(ctl, rows) for name, rows in windows.items()},
                         before_control=_pool(ctl, r <= -h),
                         recovery=recovery_step(_smooth(c[zero:], smooth), _smooth(ctl[zero:], smooth), tol, atol))
            out[key][str(h)] = s
    return out
