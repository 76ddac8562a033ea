"""Robot configuration: action spec and sensor streams with their normalisation ranges.

A ``RobotConfig`` describes a robot as its logs see it, so the same file serves a simulator
and the real robot. Ranges are the normalisation ranges of thesis Table 3.5 (Panda) and
Table 3.2 (drone): each feature dimension is mapped from [lo, hi] to [-1, 1].
"""

from __future__ import annotations

import json
import math
from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from lssm_cli.config import transforms

Range = tuple[float, float]


def per_step(control_period: float, period: float) -> int:
    """Measurements of a stream with ``period`` per model step: round(step / period), >= 1
    (the slot rule that fills them is ``lssm_cli.data.multirate``)."""
    return max(1, int(round(control_period / period)))


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ActionDim(_Strict):
    """One actuator command."""

    name: str = Field(description="Name of the command, e.g. 'j1'.")
    unit: str = Field(default="", description="Physical unit of the command, e.g. 'rad/s'.")
    low: float = Field(description="Lowest command the robot accepts, in `unit`.")
    high: float = Field(description="Highest command the robot accepts, in `unit`.")

    @model_validator(mode="after")
    def _check_limits(self) -> "ActionDim":
        if not (math.isfinite(self.low) and math.isfinite(self.high)) or self.low >= self.high:
            raise ValueError(
                f"action '{self.name}': limits [{self.low}, {self.high}] need low < high"
            )
        return self


class SensorStream(_Strict):
    """One named sensor stream, recorded raw at its own measurement period."""

    name: str = Field(
        pattern=r"^[A-Za-z_][A-Za-z0-9_]*$",
        description="Identifier of the stream; the HDF5 dataset name under `observations/`.",
    )
    dim: int = Field(ge=1, description="Dimension of one raw measurement as recorded.")
    period: float = Field(gt=0, description="Measurement period in seconds.")
    unit: str = Field(default="", description="Physical unit of the raw measurement.")
    window: Optional[int] = Field(
        default=None, ge=1,
        description=(
            "Measurements per step given to the model, newest last; default "
            "round(control_period / period). A window transform reduces them to one feature "
            "vector (e.g. the last 5 rangefinder readings, thesis 3.5.1)."
        ),
    )
    transform: Optional[Literal["quat_xyzw_to_rot6d", "quat_wxyz_to_rot6d", "pose_xyzw_to_pos_rot6d", "pose_xyzw_to_body_pos_rot6d", "lidar24_wma_velocity"]] = Field(
        default=None,
        description=(
            "Transform applied to each measurement before normalisation: a quaternion (x, y, "
            "z, w or w, x, y, z order) to the 6D rotation representation of Zhou et al. "
            "(thesis 3.5.1, 3.6.2); a pose (x, y, z, qx, qy, qz, qw) to position and 6D "
            "rotation, the position optionally in the body's frame (R^T p, thesis 3.5.1); "
            "lidar24_wma_velocity: a window of drone-sim's 24 ranges to their weighted moving "
            "average and a body-frame velocity estimate (LiDARVel, thesis 3.5.1)."
        ),
    )
    ranges: list[Range] = Field(
        description=(
            "Normalisation range [lo, hi] per feature dimension (after `transform`); "
            "lo maps to -1 and hi to +1."
        )
    )
    labels: Optional[list[str]] = Field(
        default=None, description="Optional name per feature dimension, used in messages."
    )
    clip: bool = Field(
        default=True, description="Clip features to their range before normalising."
    )
    goal: bool = Field(
        default=False,
        description="The stream describes the task goal rather than the robot's state.",
    )
    description: str = Field(default="", description="Free text for people.")

    @property
    def feature_dim(self) -> int:
        """Dimension after the transform: the width the model sees."""
        return transforms.output_dim(self.transform, self.dim)

    def label(self, i: int) -> str:
        """Human name of feature dimension ``i`` (0-based)."""
        return self.labels[i] if self.labels else str(i)

    @field_validator("ranges")
    @classmethod
    def _finite(cls, ranges: list[Range]) -> list[Range]:
        for lo, hi in ranges:
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError("ranges must be finite numbers")
        return ranges

    @model_validator(mode="after")
    def _check(self) -> "SensorStream":
        if self.transform is not None and self.dim != transforms.input_dim(self.transform):
            raise ValueError(
                f"stream '{self.name}': transform {self.transform} needs dim "
                f"{transforms.input_dim(self.transform)}, got {self.dim}"
            )
        n = self.feature_dim
        if len(self.ranges) != n:
            raise ValueError(
                f"stream '{self.name}': {len(self.ranges)} ranges given, "
                f"{n} feature dimensions expected"
            )
        if self.labels is not None and len(self.labels) != n:
            raise ValueError(
                f"stream '{self.name}': {len(self.labels)} labels given, {n} expected"
            )
        for i, (lo, hi) in enumerate(self.ranges):
            if lo >= hi:
                name = f" ({self.labels[i]})" if self.labels else ""
                raise ValueError(
                    f"stream '{self.name}' dimension {i}{name}: range [{lo}, {hi}] "
                    f"needs lo < hi"
                )
        return self


