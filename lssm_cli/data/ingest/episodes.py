"""From a robot log to episodes: clean each stream, cut episodes, put steps on the control
period, resample the commands, stack the streams by the multi-rate slot rule.

Rules (docs/real-robot.md):
- Steps (``steps: grid``): step k of an episode is observed at t_k = t_0 + k * control_period,
  t_0 the episode's first command. Tick j of step k's action is the last command recorded
  by t_k + (j + 1/2) * control_period / ticks (hold the last command; a step without a new
  one repeats the previous). The episode has T steps: as many as there are steps with a
  command in them, at most as many as the streams' measurements cover (t_T not after the
  last measurement).
- Steps (``steps: actions``): every ``ticks`` commands start a step at the first one's
  time; the last group only marks the final observation (LeRobot's last frame has no
  next observation), so G groups give T = G - 1 steps.
- Streams keep their measurements at native rate in ``measurements/`` (times since t_0),
  from the lookback window before t_0 that the first stacks need, to t_T; the per-step
  observations are ``multirate.assemble`` of them.
- Rewards and flags: step k's value is the last one recorded before t_{k+1}.
- Bad samples (NaN, a wrong number of values, a time going back) stop the import with one
  line naming topic, field and time, or with ``drop`` are left out and counted; an episode
  with a gap longer than ``max_gap`` in a stream (or its commands) stops it or is dropped.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from lssm_cli.config.ingest import FieldSource, FlagSource, ImportMapping
from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.ingest.sources import Log, TableLog
from lssm_cli.data.multirate import assemble
from lssm_cli.data.store import Episode
from lssm_cli.errors import ConfigError, DatasetError

_EPS = 1e-9


def _ns(t: np.ndarray) -> np.ndarray:
    """Times since an episode's start rounded to whole nanoseconds (bags' resolution), so a
    measurement recorded at a step's time compares equal to it whatever the float noise."""
    return np.round(np.asarray(t) * 1e9) / 1e9


@dataclass
class Problems:
    """Bad samples and episodes: raised (``drop=False``) or counted."""

    drop: bool
    samples: Counter = field(default_factory=Counter)  # reason -> count
    episodes: Counter = field(default_factory=Counter)

    def sample(self, message: str, reason: str, count: int) -> None:
        if not self.drop:
            raise DatasetError(message)
        self.samples[reason] += count

    def episode(self, message: str, reason: str) -> None:
        if not self.drop:
            raise DatasetError(message)
        self.episodes[reason] += 1

    @property
    def dropped_samples(self) -> int:
        return sum(self.samples.values())

    @property
    def dropped_episodes(self) -> int:
        return sum(self.episodes.values())


@dataclass
class Channel:
    """A cleaned topic: (N,) increasing times (s, the log's clock) and (N, width) values."""

    topic: str
    times: np.ndarray
    values: np.ndarray


def _label(log: Log, topic: str, fields: Sequence[str]) -> str:
    where = log.label(topic)
    return f"{log.name}: {where + ', ' if where else ''}field{'s' if len(fields) > 1 else ''} {', '.join(fields)}"


