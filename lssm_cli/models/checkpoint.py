"""Checkpoints: one file, tensors and plain JSON types only, written atomically.

The file is ``torch.save`` of ``{"meta": <JSON str>, "model": state_dict, "optimizer":
state_dict, "rng": tensor}`` and is always read with ``torch.load(weights_only=True)``,
which refuses pickled objects (code) instead of running them; there is no unsafe fallback.
``meta`` is typed per kind (``ModelMeta``, ``MBACPolicyMeta``, ``SACPolicyMeta``, plain
JSON types): the format name and version, the kind, what rebuilds the network, the robot
config, training progress and library versions. ``read_checkpoint(path, kind=...)`` reads
and validates it once, migrating older format versions (``MIGRATIONS``), and refuses a
checkpoint of another kind in one line.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import pickle
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Optional

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from lssm_cli._version import __version__
from lssm_cli.config.loader import format_validation_error
from lssm_cli.config.robot import RobotConfig
from lssm_cli.errors import LssmError, UsageError
from lssm_cli.outputs import remove_stale_temps

FORMAT_NAME = "lssm-model"
FORMAT_VERSION = 2
"""2: typed metadata per kind, the env named ``env_id`` by every kind (1: ``env`` in
sac-policy checkpoints)."""


class CheckpointError(LssmError):
    """A file that is not a loadable lssm checkpoint."""


class CheckpointKindError(CheckpointError, UsageError):
    """A checkpoint of another kind than the command needs (a usage error: exit code 2)."""


# -- typed metadata ----------------------------------------------------------------------


class _Meta(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, populate_by_name=True)


class CheckpointMeta(_Meta):
    """What every checkpoint records. ``format_version`` is the version the file was written
    in (its metadata is read in the current layout); ``save_checkpoint`` sets it and the
    version and time fields."""

    kind: str
    format: Literal["lssm-model"] = FORMAT_NAME
    format_version: int = FORMAT_VERSION
    lssm_version: str = __version__
    torch_version: str = ""
    saved_at: str = ""
    seed: int
    robot_config: dict[str, Any] = Field(description="The robot config the data were read through (``RobotConfig`` as JSON).")

    @field_validator("robot_config")
    @classmethod
    def _a_robot_config(cls, value: dict[str, Any]) -> dict[str, Any]:
        try:
            RobotConfig.model_validate(value)
        except ValidationError as e:
            raise ValueError(format_validation_error(e)) from None
        return value

    @property
    def robot(self) -> RobotConfig:
        return RobotConfig.model_validate(self.robot_config)


class ModelDims(_Meta):
    """Dimensions a model was built for."""

    obs: int
    act: int
    goal: int
    state: int


class ModelMeta(CheckpointMeta):
    """A latent model (``lssm fit-model``)."""

    kind: Literal["model"] = "model"
    model: str = Field(description="Model kind (``models.MODELS``).")
    fit_config: dict[str, Any] = Field(description="The ``FitConfig`` fitted (model, preset, overrides).")
    params: Optional[dict[str, Any]] = Field(None, description="The resolved model hyperparameters (for reading).")
    train: Optional[dict[str, Any]] = Field(None, description="The resolved training settings (for reading).")
    dims: ModelDims
    step: int
    datasets: list[str] = []
    train_episodes: Optional[int] = None
    val_episodes: Optional[int] = None
    split: Optional[dict[str, Any]] = Field(None, description="``sequences.split_record`` of the fit; None before split records.")
    val: dict[str, float] = {}
    numpy_rng: Optional[dict[str, Any]] = None


class MBACPolicyMeta(CheckpointMeta):
    """An MBAC policy (``lssm fit-policy``); it carries its model."""

    kind: Literal["mbac-policy"] = "mbac-policy"
    env_id: str
    step: int
    params: dict[str, Any] = Field(description="The resolved ``MBACParams``.")
    model_checkpoint: str
    model_kind: str
    model_fit_config: dict[str, Any]
    model_dims: ModelDims
    model_step: int
    datasets: list[str] = []
    command_range: Optional[list[list[float]]] = Field(None, description="[low, high] per command (``action_range=data``).")
    metrics: dict[str, float] = {}


class SACAction(_Meta):
    dim: int
    low: list[float]
    high: list[float]
    layout: str


class SACActor(_Meta):
    """What rebuilds the stable-baselines3 actor."""

    library: str
    class_: str = Field(alias="class")
    policy: str
    net_arch: list[int]
    activation: str
    obs_dim: int
    act_dim: int
    use_sde: bool
    log_std_init: float
    clip_mean: float


class SACPolicyMeta(CheckpointMeta):
    """A SAC baseline policy (``lssm fit-policy --algo sac``): the SB3 actor's weights."""

    kind: Literal["sac-policy"] = "sac-policy"
    algo: Literal["sac"] = "sac"
    env_id: str
    hyperparameters: dict[str, Any]
    env_steps: int
    episodes: int
    return_mean_last100: Optional[float]
    wall_time_s: float
    frame_stack: int
    observation: dict[str, Any]
    action: SACAction
    actor: SACActor
    library_versions: dict[str, str] = {}


META_TYPES: dict[str, type[CheckpointMeta]] = {"model": ModelMeta, "mbac-policy": MBACPolicyMeta, "sac-policy": SACPolicyMeta}
"""The metadata of each checkpoint kind."""

_WHAT = {"model": "a model", "mbac-policy": "an MBAC policy", "sac-policy": "a SAC policy"}