class RobotConfig(_Strict):
    """A robot: its control period, its commands and its sensor streams."""

    name: str = Field(description="Name of the robot configuration, e.g. 'panda-sim'.")
    control_period: float = Field(gt=0, description="Seconds between two actions.")
    actions: list[ActionDim] = Field(min_length=1, description="Commands, in order.")
    streams: list[SensorStream] = Field(min_length=1, description="Sensor streams, in order.")
    description: str = Field(default="", description="Free text for people.")

    @model_validator(mode="after")
    def _unique(self) -> "RobotConfig":
        for kind, names in (
            ("stream", [s.name for s in self.streams]),
            ("action", [a.name for a in self.actions]),
        ):
            dup = sorted({n for n in names if names.count(n) > 1})
            if dup:
                raise ValueError(f"duplicate {kind} names: {', '.join(dup)}")
        return self

    @property
    def action_dim(self) -> int:
        return len(self.actions)

    @property
    def action_low(self) -> list[float]:
        return [a.low for a in self.actions]

    @property
    def action_high(self) -> list[float]:
        return [a.high for a in self.actions]

    def stream(self, name: str) -> SensorStream:
        for s in self.streams:
            if s.name == name:
                return s
        raise KeyError(name)

    def _resolve(self, stream: SensorStream | str) -> SensorStream:
        return self.stream(stream) if isinstance(stream, str) else stream

    def per_step(self, stream: SensorStream | str) -> int:
        """Measurements of a stream per control step, stacked as the model's input:
        round(control_period / period), at least 1 (a 9 ms stream at 72 ms gives 8; thesis
        Table 3.2's effective dimension is ``per_step * dim``)."""
        s = self._resolve(stream)
        return s.window or per_step(self.control_period, s.period)

    def obs_shape(self, stream: SensorStream | str) -> tuple[int, ...]:
        """Shape of one step's raw observation of a stream: (dim,), or (per_step, dim),
        oldest measurement first, when the stream is faster than the control period."""
        s = self._resolve(stream)
        n = self.per_step(s)
        return (s.dim,) if n == 1 else (n, s.dim)

    def step_feature_dim(self, stream: SensorStream | str) -> int:
        """Model inputs a stream gives per step: per_step * feature_dim (feature_dim for a
        window transform, which reduces the window)."""
        s = self._resolve(stream)
        return s.feature_dim if s.transform in transforms.WINDOW_TRANSFORMS else self.per_step(s) * s.feature_dim

    def to_json(self) -> str:
        """Canonical JSON (sorted keys), as stored in datasets and checkpoints."""
        return json.dumps(self.model_dump(mode="json"), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "RobotConfig":
        return cls.model_validate_json(text)