def read_channel(log: Log, topic: str, fields: Sequence[str], width: int, stamp: str, scale: float,
                 problems: Problems, what: str) -> Channel:
    """The messages of ``topic`` as (N, width) values times ``scale``, bad samples raised or
    dropped (``Problems``); ``what`` names the stream for shape errors."""
    times, per_field = log.read(topic, fields, stamp)
    label = _label(log, topic, fields)
    n = len(times)
    widths = np.array([sum(len(f[i]) for f in per_field) for i in range(n)], dtype=int)
    if n == 0:
        return Channel(topic, np.zeros(0), np.zeros((0, width)))
    ok = widths == width
    if not ok.any():
        common = Counter(widths.tolist()).most_common(1)[0][0]
        raise ConfigError(f"{label}: {common} values per message, but {what} has {width}")
    if not ok.all():
        i = int(np.argmax(~ok))
        problems.sample(f"{label}: {widths[i]} values at {times[i]:.6f} s, expected {width}", "wrong number of values",
                        int((~ok).sum()))
    values = np.zeros((n, width))
    for i in np.flatnonzero(ok):
        values[i] = np.concatenate([f[i] for f in per_field])
    values *= scale
    finite = ok & np.isfinite(values).all(axis=1) & np.isfinite(times)
    bad = ok & ~finite
    if bad.any():
        i = int(np.argmax(bad))
        col = int(np.argmax(~np.isfinite(values[i]))) if np.isfinite(times[i]) else -1
        name = _field_of(per_field, fields, i, col)
        v = values[i, col] if col >= 0 else times[i]
        problems.sample(f"{_label(log, topic, [name])}: {v} at {times[i]:.6f} s", "NaN or infinite", int(bad.sum()))
    keep = finite
    times, values = times[keep], values[keep]
    back = times < np.maximum.accumulate(np.concatenate([[-np.inf], times[:-1]]))
    if back.any():
        i = int(np.argmax(back))
        problems.sample(f"{label}: time goes back to {times[i]:.6f} s after {times[:i].max():.6f} s",
                        "time going back", int(back.sum()))
        times, values = times[~back], values[~back]
    return Channel(topic, times, values)


def _field_of(per_field, fields, i, col) -> str:
    if col < 0:
        return "time"
    for f, name in zip(per_field, fields):
        if col < len(f[i]):
            return name if len(f[i]) == 1 else f"{name}[{col}]"
        col -= len(f[i])
    return fields[-1]


def _unstack(ch: Channel, n: int, dim: int, period: float) -> Channel:
    """Messages holding n measurements each, oldest first, to single measurements at
    t - (n-1-j) * period; those not newer than the previous message's newest are left out
    (windows that overlap)."""
    times = (ch.times[:, None] + (np.arange(n) - (n - 1)) * period).ravel()
    values = ch.values.reshape(len(ch.values) * n, dim)
    keep = times > np.maximum.accumulate(np.concatenate([[-np.inf], times[:-1]])) + _EPS
    return Channel(ch.topic, times[keep], values[keep])


@dataclass
class _Streams:
    """Every cleaned input of one log."""

    streams: dict[str, Channel]
    actions: Channel
    flags: dict[str, Optional[Channel]]


def _read_all(log: Log, robot: RobotConfig, mapping: ImportMapping, problems: Problems) -> _Streams:
    streams = {}
    for s in robot.streams:
        src = mapping.streams[s.name]
        n = robot.per_step(s) if src.stacked else 1
        scale = mapping.factor(src, s.unit, f"import.streams.{s.name}")
        ch = read_channel(log, src.topic, src.fields, n * s.dim, src.stamp, scale, problems,
                          f"stream '{s.name}'" + (f" ({n} x {s.dim} stacked)" if n > 1 else ""))
        streams[s.name] = _unstack(ch, n, s.dim, s.period) if n > 1 and len(ch.times) else ch
    act = mapping.actions
    scale = mapping.factor(act, robot.actions[0].unit, "import.actions")
    actions = read_channel(log, act.topic, act.fields, robot.action_dim // act.ticks, act.stamp, scale, problems,
                           f"an action of {act.ticks} ticks" if act.ticks > 1 else "the action")
    if len(actions.times) == 0:
        raise DatasetError(f"{_label(log, act.topic, act.fields)}: no commands in the log")
    flags = {}
    for name in ("rewards", "terminations", "truncations"):
        src: Optional[FlagSource] = getattr(mapping, name)
        flags[name] = None if src is None else read_channel(log, src.topic, [src.field], 1, "log", 1.0, problems, name)
    return _Streams(streams, actions, flags)


