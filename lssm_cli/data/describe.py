"""Summaries of datasets for ``lssm info``: plain JSON types only (checkpoints:
``lssm_cli.models.describe``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lssm_cli.config.normalise import Normaliser
from lssm_cli.data.store import DatasetReader

def _minmax(lo: np.ndarray | None, hi: np.ndarray | None, x: np.ndarray):
    xlo, xhi = x.min(axis=0), x.max(axis=0)
    if lo is None:
        return xlo, xhi
    return np.minimum(lo, xlo), np.maximum(hi, xhi)


def describe_dataset(path: str | Path) -> dict[str, Any]:
    """Episodes, steps, streams (shapes, configured and observed ranges), actions, returns,
    robot, collection runs and seeds of the dataset at ``path``.

    Per stream, ``observed_min``/``observed_max`` are over the raw values; ``features``
    compares each feature dimension (after the transform) with its normalisation range,
    ``outside_range`` being the share of values the normaliser clips.
    """
    with DatasetReader(path) as r:
        h = r.header
        robot = h.robot_config
        obs_lo: dict[str, Any] = {s.name: None for s in robot.streams}
        obs_hi: dict[str, Any] = dict(obs_lo)
        feat_lo: dict[str, Any] = dict(obs_lo)
        feat_hi: dict[str, Any] = dict(obs_lo)
        outside = {s.name: np.zeros(s.feature_dim) for s in robot.streams}
        count = dict.fromkeys(outside, 0)  # measurements per stream (stacked ones count each)
        norm = Normaliser(robot)
        act_lo = act_hi = None
        lengths, returns = [], []
        terminated = truncated = 0
        for ep in r.episodes():
            for s in robot.streams:
                raw = np.reshape(ep.observations[s.name], (-1, s.dim))
                obs_lo[s.name], obs_hi[s.name] = _minmax(obs_lo[s.name], obs_hi[s.name], raw)
                f = norm.features(s.name, raw)
                feat_lo[s.name], feat_hi[s.name] = _minmax(feat_lo[s.name], feat_hi[s.name], f)
                lo, hi = np.array(s.ranges).T
                outside[s.name] += ((f < lo) | (f > hi)).sum(axis=0)
                count[s.name] += len(raw)
            act_lo, act_hi = _minmax(act_lo, act_hi, ep.actions)
            lengths.append(ep.num_steps)
            returns.append(float(np.sum(ep.rewards)))
            terminated += int(ep.terminations.any())
            truncated += int(ep.truncations.any())
    n = len(lengths)

    def stats(v: list[float]) -> dict[str, float] | None:
        if not v:
            return None
        a = np.asarray(v, dtype=float)
        return {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max())}

    streams = []
    for s in robot.streams:
        streams.append(
            {
                "name": s.name,
                "shape": list(robot.obs_shape(s)),
                "feature_dim": s.feature_dim,
                "period_s": s.period,
                "unit": s.unit,
                "transform": s.transform,
                "goal": s.goal,
                "range": [list(rg) for rg in s.ranges],
                "observed_min": None if obs_lo[s.name] is None else obs_lo[s.name].tolist(),
                "observed_max": None if obs_hi[s.name] is None else obs_hi[s.name].tolist(),
                "features": [
                    {
                        "label": s.label(j),
                        "range": list(s.ranges[j]),
                        "observed_min": None if feat_lo[s.name] is None else float(feat_lo[s.name][j]),
                        "observed_max": None if feat_hi[s.name] is None else float(feat_hi[s.name][j]),
                        "outside_range": float(outside[s.name][j] / count[s.name]) if count[s.name] else 0.0,
                    }
                    for j in range(s.feature_dim)
                ],
            }
        )
    actions = [
        {
            "name": a.name,
            "unit": a.unit,
            "limits": [a.low, a.high],
            "observed_min": None if act_lo is None else float(act_lo[j]),
            "observed_max": None if act_hi is None else float(act_hi[j]),
        }
        for j, a in enumerate(robot.actions)
    ]
    return {
        "kind": "dataset",
        "file": str(h.path),
        "format_version": h.format_version,
        "created_at": h.created_at,
        "lssm_version": h.lssm_version,
        "env_id": h.env_id,
        "robot": robot.name,
        "control_period_s": robot.control_period,
        "episodes": n,
        "steps": int(sum(lengths)),
        "episode_length": stats(lengths),
        "episodes_terminated": terminated,
        "episodes_truncated": truncated,
        "return": stats(returns),
        "collection_policy": h.collection_policy,
        "collection_policy_params": h.collection_policy_params,
        "seed": h.seed,
        "collections": h.collections,
        "streams": streams,
        "actions": actions,
    }
