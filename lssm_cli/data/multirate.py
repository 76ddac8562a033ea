"""Multi-rate sensor streams: one model step from measurements at their own rates.

The model works at a fixed step (the robot config's ``control_period``, 72 ms for the
drone) while streams arrive every ``period`` seconds (thesis Table 3.2, figure 3.3). A
step observed at time t gives the model ``n = per_step(control_period, period)``
measurements of each stream, oldest first, so a 9 ms stream of dimension 3 becomes 8 x 3 =
24 inputs (Table 3.2's effective dimension) and a stream slower than the step gives one.

Which measurement fills which slot (the reading chosen, for real logs with jitter,
dropouts and latency): slot j = 0..n-1 stands for the nominal time
tau_j = t - (n - 1 - j) * period and holds the latest measurement that had *arrived* by
min(tau_j + period / 2, t). Timestamps are arrival times, so a step never uses a
measurement from after t (the online filter could not have had it). A stream no faster
than the steps read in a longer window (``SensorStream.window``, e.g. the last 5
rangefinder scans) has its slots at step times and no tolerance: slot j is what had
arrived by step t - (n - 1 - j), the per-step observations an online runtime stacks
(``StepWindows``). Consequences:
- a missing measurement repeats the one before it (sample and hold);
- a late one (arriving more than half a period after its nominal time) fills the next
  slot unless a newer measurement arrived by then;
- before a stream's first arrival its first measurement is used (back-fill), the one
  place where a step sees a value from after t; it only affects the first steps.
"""

from __future__ import annotations

import numpy as np

from lssm_cli.config.robot import per_step  # noqa: F401  (defined beside RobotConfig, which uses it)
from lssm_cli.errors import DatasetError


def slot_times(step_times: np.ndarray, n: int, period: float, step: float | None = None) -> np.ndarray:
    """Latest admissible arrival time of each slot (T, n): min(tau_j + period / 2, t); for a
    stream no faster than the model ``step`` (when given) the slots are the step times
    themselves, without tolerance (see the module doc)."""
    t = np.asarray(step_times, dtype=np.float64)[:, None]
    if step is not None and period >= step - 1e-12:
        spacing, tolerance = step, 1e-9  # absorbs rounding of arrival times at step times
    else:
        spacing, tolerance = period, 0.5 * period
    offsets = (np.arange(n) - (n - 1)) * spacing
    return np.minimum(t + offsets + tolerance, t)


def stack(times: np.ndarray, values: np.ndarray, step_times: np.ndarray, n: int, period: float, name: str = "stream",
          step: float | None = None) -> np.ndarray:
    """The ``n`` measurements of each step (see the module doc): (N,) arrival times and
    (N, dim) values to (T, n, dim) for the T steps observed at ``step_times``; ``step`` the
    model step (``slot_times``)."""
    times = np.asarray(times, dtype=np.float64)
    values = np.asarray(values)
    if times.ndim != 1 or len(times) != len(values):
        raise DatasetError(f"{name}: {len(times)} timestamps for {len(values)} measurements")
    if len(times) == 0:
        raise DatasetError(f"{name}: no measurements")
    if np.any(np.diff(times) < 0):
        raise DatasetError(f"{name}: timestamps are not in arrival order")
    idx = np.searchsorted(times, slot_times(step_times, n, period, step), side="right") - 1
    return values[np.maximum(idx, 0)]


class StreamBuffer:
    """The measurements of one stream as they arrive (online use: an env or a robot driver)."""

    def __init__(self, dim: int):
        self.dim = dim
        self.times: list[float] = []
        self.values: list[np.ndarray] = []

    def add(self, time: float, value) -> None:
        value = np.asarray(value, dtype=np.float64).reshape(self.dim)
        if self.times and time < self.times[-1]:
            raise ValueError(f"measurement at {time} arrived before the previous one at {self.times[-1]}")
        self.times.append(float(time))
        self.values.append(value)

    def at(self, t: float, n: int, period: float, step: float | None = None) -> np.ndarray:
        """The (n, dim) stack of the step observed at time ``t`` (``stack``)."""
        return stack(np.asarray(self.times), np.stack(self.values), np.array([t]), n, period, step=step)[0]

    def since(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(times, values) of the measurements that arrived after ``t``."""
        i = int(np.searchsorted(np.asarray(self.times), t, side="right"))
        vals = np.stack(self.values[i:]) if i < len(self.values) else np.zeros((0, self.dim))
        return np.asarray(self.times[i:]), vals


def assemble(robot, measurements, step_times, streams=None) -> dict[str, np.ndarray]:
    """Per-step observations of ``robot``'s streams (or the named ``streams``) from
    native-rate ``measurements`` (name -> (times, values)) for the steps observed at
    ``step_times`` (T,): (T, per_step, dim) for streams faster than the control period, else
    (T, dim) — the layout ``Episode.observations`` and the normaliser use."""
    out = {}
    for s in robot.streams:
        if streams is not None and s.name not in streams:
            continue
        if s.name not in measurements:
            raise DatasetError(f"no measurements of stream '{s.name}'")
        times, values = measurements[s.name]
        if np.ndim(values) != 2 or np.shape(values)[1] != s.dim:
            raise DatasetError(f"measurements of '{s.name}' have shape {np.shape(values)}, expected (N, {s.dim})")
        n = robot.per_step(s)
        stacked = stack(times, values, step_times, n, s.period, s.name, step=robot.control_period)
        out[s.name] = stacked if n > 1 else stacked[:, 0]
    return out


class StepWindows:
    """Online stacks for streams a robot config reads in longer windows than the env or
    robot delivers per step (a ``window`` over a stream at the step rate, e.g. the last 5
    rangefinder scans): the last n per-step values, oldest first, the first one repeated
    until n have arrived. Other streams pass through."""

    def __init__(self, robot):
        self.robot = robot
        self.history: dict[str, list[np.ndarray]] = {}

    def reset(self) -> None:
        self.history = {}

    def __call__(self, obs) -> dict[str, np.ndarray]:
        out = dict(obs)
        for s in self.robot.streams:
            if s.name not in obs:
                continue
            shape = self.robot.obs_shape(s)
            v = np.asarray(obs[s.name])
            if v.shape == shape or v.shape != (s.dim,):
                continue
            h = self.history.setdefault(s.name, [])
            h.append(v)
            del h[: max(0, len(h) - shape[0])]
            out[s.name] = np.stack([h[0]] * (shape[0] - len(h)) + h)
        return out
