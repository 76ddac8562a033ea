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

    def act(self, observation) -> np.ndarray:
        self._x = (1.0 - self.damping) * self._x + self.std * self._rng.standard_normal(self._x.shape)
        u = np.clip(self._x, -1.0, 1.0)
        return self.low + (u + 1.0) * 0.5 * (self.high - self.low)


POLICIES = {"random": RandomPolicy, "ou": OUPolicy}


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
