"""What ``lssm fit-model`` fits: the model kind, its size preset, the model's
hyperparameters (each model's ``Params``) and the training settings (Table A.4).

Torch-free, so the CLI takes its options' defaults and help from these fields. As a config
tree (``--set``, ``--print-config``): ``kind``, ``preset``, ``model.<param>``,
``train.<setting>``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

from lssm_cli.config.loader import format_validation_error
from lssm_cli.config.presets import TRAIN_PRESETS
from lssm_cli.config.tree import Tree
from lssm_cli.errors import ConfigError, UsageError
from lssm_cli.models import model_class


class TrainParams(BaseModel):
    """Optimisation settings (Table A.4)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    batch_size: int = Field(256, ge=1, description="Windows per batch.")
    lr: float = Field(3e-4, gt=0, description="Adam learning rate.")
    lr_decay_rate: float = Field(0.97, gt=0, le=1, description="Learning-rate factor every lr_decay_steps.")
    lr_decay_steps: int = Field(2000, ge=1, description="Steps between learning-rate decays.")
    min_window: int = Field(40, ge=1, description="Shortest training window (steps).")
    max_window: int = Field(80, ge=1, description="Longest training window (steps); clipped to the episodes.")
    val_fraction: float = Field(0.1, ge=0, lt=1, description="Share of episodes held out for validation.")
    val_windows: int = Field(64, ge=1, description="Validation windows evaluated at each log step.")
    log_every: int = Field(50, ge=1, description="Steps between metrics lines (and validation).")
    checkpoint_every: int = Field(200, ge=1, description="Steps between checkpoints.")
    grad_clip: float = Field(100.0, gt=0, description="Gradient norm clip.")
    threads: int = Field(0, ge=0, description="torch CPU threads (0: torch's default). Small models run fastest on 1.")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="Where to train: auto (CUDA where torch sees a GPU, else the CPU), cpu or cuda; under torchrun each process takes the GPU of its LOCAL_RANK. The C++ loops of the fused SLDS-DVBF recursion are CPU-only: on a GPU it runs its Python loops.")
    relabel_goals: float = Field(0.0, ge=0, le=1, description="Share of training windows whose goal is replaced by one recorded elsewhere in the data, rewards recomputed by the env's compute_reward (thesis 3.5.1).")
    relabel_hindsight: float = Field(0.0, ge=0, le=1, description="Of the relabelled windows, the share whose goal is the one the robot achieves at a random step of the same window (the env's achieved_goal) instead of one recorded elsewhere: steps at and near the goal, which random goals rarely give.")

    @model_validator(mode="after")
    def _windows_in_order(self) -> "TrainParams":
        if self.max_window < self.min_window:
            raise ValueError(f"max_window ({self.max_window}) is below min_window ({self.min_window})")
        return self


class FitConfig(BaseModel):
    """What ``lssm fit-model`` fits: model kind, preset, overrides and training settings
    (the format of ``--config`` files and of a model checkpoint's ``fit_config``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    model: str = Field("slds-dvbf", description="Model kind: slds-dvbf, dvbf-fusion (one linear system), rssm or lstm.")
    preset: str = Field("small", description="Named sizes: small (tests, CPU demo), thesis (Table A.4), or pendulum-tv, reacher-tv, cheetah-tv (Table A.3), maze-3ball (Table A.2).")
    params: dict[str, Any] = Field(default_factory=dict, description="Model hyperparameters overriding the preset.")
    train: dict[str, Any] = Field(default_factory=dict, description="Training settings overriding the preset.")

    _resolved: tuple[str, Any] | None = PrivateAttr(None)

    def resolve(self, source: str = "model config") -> tuple[Any, TrainParams]:
        """Validated (model params, train params): preset, then overrides; errors start
        with ``source`` (what the settings came from). Resolved once per config (cached)."""
        key = self.model_dump_json()
        if self._resolved is None or self._resolved[0] != key:
            self._resolved = (key, self._resolve(source))
        return self._resolved[1]

    def _resolve(self, source: str) -> tuple[Any, TrainParams]:
        try:
            cls = model_class(self.model)
        except UsageError as e:
            raise ConfigError(f"{source}: {e}") from None
        presets = cls.presets
        if self.preset not in presets or self.preset not in TRAIN_PRESETS:
            raise ConfigError(f"{source}: unknown preset {self.preset!r}; known: {', '.join(presets)}")
        try:
            params = cls.Params(**{**presets[self.preset], **self.params})
            train = TrainParams(**{**TRAIN_PRESETS[self.preset], **self.train})
        except ValidationError as e:
            raise ConfigError(f"{source}: {format_validation_error(e)}") from None
        return params, train

    def resolved(self) -> "FitConfig":
        """This config with every hyperparameter and training setting spelled out (what a
        checkpoint records: it resolves to the same values whatever the presets become)."""
        params, train = self.resolve()
        return FitConfig(model=self.model, preset=self.preset, params=params.model_dump(), train=train.model_dump())

    def tree(self) -> dict[str, Any]:
        """The resolved settings as ``--set`` names them: kind, preset, model, train."""
        params, train = self.resolve()
        return {"kind": self.model, "preset": self.preset, "model": params.model_dump(), "train": train.model_dump()}

    def updated(self, values: dict[str, Any], source: str = "--set") -> "FitConfig":
        """This config with the values of a settings tree (``tree``'s names) on top."""
        try:
            config = FitConfig(
                model=values.get("kind", self.model), preset=values.get("preset", self.preset),
                params={**self.params, **values.get("model", {})}, train={**self.train, **values.get("train", {})},
            )
        except ValidationError as e:
            raise ConfigError(f"{source}: {format_validation_error(e)}") from None
        config.resolve(source)
        return config


def fit_tree(kind: str | None, source: str = "--model") -> Tree:
    """The settings tree of a fit of a ``kind`` model (``--set`` paths); ``kind`` None: its
    shape only (the model section without its fields). Errors start with ``source``."""
    params: Any = {}
    if kind is not None:
        try:
            params = model_class(kind).Params
        except UsageError as e:
            raise ConfigError(f"{source}: {e}") from None
    return {"kind": FitConfig.model_fields["model"], "preset": FitConfig.model_fields["preset"],
            "model": params, "train": TrainParams}


def fit_legacy(key: str, value: Any) -> list[tuple[str, Any]] | None:
    """Old ``--set`` spellings of a fit: ``model=rssm`` (the kind), ``params.z_dim=32`` and
    ``z_dim=32`` (model hyperparameters)."""
    if key == "model":
        return [("kind", value)]
    if key.startswith("params."):
        return [("model." + key.removeprefix("params."), value)]
    if "." not in key:
        return [("model." + key, value)]
    return None