def _v1_to_v2(meta: dict[str, Any]) -> dict[str, Any]:
    """sac-policy checkpoints named their env ``env``."""
    if "env" in meta and "env_id" not in meta:
        meta = {k: v for k, v in meta.items() if k != "env"} | {"env_id": meta["env"]}
    return meta


MIGRATIONS: dict[int, Callable[[dict[str, Any]], dict[str, Any]]] = {1: _v1_to_v2}
"""Format version v -> the function that turns its metadata into that of v + 1."""


def parse_meta(meta: dict[str, Any], path: str | Path = "checkpoint", kind: str | tuple[str, ...] | None = None) -> CheckpointMeta:
    """The typed metadata of a checkpoint's JSON ``meta`` (any supported format version),
    refused (``CheckpointKindError``) unless its kind is ``kind`` (one, or a tuple of
    kinds; None: any); one line naming ``path`` and the first problem where it is damaged."""
    version = meta.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise CheckpointError(f"{path}: damaged checkpoint metadata: no 'format_version'")
    if version > FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version} is newer than this lssm reads ({FORMAT_VERSION}); upgrade lssm")
    if version < min(MIGRATIONS, default=FORMAT_VERSION):
        raise CheckpointError(f"{path}: damaged checkpoint metadata: format version {version} never existed")
    for v in range(version, FORMAT_VERSION):
        meta = MIGRATIONS[v](meta)
    found = meta.get("kind")
    if not isinstance(found, str):
        raise CheckpointError(f"{path}: damaged checkpoint metadata: no 'kind'")
    if found not in META_TYPES:
        raise CheckpointError(f"{path}: unknown checkpoint kind {found!r}; known: {', '.join(META_TYPES)}")
    _check_kind(path, found, kind)
    try:
        return META_TYPES[found].model_validate(meta)
    except ValidationError as e:
        raise CheckpointError(f"{path}: damaged checkpoint metadata: {_first_problem(e, found)}") from None


def _check_kind(path: str | Path, found: str, kind: str | tuple[str, ...] | None) -> None:
    kinds = (kind,) if isinstance(kind, str) else kind
    if kinds is None or found in kinds:
        return
    policies = all(k.endswith("-policy") for k in kinds) and len(kinds) > 1
    what = "a policy" if policies else " or ".join(_WHAT.get(k, f"a {k}") for k in kinds)
    raise CheckpointKindError(f"{path}: holds a {found} checkpoint, not {what}")


_JSON_NAMES = {"int": "int", "string": "str", "float": "float", "bool": "bool", "list": "list", "dict": "dict", "model": "dict"}


def _first_problem(err: ValidationError, kind: str) -> str:
    e = err.errors()[0]
    loc = ".".join(str(p) for p in e["loc"])
    typ = e["type"]
    if typ == "missing":
        return f"no {loc!r} (a {kind} checkpoint needs it)"
    if typ == "extra_forbidden":
        return f"unexpected key {loc!r}"
    base = typ.split("_")[0]
    if typ.endswith(("_type", "_parsing")) and base in _JSON_NAMES:
        return f"{loc!r} is not a JSON {_JSON_NAMES[base]}"
    return f"{loc}: {e['msg'].removeprefix('Value error, ')}"


# -- the file --------------------------------------------------------------------------


@dataclass
class Checkpoint:
    """What a checkpoint file holds, weights not yet put into a model."""

    path: Path
    meta: CheckpointMeta
    model_state: dict[str, torch.Tensor]
    optimizer_state: Optional[dict[str, Any]]
    rng_state: Optional[torch.Tensor]

    def expect(self, kind: str | tuple[str, ...]) -> "Checkpoint":
        """This checkpoint, refused (``CheckpointKindError``) unless of ``kind``."""
        _check_kind(self.path, self.meta.kind, kind)
        return self


def save_checkpoint(
    path: str | Path,
    meta: CheckpointMeta,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
) -> None:
    """Write atomically: a temporary file beside ``path``, fsync, then rename over it, so a
    kill at any moment leaves the previous checkpoint or the new one. A symlink at ``path``
    stays; its target is replaced. ``meta`` is validated again (a ``model_copy(update=...)``
    is not) and stamped with the format and library versions and the time."""
    path = Path(os.path.realpath(path))
    fields = meta.model_dump(by_alias=True) | dict(
        format=FORMAT_NAME,
        format_version=FORMAT_VERSION,
        lssm_version=__version__,
        torch_version=torch.__version__,
        saved_at=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    )
    type(meta).model_validate(fields)
    blob = {
        "meta": json.dumps(fields, sort_keys=True),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "rng": torch.get_rng_state(),
    }
    remove_stale_temps(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(blob, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_checkpoint(path: str | Path | Checkpoint, kind: str | tuple[str, ...] | None = None) -> Checkpoint:
    """Load safely (``weights_only=True``), check the format and read the typed metadata
    (``parse_meta``: a checkpoint of another kind than ``kind`` is refused); errors are one
    line. A ``Checkpoint`` already read is returned as it is, its kind checked."""
    if isinstance(path, Checkpoint):
        return path.expect(kind) if kind is not None else path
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
        raw = json.loads(blob["meta"])
    except json.JSONDecodeError:
        raise CheckpointError(f"{path}: damaged checkpoint metadata") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT_NAME:
        raise CheckpointError(f"{path}: not an lssm model checkpoint")
    meta = parse_meta(raw, path, kind)
    if not isinstance(blob.get("model"), dict):
        raise CheckpointError(f"{path}: damaged checkpoint: no weights")
    return Checkpoint(path, meta, blob["model"], blob.get("optimizer"), blob.get("rng"))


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
