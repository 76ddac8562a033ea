"""Map raw sensor streams and actions to [-1, 1] and back (thesis 3.6.2, Table 3.5)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from lssm_cli.config import transforms
from lssm_cli.config.robot import RobotConfig


class Normaliser:
    """Affine map of every feature dimension from its range [lo, hi] to [-1, 1].

    ``normalise`` applies the stream's transform, clips to the range (when the stream asks
    for it) and scales; ``denormalise`` is its exact inverse inside the range and returns
    features (post-transform values, e.g. 6D rotations), not raw quaternions.
    """

    def __init__(self, config: RobotConfig):
        self.config = config
        self._lo = {s.name: np.array([r[0] for r in s.ranges]) for s in config.streams}
        self._hi = {s.name: np.array([r[1] for r in s.ranges]) for s in config.streams}
        self._a_lo = np.array(config.action_low)
        self._a_hi = np.array(config.action_high)

    @property
    def stream_names(self) -> list[str]:
        return [s.name for s in self.config.streams]

    def features(self, name: str, raw: np.ndarray) -> np.ndarray:
        """Stream ``name`` after its transform, in physical units (..., feature_dim)."""
        s = self.config.stream(name)
        raw = np.asarray(raw, dtype=np.float64)
        if raw.shape[-1] != s.dim:
            raise ValueError(f"stream '{name}': last axis {raw.shape[-1]} != dim {s.dim}")
        if s.transform in transforms.WINDOW_TRANSFORMS and (raw.ndim < 2 or raw.shape[-2] != self.config.per_step(s)):
            raise ValueError(f"stream '{name}': transform {s.transform} needs a window of {self.config.per_step(s)} measurements")
        return transforms.apply(s.transform, raw, s.period)

    def normalise(self, name: str, raw: np.ndarray) -> np.ndarray:
        """Raw stream values (..., dim) to normalised features (..., feature_dim)."""
        f = self.features(name, raw)
        lo, hi = self._lo[name], self._hi[name]
        if self.config.stream(name).clip:
            f = np.clip(f, lo, hi)
        return 2.0 * (f - lo) / (hi - lo) - 1.0

    def denormalise(self, name: str, x: np.ndarray) -> np.ndarray:
        """Normalised features back to physical features (inverse of ``normalise``)."""
        lo, hi = self._lo[name], self._hi[name]
        return lo + (np.asarray(x, dtype=np.float64) + 1.0) * 0.5 * (hi - lo)

    def normalise_all(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Every configured stream of ``obs`` normalised."""
        return {n: self.normalise(n, obs[n]) for n in self.stream_names}

    def flatten(self, obs: Mapping[str, np.ndarray], goal: bool | None = None) -> np.ndarray:
        """Normalised streams concatenated in config order (..., sum of step feature dims).

        A stream faster than the control period arrives stacked, (..., per_step, dim), and
        is flattened oldest measurement first. ``goal=False`` keeps only state streams,
        ``goal=True`` only goal streams.
        """
        parts = []
        for s in self.config.streams:
            if goal is not None and s.goal != goal:
                continue
            f = self.normalise(s.name, obs[s.name])
            n = self.config.per_step(s)
            if n > 1 and s.transform not in transforms.WINDOW_TRANSFORMS:
                if f.shape[-2] != n:
                    raise ValueError(f"stream '{s.name}': {f.shape[-2]} stacked measurements, expected {n}")
                f = f.reshape(*f.shape[:-2], n * s.feature_dim)
            parts.append(f)
        return np.concatenate(parts, axis=-1)

    def normalise_action(self, u: np.ndarray) -> np.ndarray:
        """Actions in physical units to [-1, 1] (clipped to the limits)."""
        u = np.clip(np.asarray(u, dtype=np.float64), self._a_lo, self._a_hi)
        return 2.0 * (u - self._a_lo) / (self._a_hi - self._a_lo) - 1.0

    def denormalise_action(self, x: np.ndarray) -> np.ndarray:
        """Actions in [-1, 1] to physical units."""
        x = np.asarray(x, dtype=np.float64)
        return self._a_lo + (x + 1.0) * 0.5 * (self._a_hi - self._a_lo)
