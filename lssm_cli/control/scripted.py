"""Scripted collection policies: they need no model and act in the action limits.

A policy is built from a name and parameters (``make_policy``), so it can be rebuilt
inside a worker process and recorded in a dataset's metadata.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from lssm_cli.errors import UsageError


class CollectionPolicy(Protocol):
    """What the collector needs of a policy."""

    name: str

    def params(self) -> dict[str, Any]:
        """Parameters, as recorded in the dataset."""

    def reset(self, rng: np.random.Generator, observation: Mapping[str, np.ndarray]) -> None:
        """Start an episode; all randomness comes from ``rng``."""

    def act(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The next action in physical units, inside the limits."""


class RandomPolicy:
    """Actions drawn uniformly and independently in the action limits at every step."""

    name = "random"

    def __init__(self, low: np.ndarray, high: np.ndarray):
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        self._rng = np.random.default_rng(0)

    def params(self) -> dict[str, Any]:
        return {}

    def reset(self, rng, observation) -> None:
        self._rng = rng

    def act(self, observation) -> np.ndarray:
        return self._rng.uniform(self.low, self.high)


class OUPolicy:
    """Ornstein-Uhlenbeck noise in the normalised action space (appendix A.1.2).

    x_{t+1} = (1 - damping) x_t + std * eps_t, eps_t ~ N(0, I), starting at x_0 = 0 every
    episode; the action is x clipped to [-1, 1] and scaled to the limits. The thesis uses
    damping 0.05 and std 0.2.
    """

    name = "ou"

    def __init__(self, low: np.ndarray, high: np.ndarray, damping: float = 0.05, std: float = 0.2):
        if not 0.0 < damping <= 1.0:
            raise UsageError(f"ou policy: damping must be in (0, 1], got {damping}")
        if std < 0.0:
            raise UsageError(f"ou policy: std must be >= 0, got {std}")
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        self.damping, self.std = float(damping), float(std)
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


def make_policy(
    name: str, low: np.ndarray, high: np.ndarray, params: Mapping[str, Any] | None = None
) -> CollectionPolicy:
    """Build the scripted policy ``name`` with ``params``; usage errors name the problem."""
    if name not in POLICIES:
        raise UsageError(f"unknown policy {name!r}; known: {', '.join(POLICIES)}")
    cls = POLICIES[name]
    params = dict(params or {})
    allowed = [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "low", "high")]
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        known = ", ".join(allowed) or "none"
        raise UsageError(f"policy {name!r} has no parameter {unknown[0]!r} (parameters: {known})")
    try:
        params = {k: float(v) for k, v in params.items()}
    except (TypeError, ValueError):
        raise UsageError(f"policy {name!r}: parameters must be numbers, got {params}") from None
    return cls(low, high, **params)
