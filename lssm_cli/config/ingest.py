"""The import mapping of ``lssm import``: which parts of a robot log make each stream, the
actions, rewards and episodes (docs/real-robot.md).

It lives in the robot config file as a top-level ``import:`` section (which
``load_robot_config`` leaves out of the ``RobotConfig``) or in a file of its own
(``--mapping``). Field paths name a message field (``orientation.x``, ``pose`` for all the
numbers of a message in declaration order, ``ranges[0:8]`` for a slice) or a table column
(CSV, LeRobot: ``x`` is the column ``x`` or the columns ``x[0]``, ``x[1]``, ... in order).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from lssm_cli.config.loader import format_validation_error, read_mapping
from lssm_cli.config.robot import RobotConfig
from lssm_cli.config.tree import merge
from lssm_cli.errors import ConfigError, UsageError

SECTION = "import"
"""The key of the mapping in a robot config file."""

UNIT_FACTORS = {
    ("deg", "rad"): math.pi / 180, ("deg/s", "rad/s"): math.pi / 180,
    ("mm", "m"): 1e-3, ("cm", "m"): 1e-2, ("mm/s", "m/s"): 1e-3,
    ("g", "m/s^2"): 9.80665, ("mV", "V"): 1e-3,
}
"""Unit conversions applied without a ``scale``: (log unit, robot config unit) -> factor."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class FieldSource(_Strict):
    """Where one stream (or the actions) comes from in the log."""

    topic: str = Field(
        default="",
        description="Topic (rosbag), CSV file stem (a directory of CSV files); '' for one wide CSV file or LeRobot.",
    )
    fields: list[str] = Field(
        min_length=1,
        description="Message field paths or columns, their values concatenated in order per message.",
    )
    unit: Optional[str] = Field(
        default=None,
        description="Unit of the values in the log; default the robot config's. A known pair (deg -> rad, mm -> m, ...) converts itself; any other needs `scale`.",
    )
    scale: Optional[float] = Field(default=None, description="Factor from the log's unit to the robot config's.")
    stamp: Literal["log", "header"] = Field(
        default="log",
        description="Arrival time: the bag's log (receive) time, or the message's header.stamp (rosbag only).",
    )
    stacked: bool = Field(
        default=False,
        description="Each message holds a step's whole stack of n measurements, oldest first (LeRobot frames): "
                    "they are unstacked to times t - (n-1-j) * period.",
    )
    max_gap: Optional[float] = Field(
        default=None, gt=0,
        description="Longest silence in seconds inside an episode; default max_gap_periods periods.",
    )


class ActionSource(FieldSource):
    """Where the commands come from."""

    ticks: int = Field(
        default=1, ge=1,
        description="Commands per control step: a step's action is `ticks` commands, tick-major (drone-sim: 8 of 9 ms).",
    )


class FlagSource(_Strict):
    """A per-step reward or flag: the last value recorded before the next step."""

    topic: str = Field(default="", description="Topic or CSV file stem ('' for one wide CSV file or LeRobot).")
    field: str = Field(description="Message field path or column.")


class EpisodeCut(_Strict):
    """How the log is cut into episodes."""

    by: Literal["none", "marker", "column", "gap", "length"] = Field(
        default="none",
        description="none: the whole log is one episode; marker: every message on `topic` starts one; column: "
                    "rows grouped by the value of the column `topic` (tables; LeRobot: episode_index); gap: a "
                    "new one after `gap` seconds without commands; length: `length` steps each.",
    )
    topic: str = Field(default="", description="The marker topic (by: marker) or the column (by: column).")
    gap: Optional[float] = Field(default=None, gt=0, description="Seconds without commands that end an episode (by: gap).")
    length: Optional[int] = Field(default=None, ge=1, description="Steps per episode (by: length).")

    @model_validator(mode="after")
    def _needs(self) -> "EpisodeCut":
        need = {"marker": "topic", "column": "topic", "gap": "gap", "length": "length"}.get(self.by)
        if need and not getattr(self, need):
            raise ValueError(f"episodes by {self.by} needs '{need}'")
        return self


