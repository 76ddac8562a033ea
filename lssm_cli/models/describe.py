"""Summaries of checkpoints (models and policies) for ``lssm info``, and ``describe`` of
any file it is given: plain JSON types only."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py

from lssm_cli.data.describe import describe_dataset
from lssm_cli.errors import DatasetError, UsageError
from lssm_cli.models.checkpoint import is_checkpoint, read_checkpoint

CHECKPOINT_SUFFIXES = (".ckpt", ".pt", ".pth")
"""Files read as checkpoints when they are neither a torch archive nor HDF5."""


def describe(path: str | Path) -> dict[str, Any]:
    """``describe_checkpoint`` or ``describe_dataset``, by what the file holds (a torch
    archive or HDF5), else by its suffix; a FIFO or device is refused before it is opened
    (reading one could block for ever)."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file")
    if path.is_dir():
        raise UsageError(f"{path}: is a directory, not a dataset or checkpoint file")
    if not path.is_file():
        raise UsageError(f"{path}: not a regular file (a FIFO, socket or device), so not a dataset or checkpoint")
    if is_checkpoint(path) or (path.suffix in CHECKPOINT_SUFFIXES and not h5py.is_hdf5(path)):
        return describe_checkpoint(path)
    return describe_dataset(path)


def describe_checkpoint(path: str | Path) -> dict[str, Any]:
    """Kind, model, hyperparameters, training progress, data and versions of a checkpoint."""
    meta = read_checkpoint(path).meta
    d: dict[str, Any] = {"file": str(path), "robot": meta.robot_config.get("name")}
    common = ("kind", "format_version", "seed", "saved_at", "lssm_version", "torch_version")
    kind_keys = {
        "model": ("model", "step", "params", "train", "dims", "datasets", "train_episodes", "val_episodes", "val", "fit_config"),
        "mbac-policy": ("step", "params", "metrics", "env_id", "datasets", "model_checkpoint", "model_kind", "model_step", "model_dims"),
        "sac-policy": ("env_id", "env_steps", "episodes", "hyperparameters", "return_mean_last100", "wall_time_s", "frame_stack"),
    }
    fields = meta.model_dump(by_alias=True)
    return d | {k: fields[k] for k in common + kind_keys[meta.kind]}