def _segments(log: Log, data: _Streams, mapping: ImportMapping) -> list[tuple[float, float]]:
    """[start, end) of each episode on the log's clock."""
    cut = mapping.episodes
    if cut.by in ("none", "column", "length"):
        return [(-np.inf, np.inf)]
    if cut.by == "marker":
        times, _ = log.read(cut.topic, [])
        times = np.sort(times)
        return [(float(a), float(b)) for a, b in zip(times, [*times[1:], np.inf])]
    t = data.actions.times  # by gap: an episode ends where the commands pause
    if len(t) == 0:
        return []
    breaks = np.flatnonzero(np.diff(t) > cut.gap)
    starts = [*t[breaks + 1], np.inf]
    lows = [-np.inf, *(t[breaks] + _EPS)]  # after the previous episode's last command
    return [(float(lo), float(hi)) for lo, hi in zip(lows, starts)]


def _lookback(robot: RobotConfig) -> float:
    """How far before a step its stacks reach (the slot rule's window), plus a step."""
    dt = robot.control_period
    return max(robot.per_step(s) * (dt if s.period >= dt - 1e-12 else s.period) for s in robot.streams) + dt


def _check_gap(times: np.ndarray, t0: float, t_end: float, limit: float, what: str, problems: Problems) -> bool:
    inside = times[(times > t0) & (times <= t_end + _EPS)]
    points = np.concatenate([[t0], inside, [t_end]])
    gaps = np.diff(points)
    if len(gaps) and gaps.max() > limit + _EPS:
        i = int(np.argmax(gaps))
        problems.episode(f"{what}: nothing for {gaps[i]:.3f} s after {points[i]:.6f} s (max_gap {limit:.3f} s)", "gap")
        return False
    return True


def _episode(robot: RobotConfig, mapping: ImportMapping, data: _Streams, lo: float, step_abs: np.ndarray,
             actions: np.ndarray, log: Log, problems: Problems) -> Optional[Episode]:
    """One episode observed at ``step_abs`` (T+1,) with ``actions`` (T, action_dim)."""
    t0, t_end = float(step_abs[0]), float(step_abs[-1])
    start = max(lo, t0 - _lookback(robot))
    measurements = {}
    for s in robot.streams:
        ch = data.streams[s.name]
        src: FieldSource = mapping.streams[s.name]
        sel = (ch.times >= start) & (ch.times <= t_end + _EPS)
        if not sel.any():
            problems.episode(f"{_label(log, src.topic, src.fields)}: no measurement between {t0:.6f} s and {t_end:.6f} s", "no measurements")
            return None
        limit = src.max_gap or mapping.max_gap_periods * s.period
        if not _check_gap(ch.times, t0, t_end, limit, _label(log, src.topic, src.fields), problems):
            return None
        measurements[s.name] = (_ns(ch.times[sel] - t0), ch.values[sel])
    step_rel = _ns(step_abs - t0)
    observations = assemble(robot, measurements, step_rel)
    t = len(actions)
    flags = {}
    for name, default in (("rewards", 0.0), ("terminations", 0.0), ("truncations", 0.0)):
        ch = data.flags[name]
        v = np.full(t, default)
        if ch is not None and len(ch.times):
            idx = np.searchsorted(ch.times, step_abs[1:] - _EPS, side="left") - 1
            ok = (idx >= 0) & (ch.times[np.maximum(idx, 0)] >= start)
            v[ok] = ch.values[idx[ok], 0]
        flags[name] = v
    term = flags["terminations"] != 0
    trunc = flags["truncations"] != 0
    if data.flags["truncations"] is None:
        trunc[-1] = not term[-1]
    return Episode(
        observations=observations,
        actions=actions.astype(np.float32),
        rewards=flags["rewards"],
        terminations=term,
        truncations=trunc,
        measurements=measurements,
        step_times=step_rel,
    )