class ImportMapping(_Strict):
    """How a robot log becomes lssm episodes (``lssm import``)."""

    env_id: str = Field(default="", description="Env id stored in the dataset; default 'robot/<robot config name>'.")
    streams: dict[str, FieldSource] = Field(description="Robot config stream name -> where it comes from.")
    actions: ActionSource = Field(description="Where the commands come from.")
    rewards: Optional[FlagSource] = Field(default=None, description="Per-step reward; zeros without one.")
    terminations: Optional[FlagSource] = Field(default=None, description="Per-step 'terminated' flag; none without one.")
    truncations: Optional[FlagSource] = Field(
        default=None, description="Per-step 'truncated' flag; without one the last step of an episode not terminated.")
    episodes: EpisodeCut = Field(default_factory=EpisodeCut, description="How the log is cut into episodes.")
    steps: Literal["grid", "actions"] = Field(
        default="grid",
        description="grid: a step every control period from an episode's first command, commands resampled by "
                    "holding the last one; actions: every `ticks` commands start a step at their time (LeRobot frames).",
    )
    time_column: str = Field(default="time", description="Time column of CSV files (LeRobot: 'timestamp').")
    time_unit: Literal["s", "ms", "us", "ns"] = Field(default="s", description="Unit of the CSV time column.")
    max_gap_periods: float = Field(
        default=5.0, gt=0, description="Default longest silence of a stream inside an episode, in its periods.")

    def check_against(self, robot: RobotConfig, where: str = "import") -> None:
        """ConfigErrors for streams the robot lacks or the mapping misses, and for units
        that neither match the robot config's nor convert."""
        names = [s.name for s in robot.streams]
        extra = sorted(set(self.streams) - set(names))
        if extra:
            raise ConfigError(f"{where}.streams: {', '.join(extra)} not in robot config '{robot.name}' (it has {', '.join(names)})")
        missing = [n for n in names if n not in self.streams]
        if missing:
            raise ConfigError(f"{where}.streams: no source for robot stream(s) {', '.join(missing)}")
        for s in robot.streams:
            self.factor(self.streams[s.name], s.unit, f"{where}.streams.{s.name}")
        for a in robot.actions:
            self.factor(self.actions, a.unit, f"{where}.actions ({a.name})")
        if robot.action_dim % self.actions.ticks:
            raise ConfigError(f"{where}.actions.ticks: {self.actions.ticks} does not divide the {robot.action_dim} action dimensions")

    @staticmethod
    def factor(src: FieldSource, unit: str, where: str) -> float:
        """The factor from the log's values to the robot config's ``unit``."""
        if src.scale is not None:
            return src.scale
        if src.unit is None or not unit or src.unit == unit:
            return 1.0
        f = UNIT_FACTORS.get((src.unit, unit))
        if f is None:
            raise ConfigError(f"{where}: the log's unit '{src.unit}' is not the robot config's '{unit}'; give a scale")
        return f


def with_overrides(mapping: ImportMapping, overrides: dict) -> ImportMapping:
    """``mapping`` with ``--set import.*`` overrides (a nested dict) merged in; a usage error
    where the result does not validate."""
    if not overrides:
        return mapping
    try:
        return ImportMapping.model_validate(merge(mapping.model_dump(), overrides))
    except ValidationError as e:
        raise UsageError(f"--set import: {format_validation_error(e)}") from None


def load_import_mapping(config: str | Path, mapping: str | Path | None = None) -> ImportMapping:
    """The mapping from the file ``mapping`` (its top level, or its ``import`` section), else
    from the ``import`` section of the robot config file ``config``."""
    path = Path(mapping if mapping is not None else config)
    data = read_mapping(path)
    if mapping is None or SECTION in data:
        if SECTION not in data:
            raise ConfigError(f"{path}: no '{SECTION}' section; add one or pass --mapping (see docs/real-robot.md)")
        data, where = data[SECTION], SECTION
    else:
        where = ""
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: '{SECTION}' must be a mapping")
    try:
        return ImportMapping.model_validate(data)
    except ValidationError as e:
        msg = format_validation_error(e)
        raise ConfigError(f"{path}: {where + '.' if where else ''}{msg}") from None
