"""The settings of ``lssm train`` (Algorithm 1): the loop's own, and the model, training
and MBAC settings of the fits it runs.

Torch-free, so the CLI takes its options' defaults and help from these fields. As a config
tree (``--set``, ``--print-config``): ``loop.<setting>``, ``model.<param>``,
``train.<setting>``, ``mbac.<param>``; a run folder's ``loop.json`` keeps ``LoopParams``
(``params``, the model and MBAC sections as overrides) and the resolved tree (``config``).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from lssm_cli.config.loader import format_validation_error
from lssm_cli.config.tree import Tree
from lssm_cli.control.runtime import LearnedPolicyParams
from lssm_cli.control.settings import MBACFit, MBACParams, resolve_params
from lssm_cli.errors import ConfigError, LssmError, UsageError
from lssm_cli.models.settings import FitConfig, TrainParams, fit_tree

SECTIONS = {"policy": "mbac", "model_params": "model", "model_train": "train"}
"""The ``LoopParams`` fields holding another section's overrides, and that section."""


class LoopParams(BaseModel):
    """Settings of the learn-to-control loop (Table A.4, Panda column by default)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    env_steps: int = Field(60000, ge=1, description="Environment steps in total (thesis: 60,000).")
    initial_steps: int = Field(1000, ge=1, description="Env steps of the initial random-policy dataset.")
    collect_steps: int = Field(200, ge=1, description="Env steps per collection with the current policy.")
    iterations: int = Field(100, ge=1, description="Model and policy updates between collections.")
    initial_model_steps: int = Field(1000, ge=0, description="Model updates on the initial dataset before the loop.")
    eval_every: int = Field(5000, ge=1, description="Env steps between evaluations.")
    eval_episodes: int = Field(10, ge=1, description="Episodes per evaluation (fixed seeds).")
    buffer_capacity: int = Field(60000, ge=1, description="Replay buffer: fits use the latest episodes holding at most this many env steps.")
    model: str = copy.copy(FitConfig.model_fields["model"])
    model_preset: str = copy.copy(FitConfig.model_fields["preset"])
    policy_preset: str = copy.copy(MBACFit.model_fields["preset"])
    policy: dict[str, Any] = Field(default_factory=dict, description="MBAC parameter overrides on the presets (the mbac section).")
    initial_policy: str = Field("random", description="Policy of the initial dataset: random, ou, or pid on drone-sim (thesis 3.5.1: a PID explores, the learned policy collects the rest).")
    robot: Optional[str] = Field(None, description="Robot config file the model reads the data through (e.g. examples/robots/drone-mocapvel.yaml); default: the env's own, which also records the data.")
    model_params: dict[str, Any] = Field(default_factory=dict, description="Model hyperparameter overrides on the preset (the model section).")
    model_train: dict[str, Any] = Field(default_factory=dict, description="Model training overrides (the train section).")
    collect_policy: LearnedPolicyParams = Field(default_factory=LearnedPolicyParams, description="How the learned policy collects: deterministic, planner (mppi or grad: plan every action in the model), planner_settings, e.g. --set loop.collect_policy.planner=mppi --set 'loop.collect_policy.planner_settings={\"samples\": 64, \"policy_samples\": 8}'.")

    @model_validator(mode="before")
    @classmethod
    def _critic_is_mbacs(cls, data: Any) -> Any:
        """``critic`` was a loop setting (in older loop.json files): it is MBAC's."""
        if isinstance(data, dict) and "critic" in data:
            data = dict(data)
            data["policy"] = {**(data.get("policy") or {}), "critic": data.pop("critic")}
        return data

    def fit_config(self) -> FitConfig:
        """The model fit the loop runs."""
        return FitConfig(model=self.model, preset=self.model_preset, params=self.model_params, train=self.model_train)

    def mbac(self, env_id: str | None) -> MBACParams:
        """The MBAC settings of the loop's policy fits on ``env_id``."""
        return resolve_params(self.policy_preset, self.policy, source="mbac", env_id=env_id)

    def tree(self, env_id: str | None) -> dict[str, Any]:
        """The resolved settings as ``--set`` names them: loop, model, train, mbac."""
        params, train = self.fit_config().resolve()
        loop = self.model_dump(exclude=set(SECTIONS))
        return {"loop": loop, "model": params.model_dump(), "train": train.model_dump(), "mbac": self.mbac(env_id).model_dump()}

    def updated(self, values: dict[str, Any]) -> "LoopParams":
        """These settings with the values of a settings tree (``tree``'s names) on top."""
        data = {**self.model_dump(), **values.get("loop", {})}
        for field, section in SECTIONS.items():
            data[field] = {**data[field], **values.get(section, {})}
        try:
            return LoopParams(**data)
        except ValidationError as e:
            raise ConfigError(f"loop settings: {format_validation_error(e)}") from None


def read_loop_state(state_file: str | Path) -> tuple[dict[str, Any], LoopParams]:
    """A run folder's ``loop.json``: the state and its settings; one line where it is
    damaged (not JSON, no settings, settings that do not validate)."""
    try:
        state = json.loads(Path(state_file).read_text())
        return state, LoopParams(**state["params"])
    except (OSError, ValueError, KeyError, TypeError):  # ValidationError is a ValueError
        raise LssmError(f"{state_file}: damaged loop state") from None


def loop_tree(kind: str | None) -> Tree:
    """The settings tree of a loop fitting ``kind`` models (``--set`` paths); ``kind`` None:
    its shape only."""
    loop = {k: f for k, f in LoopParams.model_fields.items() if k not in SECTIONS}
    return {"loop": loop, "model": fit_tree(kind, "loop.model")["model"], "train": TrainParams, "mbac": MBACParams}


def loop_legacy(key: str, value: Any) -> list[tuple[str, Any]] | None:
    """Old ``lssm train --set`` spellings: a loop setting without its section
    (``iterations=100``), ``policy={...}``, ``model_params={...}``, ``model_train={...}``
    (JSON objects of another section's settings) and ``critic=mc`` (MBAC's)."""
    if "." in key:
        return None
    if key in SECTIONS:
        if not isinstance(value, dict):
            raise UsageError(f"--set {key}=...: expected a JSON object of {SECTIONS[key]} settings")
        return [(f"{SECTIONS[key]}.{k}", v) for k, v in value.items()]
    if key == "critic":
        return [("mbac.critic", value)]
    return [(f"loop.{key}", value)]
