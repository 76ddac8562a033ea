"""Summaries of checkpoints (models and policies) for ``lssm info``: plain JSON types only."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lssm_cli.models.checkpoint import read_checkpoint


def describe_checkpoint(path: str | Path) -> dict[str, Any]:
    """Kind, model, hyperparameters, training progress, data and versions of a checkpoint."""
    meta = read_checkpoint(path).meta
    d: dict[str, Any] = {"file": str(path), "robot": meta.get("robot_config", {}).get("name")}
    common = ("kind", "format_version", "seed", "saved_at", "lssm_version", "torch_version")
    kind_keys = {
        "model": ("model", "step", "params", "train", "dims", "datasets", "train_episodes", "val_episodes", "val", "fit_config"),
        "mbac-policy": ("step", "params", "metrics", "env_id", "datasets", "model_checkpoint", "model_kind", "model_step", "model_dims"),
        "sac-policy": ("env", "env_steps", "episodes", "hyperparameters", "return_mean_last100", "wall_time_s", "frame_stack"),
    }
    for k in common + kind_keys.get(meta.get("kind"), ()):
        d[k] = meta.get(k)
    return d
