"""The fly-to-marker protocol of thesis section 3.5.2 (Tables 3.3 and 3.4, figure 3.6).

From a standstill on the floor the drone has to lift off, fly to the goal marker and hover
over it. A flight succeeds when the drone stays within ``radius_m`` (30 cm) of the goal, and
with yaw enabled within ``max_deg`` (15 degrees) of its orientation, for ``hold_s`` (3 s);
the time to success is when that window begins, and the final errors are averaged over the
second after it. The same start and goal pairs (``PAIRS``, nine as in the thesis) serve
every policy and configuration (``lssm_cli.evaluate.protocols``, which also scores them).

Readings chosen where the thesis is silent: a flight lasts at most ``max_s`` (30 s); a
window that begins after ``max_s - hold_s - 1`` cannot count; a step is inside when its
end-of-step errors are (the env's ``info``: ``position_error`` in m, ``yaw_error`` in
degrees).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from lssm_cli.evaluate.protocols import PAIRS, mean_std, success_window


def fly(policy, env, start, goal, max_s: float, rng: np.random.Generator, done=None) -> dict[str, np.ndarray]:
    """One flight from ``start`` to ``goal``: per-step time (s), position error (m), yaw
    error (degrees) and position; it ends after ``max_s`` or when ``done(pos_err, yaw_err)``
    (per step so far) says the outcome is known."""
    obs, info = env.reset(seed=int(rng.integers(2**31)), options={"start": list(start), "goal": list(goal)})
    policy.reset(rng, obs)
    dt = float(env.unwrapped.robot_config.control_period)
    steps = int(round(max_s / dt))
    t, pos, yaw, xyz = [], [], [], []
    for k in range(steps):
        obs, _, terminated, truncated, info = env.step(np.asarray(policy.act(obs), dtype=np.float32))
        t.append((k + 1) * dt)
        pos.append(float(info["position_error"]))
        yaw.append(float(info.get("yaw_error", 0.0)))
        xyz.append(np.asarray(info.get("position", np.full(3, np.nan)), dtype=float))
        if terminated or truncated or (done is not None and done(pos, yaw)):
            break
    return {"time": np.array(t), "position_error": np.array(pos), "yaw_error": np.array(yaw), "position": np.stack(xyz)}


def evaluate_fly_to_marker(policy, env, pairs=PAIRS, max_s: float = 30.0, radius_m: float = 0.3, max_deg: float = 15.0,
                           hold_s: float = 3.0, seed: int = 0,
                           on_flight: Callable[[int, dict[str, np.ndarray]], None] | None = None,
                           ) -> tuple[dict[str, Any], list[dict[str, np.ndarray]]]:
    """Tables 3.3 / 3.4 for ``policy`` (``CollectionPolicy`` protocol) over the fixed
    ``pairs``: success rate, time to success, final position (cm) and yaw (degrees) errors
    (mean and std over successful flights), and the closest approach to the goal of every
    flight (cm; progress where none succeeds). Yaw counts when the env actuates it.
    ``on_flight(done, flight)`` after each flight."""
    yaw_on = bool(getattr(env.unwrapped, "yaw_enabled", False))
    dt = float(env.unwrapped.robot_config.control_period)
    rng = np.random.default_rng(seed)
    flights, rows = [], []
    hold, tail = int(round(hold_s / dt)), int(round(1.0 / dt))

    def done(pos, yaw) -> bool:  # success seen, with its following second: stop the flight
        n = len(pos)
        return n >= hold + tail and success_window(pos[-(hold + tail):], yaw[-(hold + tail):] if yaw_on else None,
                                                   dt, radius_m, max_deg, hold_s) == 0

    for start, goal in pairs:
        f = fly(policy, env, start, goal, max_s, rng, done)
        i = success_window(f["position_error"], f["yaw_error"] if yaw_on else None, dt, radius_m, max_deg, hold_s)
        row: dict[str, Any] = {"start": list(start), "goal": list(goal), "success": i is not None,
                               "closest_cm": 100 * float(f["position_error"].min())}
        if i is not None:
            after = slice(i + int(round(hold_s / dt)), i + int(round((hold_s + 1.0) / dt)))
            row.update(time_s=float(f["time"][i]), final_position_cm=100 * float(f["position_error"][after].mean()),
                       final_yaw_deg=float(np.abs(f["yaw_error"][after]).mean()) if yaw_on else None)
        f["success_index"] = -1 if i is None else i
        rows.append(row)
        flights.append(f)
        if on_flight is not None:
            on_flight(len(flights), f)
    ok = [r for r in rows if r["success"]]

    def stat(key, flights=ok):
        return mean_std([r[key] for r in flights if r.get(key) is not None])

    summary = {"protocol": "fly-to-marker", "yaw": yaw_on, "flights": len(rows), "success_rate": len(ok) / len(rows),
               "time_to_success_s": stat("time_s"), "final_position_error_cm": stat("final_position_cm"),
               "final_yaw_error_deg": stat("final_yaw_deg"),
               "closest_approach_cm": stat("closest_cm", rows),
               "radius_cm": 100 * radius_m,
               "max_yaw_deg": max_deg if yaw_on else None, "hold_s": hold_s, "max_s": max_s, "per_flight": rows}
    return summary, flights