def _grid(robot: RobotConfig, mapping: ImportMapping, data: _Streams, lo: float, hi: float, log: Log,
          problems: Problems) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Step times and held commands of the segment [lo, hi) (``steps: grid``)."""
    dt, ticks = robot.control_period, mapping.actions.ticks
    tick = dt / ticks
    cmd = data.actions
    sel = (cmd.times >= lo) & (cmd.times < hi)
    ct, cv = cmd.times[sel], cmd.values[sel]
    if len(ct) == 0:
        return None
    t0 = float(ct[0])
    k_cmd = int(np.floor((ct[-1] - t0 + 0.5 * tick) / dt + _EPS)) + 1
    ends = [ch.times[(ch.times >= lo) & (ch.times < hi)] for ch in data.streams.values()]
    end = max((float(e[-1]) for e in ends if len(e)), default=t0)
    steps = min(k_cmd, int(np.floor((end - t0) / dt + 1e-6)))
    if steps < 1:
        problems.episode(f"{log.name}: the episode from {t0:.6f} s has no complete step", "too short")
        return None
    step_abs = t0 + np.arange(steps + 1) * dt
    src = mapping.actions
    if not _check_gap(ct, t0, float(step_abs[-2]) + dt - tick, src.max_gap or mapping.max_gap_periods * tick,
                      _label(log, src.topic, src.fields), problems):
        return None
    at = step_abs[:-1, None] + (np.arange(ticks) + 0.5) * tick
    idx = np.maximum(np.searchsorted(ct, at + _EPS, side="right") - 1, 0)
    return step_abs, cv[idx].reshape(steps, robot.action_dim)


def _by_actions(robot: RobotConfig, mapping: ImportMapping, data: _Streams, lo: float, hi: float, log: Log,
                problems: Problems) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Step times and commands of the segment [lo, hi) (``steps: actions``)."""
    ticks, cmd = mapping.actions.ticks, data.actions
    sel = (cmd.times >= lo) & (cmd.times < hi)
    ct, cv = cmd.times[sel], cmd.values[sel]
    groups = len(ct) // ticks
    if groups < 2:
        problems.episode(f"{log.name}: the episode from {ct[0] if len(ct) else lo:.6f} s has no complete step", "too short")
        return None
    step_abs = ct[: groups * ticks: ticks]
    period = float(np.median(np.diff(step_abs)))
    if abs(period - robot.control_period) > 0.25 * robot.control_period:
        raise DatasetError(f"{_label(log, mapping.actions.topic, mapping.actions.fields)}: a step every {period:.6f} s, "
                           f"but the robot config's control period is {robot.control_period} s")
    steps = groups - 1
    return step_abs, cv[: steps * ticks].reshape(steps, robot.action_dim)


@dataclass
class ImportResult:
    """Episodes read from a log and what was left out."""

    episodes: list[Episode]
    problems: Problems


def log_episodes(log: Log, robot: RobotConfig, mapping: ImportMapping, problems: Problems) -> list[Episode]:
    """Every episode of ``log`` (see the module doc)."""
    logs: list[Log] = [log]
    if mapping.episodes.by == "column":
        if not isinstance(log, TableLog):
            raise ConfigError("import.episodes: by column needs a table (CSV or LeRobot); use marker for bags")
        logs = [sub for _, sub in log.split(mapping.episodes.topic)]
    out = []
    for sub in logs:
        data = _read_all(sub, robot, mapping, problems)
        steps_of = _grid if mapping.steps == "grid" else _by_actions
        for lo, hi in _segments(sub, data, mapping):
            got = steps_of(robot, mapping, data, lo, hi, sub, problems)
            if got is None:
                continue
            step_abs, actions = got
            length = mapping.episodes.length if mapping.episodes.by == "length" else len(actions)
            for a in range(0, len(actions), length):
                b = min(a + length, len(actions))
                ep = _episode(robot, mapping, data, lo, step_abs[a:b + 1], actions[a:b], sub, problems)
                if ep is not None:
                    out.append(ep)
    return out
