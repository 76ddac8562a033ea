"""Scripted collection policies: they need no model and act in the action limits.

A policy is built from a name and parameters (``make_policy``), so it can be rebuilt
inside a worker process and recorded in a dataset's metadata; each policy's ``Params``
(pydantic) defines its parameters, the ``policy`` section of ``lssm collect --set``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from lssm_cli.config.loader import format_validation_error
from lssm_cli.errors import UsageError

M = TypeVar("M", bound=BaseModel)


class CollectionPolicy(Protocol):
    """What the collector needs of a policy."""

    name: str

    def params(self) -> dict[str, Any]:
        """Parameters, as recorded in the dataset."""

    def reset(self, rng: np.random.Generator, observation: Mapping[str, np.ndarray]) -> None:
        """Start an episode; all randomness comes from ``rng``."""

    def act(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The next action in physical units, inside the limits."""

    # Optional: ``reset_info(info)``, called by the collector after ``reset`` with the env's
    # reset info (privileged, e.g. panda-sim's ``goal_joint_angles``; ``ReachPolicy``).


class RandomParams(BaseModel):
    """The random policy has no parameters."""

    model_config = ConfigDict(extra="forbid")


class RandomPolicy:
    """Actions drawn uniformly and independently in the action limits at every step."""

    name = "random"
    Params = RandomParams

    def __init__(self, low: np.ndarray, high: np.ndarray, params: RandomParams | None = None):
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        self._rng = np.random.default_rng(0)

    def params(self) -> dict[str, Any]:
        return {}

    def reset(self, rng, observation) -> None:
        self._rng = rng

    def act(self, observation) -> np.ndarray:
        return self._rng.uniform(self.low, self.high)


class OUParams(BaseModel):
    """Parameters of the Ornstein-Uhlenbeck collection policy (appendix A.1.2)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    damping: float = Field(0.05, gt=0, le=1, description="Pull of the noise back to 0 per step (thesis: 0.05).")
    std: float = Field(0.2, ge=0, description="Standard deviation of the noise added per step, in the normalised action space (thesis: 0.2).")


class OUPolicy:
    """Ornstein-Uhlenbeck noise in the normalised action space (appendix A.1.2).

    x_{t+1} = (1 - damping) x_t + std * eps_t, eps_t ~ N(0, I), starting at x_0 = 0 every
    episode; the action is x clipped to [-1, 1] and scaled to the limits.
    """

    name = "ou"
    Params = OUParams

    def __init__(self, low: np.ndarray, high: np.ndarray, params: OUParams | None = None):
        p = params or OUParams()
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        self.damping, self.std = float(p.damping), float(p.std)
        self._rng = np.random.default_rng(0)
        self._x = np.zeros_like(self.low)

    def params(self) -> dict[str, Any]:
        return {"damping": self.damping, "std": self.std}

    def reset(self, rng, observation) -> None:
        self._rng = rng
        self._x = np.zeros_like(self.low)

    def noise(self) -> np.ndarray:
        """The next noise x_{t+1}, normalised (unclipped)."""
        self._x = (1.0 - self.damping) * self._x + self.std * self._rng.standard_normal(self._x.shape)
        return self._x

    def act(self, observation) -> np.ndarray:
        u = np.clip(self.noise(), -1.0, 1.0)
        return self.low + (u + 1.0) * 0.5 * (self.high - self.low)


class ReachParams(BaseModel):
    """Parameters of the reaching exploration policy (panda-sim)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    gain: float = Field(1.0, gt=0, description="P gain towards the goal's joint angles, (rad/s) per rad.")
    std: float = Field(0.02, ge=0, description="Standard deviation of the OU noise added per step, in the normalised action space.")
    damping: float = Field(0.05, gt=0, le=1, description="Pull of the OU noise back to 0 per step.")
    fraction: float = Field(1.0, ge=0, le=1, description="Probability that an episode reaches; the others are random-policy episodes.")


class ReachPolicy:
    """Exploration that visits the goals (panda-sim), as the drone's PID flights do (3.5.1).

    A joint-space P controller towards the goal's IK joint angles, u = gain (q_goal - q),
    plus OU noise (``OUPolicy``'s, in the normalised action space), clipped to the limits.
    A data-collection script only: it reads the env's privileged ``goal_joint_angles``
    from the reset info (``reset_info``), which no learned policy sees. Each episode
    reaches with probability ``fraction``, else acts as ``RandomPolicy`` (coverage).
    """

    name = "reach"
    Params = ReachParams

    def __init__(self, low: np.ndarray, high: np.ndarray, params: ReachParams | None = None):
        self.p = params or ReachParams()
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        self._noise = OUPolicy(low, high, OUParams(damping=self.p.damping, std=self.p.std))
        self._random = RandomPolicy(low, high)
        self._goal: np.ndarray | None = None
        self._reaching = True

    def params(self) -> dict[str, Any]:
        return self.p.model_dump()

    def reset(self, rng, observation) -> None:
        self._reaching = bool(rng.uniform() < self.p.fraction)
        self._noise.reset(rng, observation)
        self._random.reset(rng, observation)
        self._goal = None

    def reset_info(self, info: Mapping[str, Any]) -> None:
        if "goal_joint_angles" not in info:
            raise UsageError("the reach policy needs an env that reports goal_joint_angles (panda-sim)")
        self._goal = np.asarray(info["goal_joint_angles"], float)

    def act(self, observation) -> np.ndarray:
        if not self._reaching:
            return self._random.act(observation)
        if self._goal is None:
            raise UsageError("the reach policy needs an env that reports goal_joint_angles (panda-sim)")
        u = self.p.gain * (self._goal - np.asarray(observation["joint_angles"], float))
        return np.clip(u + self._noise.noise() * 0.5 * (self.high - self.low), self.low, self.high)


POLICIES = {"random": RandomPolicy, "ou": OUPolicy, "reach": ReachPolicy}


def policy_params(name: str, model: type[M], params: Mapping[str, Any] | None) -> M:
    """``params`` validated as the parameters (``model``) of the policy ``name``; usage
    errors name the problem."""
    params = dict(params or {})
    unknown = sorted(set(params) - set(model.model_fields))
    if unknown:
        known = ", ".join(model.model_fields) or "none"
        raise UsageError(f"policy {name!r} has no parameter {unknown[0]!r} (parameters: {known})")
    try:
        return model(**params)
    except ValidationError as e:
        raise UsageError(f"policy {name!r}: {format_validation_error(e)}") from None


def make_policy(
    name: str, low: np.ndarray, high: np.ndarray, params: Mapping[str, Any] | None = None
) -> CollectionPolicy:
    """Build the scripted policy ``name`` with ``params``; usage errors name the problem."""
    if name not in POLICIES:
        raise UsageError(f"unknown policy {name!r}; known: {', '.join(POLICIES)}")
    cls = POLICIES[name]
    return cls(low, high, policy_params(name, cls.Params, params))
