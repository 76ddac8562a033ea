"""Model checkpoints: one file, tensors and plain JSON types only, written atomically.

The file is ``torch.save`` of ``{"meta": <JSON str>, "model": state_dict, "optimizer":
state_dict, "rng": tensor}`` and is always read with ``torch.load(weights_only=True)``,
which refuses pickled objects (code) instead of running them; there is no unsafe fallback.
``meta`` holds the format name and version, model kind, hyperparameters, dimensions, robot
config, training config and progress, and library versions.
"""

from __future__ import annotations

import datetime as _dt
import glob
import json
import os
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import torch

from lssm_cli._version import __version__
from lssm_cli.errors import LssmError

FORMAT_NAME = "lssm-model"
FORMAT_VERSION = 1


class CheckpointError(LssmError):
    """A file that is not a loadable lssm checkpoint."""


META_FIELDS: dict[str, dict[str, type]] = {
    "model": {"model": str, "step": int, "seed": int, "fit_config": dict, "dims": dict, "robot_config": dict},
    "mbac-policy": {"step": int, "seed": int, "params": dict, "model_fit_config": dict, "model_dims": dict, "robot_config": dict},
    "sac-policy": {"robot_config": dict, "actor": dict, "frame_stack": int, "action": dict},
}
"""The metadata each checkpoint kind cannot be loaded without, and their JSON types."""


@dataclass
class Checkpoint:
    """What a checkpoint file holds, weights not yet put into a model."""

    path: Path
    meta: dict[str, Any]
    model_state: dict[str, torch.Tensor]
    optimizer_state: Optional[dict[str, Any]]
    rng_state: Optional[torch.Tensor]


def save_checkpoint(
    path: str | Path,
    meta: dict[str, Any],
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
) -> None:
    """Write atomically: a temporary file beside ``path``, fsync, then rename over it, so a
    kill at any moment leaves the previous checkpoint or the new one. A symlink at ``path``
    stays; its target is replaced."""
    path = Path(os.path.realpath(path))
    meta = dict(meta)
    meta.update(
        format=FORMAT_NAME,
        format_version=FORMAT_VERSION,
        lssm_version=__version__,
        torch_version=torch.__version__,
        saved_at=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    )
    blob = {
        "meta": json.dumps(meta, sort_keys=True),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "rng": torch.get_rng_state(),
    }
    _remove_stale_temps(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(blob, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _remove_stale_temps(path: Path) -> None:
    """Delete temporary files of writers of ``path`` that no longer run (killed mid-save)."""
    for p in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        pid = p.name[len(path.name) + 2 : -4]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            p.unlink(missing_ok=True)
        except PermissionError:
            pass


def read_checkpoint(path: str | Path) -> Checkpoint:
    """Load safely (``weights_only=True``) and check the format; errors are one line."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not path.is_file():  # a FIFO would block the read below
        raise CheckpointError(f"{path}: not a regular file, so not an lssm checkpoint")
    if not is_checkpoint(path):
        raise CheckpointError(f"{path}: not an lssm checkpoint")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise CheckpointError(
            f"{path}: refused to load: it holds pickled objects, not only tensors and plain "
            "values (loading it could run code)"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: not an lssm checkpoint ({type(e).__name__})") from None
    if not isinstance(blob, dict) or not isinstance(blob.get("meta"), str):
        raise CheckpointError(f"{path}: not an lssm checkpoint")
    try:
        meta = json.loads(blob["meta"])
    except json.JSONDecodeError:
        raise CheckpointError(f"{path}: damaged checkpoint metadata") from None
    if meta.get("format") != FORMAT_NAME:
        raise CheckpointError(f"{path}: not an lssm model checkpoint")
    if int(meta.get("format_version", -1)) > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format version {meta['format_version']} is newer than this lssm reads ({FORMAT_VERSION}); upgrade lssm"
        )
    _check_meta(path, meta)
    if not isinstance(blob.get("model"), dict):
        raise CheckpointError(f"{path}: damaged checkpoint: no weights")
    return Checkpoint(path, meta, blob["model"], blob.get("optimizer"), blob.get("rng"))


def _check_meta(path: Path, meta: dict[str, Any]) -> None:
    kind = meta.get("kind")
    if not isinstance(kind, str):
        raise CheckpointError(f"{path}: damaged checkpoint metadata: no 'kind'")
    for key, typ in META_FIELDS.get(kind, {}).items():
        value = meta.get(key)
        if value is None:
            raise CheckpointError(f"{path}: damaged checkpoint metadata: no {key!r} (a {kind} checkpoint needs it)")
        if not isinstance(value, typ) or isinstance(value, bool):
            raise CheckpointError(f"{path}: damaged checkpoint metadata: {key!r} is not a JSON {typ.__name__}")


def load_weights(module: torch.nn.Module, state: dict[str, Any], path: str | Path,
                 into: str = "the model its metadata describes") -> None:
    """``module.load_state_dict(state)``, refusing weights (from ``path``) that do not fit
    the module (``into``, for the message) with one line naming the first few mismatched
    tensors and their count."""
    own = module.state_dict()
    bad = [f"{k} missing" for k in own if k not in state]
    bad += [f"{k} unexpected" for k in state if k not in own]
    bad += [f"{k} {_shape(state[k])} where the model has {tuple(v.shape)}" for k, v in own.items()
            if k in state and _shape(state[k]) != tuple(v.shape)]
    if bad:
        more = f", and {len(bad) - 3} more" if len(bad) > 3 else ""
        raise CheckpointError(f"{path}: weights do not fit {into}: "
                              f"{len(bad)} mismatched tensors ({'; '.join(bad[:3])}{more})")
    module.load_state_dict(state)


def _shape(value: Any) -> tuple[int, ...] | str:
    return tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__


def is_checkpoint(path: str | Path) -> bool:
    """Cheap test: a zip archive (torch.save's format) rather than HDF5."""
    try:
        with open(path, "rb") as f:
            return f.read(4) == b"PK\x03\x04"
    except OSError:
        return False
