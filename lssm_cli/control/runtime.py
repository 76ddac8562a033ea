"""Learned policies at run time: load a policy checkpoint and act in an environment.

Every policy kind implements the collector's ``CollectionPolicy`` protocol
(``lssm_cli.control.scripted``): ``name``, ``params()``, ``reset(rng, observation)`` and
``act(observation) -> action`` on raw observations and physical actions, so `lssm collect
--policy policy.ckpt` and `lssm evaluate policy.ckpt --env ...` treat them alike.

Checkpoint kinds (``meta.kind``): ``mbac-policy`` (model-based actor-critic, carries its
filter) and ``sac-policy`` (stable-baselines3 SAC actor weights, no pickle).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, field_validator

from lssm_cli.control.pid import PIDGoalParams, PIDParams, make_pid_explorer
from lssm_cli.control.scripted import POLICIES, make_policy, policy_params
from lssm_cli.errors import LssmError, UsageError

DRONE_POLICIES = ("pid", "pid-goal")
"""Scripted policies of the drone (``lssm_cli.control.pid``)."""

POLICY_KINDS = {
    "mbac-policy": "lssm_cli.control.mbac:MBACRuntime",
    "sac-policy": "lssm_cli.control.sac:SACRuntime",
}


class LearnedPolicyParams(BaseModel):
    """Parameters of a learned policy (a checkpoint) while it collects."""

    model_config = ConfigDict(extra="forbid")

    deterministic: bool = Field(False, description="Act with the policy's mean instead of sampling from it.")
    planner: Optional[Literal["mppi", "grad"]] = Field(None, description="Plan every action in the policy's model (MBAC), warm-started from the policy (control.planner): mppi (sampled) or grad (gradient ascent on the imagined return); none: the policy acts.")
    planner_settings: dict[str, Any] = Field({}, description="The planner's settings (PlannerParams: samples, horizon, iterations, ...), e.g. {\"samples\": 64}.")

    @field_validator("planner_settings")
    @classmethod
    def _known_settings(cls, v: dict[str, Any]) -> dict[str, Any]:
        if v:
            from lssm_cli.control.planner import PlannerParams  # torch: only where a planner is set

            PlannerParams(**v)
        return v


def collection_params_model(name: str) -> type[BaseModel]:
    """The parameters (pydantic model) of the collection policy ``name``: a scripted one's
    or, for a checkpoint file, ``LearnedPolicyParams``; an unknown name is a usage error."""
    if name in DRONE_POLICIES:
        return PIDGoalParams if name == "pid-goal" else PIDParams
    if name in POLICIES:
        return POLICIES[name].Params
    if not Path(name).is_file():
        raise UsageError(f"unknown policy {name!r}; known: {', '.join([*POLICIES, *DRONE_POLICIES])}, or a policy checkpoint file")
    return LearnedPolicyParams


def load_policy(source, deterministic: bool = True, planner: str | None = None, planner_params: dict | None = None):
    """A ``CollectionPolicy`` from a policy checkpoint (a path, or a ``Checkpoint`` already
    read); ``deterministic`` acts with the policy's mean, else samples (exploration while
    collecting). ``planner`` (``mppi`` or ``grad``) plans each action in the policy's model instead
    (``lssm_cli.control.planner``, MBAC only)."""
    from lssm_cli.models.checkpoint import read_checkpoint  # torch: only for learned policies

    kinds = tuple(POLICY_KINDS)
    ck = read_checkpoint(source, kind=kinds)
    module, cls = POLICY_KINDS[ck.meta.kind].split(":")
    try:
        runtime = getattr(importlib.import_module(module), cls)
    except ImportError as e:
        raise LssmError(f"{ck.path}: cannot load a {ck.meta.kind}: {e}") from None
    policy = runtime.from_checkpoint(ck, deterministic=deterministic)
    if planner is not None:
        from lssm_cli.control.planner import attach_planner  # torch: only for learned policies

        attach_planner(policy, planner, planner_params)
    return policy


def make_collection_policy(name: str, robot, params: dict | None = None):
    """A scripted policy by name (``random``, ``ou``) or a learned one from a checkpoint
    path. Learned policies sample from their action distribution while collecting unless
    ``params`` sets ``deterministic`` (``LearnedPolicyParams``)."""
    params = dict(params or {})
    if name in DRONE_POLICIES:
        return make_pid_explorer(robot, params, goal=name == "pid-goal")
    if name in POLICIES:
        return make_policy(name, robot.action_low, robot.action_high, params)
    path = Path(name)
    p = policy_params(name, collection_params_model(name), params)
    policy = load_policy(path, deterministic=p.deterministic, planner=p.planner, planner_params=p.planner_settings)
    expected = getattr(policy, "robot_config", None)
    if expected is not None and not reads_from(expected, robot):
        raise UsageError(f"{path}: the policy was trained for another robot config")
    return policy


def reads_from(policy_robot, robot) -> bool:
    """Whether a policy trained with ``policy_robot`` can act on ``robot``'s observations:
    the same actions and control period, and each of its streams recorded alike (a config
    may read a subset of the streams, as the drone's Mocap configs do)."""
    if policy_robot == robot:
        return True
    if policy_robot.actions != robot.actions or policy_robot.control_period != robot.control_period:
        return False
    have = {s.name: (s.dim, s.period) for s in robot.streams}
    return all(have.get(s.name) == (s.dim, s.period) for s in policy_robot.streams)
