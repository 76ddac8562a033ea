"""The fly-to-marker protocol of thesis section 3.5.2 (Tables 3.3 and 3.4, figure 3.6).

From a standstill on the floor the drone has to lift off, fly to the goal marker and hover
over it. A flight succeeds when the drone stays within ``radius_m`` (30 cm) of the goal, and
with yaw enabled within ``max_deg`` (15 degrees) of its orientation, for ``hold_s`` (3 s);
the time to success is when that window begins, and the final errors are averaged over the
second after it. The same start and goal pairs (``PAIRS``, nine as in the thesis) serve
every policy and configuration.

Readings chosen where the thesis is silent: a flight lasts at most ``max_s`` (30 s); a
window that begins after ``max_s - hold_s - 1`` cannot count; a step is inside when its
end-of-step errors are (the env's ``info``: ``position_error`` in m, ``yaw_error`` in
degrees).
"""

from __future__ import annotations

from typing import Any

import numpy as np

# (start x, y, yaw) on the floor, (goal x, y, z, yaw); yaw starts axis-aligned (thesis 3.5.2)
PAIRS: list[tuple[tuple[float, float, float], tuple[float, float, float, float]]] = [
    ((-1.0, -1.0, 0.0), (1.0, 1.0, 0.8, 0.0)),
    ((-1.0, 1.0, np.pi / 2), (0.8, -0.8, 0.6, np.pi / 2)),
    ((1.0, -1.0, np.pi), (-0.8, 0.8, 1.0, -np.pi / 2)),
    ((1.0, 1.0, -np.pi / 2), (-1.0, -1.0, 0.7, np.pi)),
    ((0.0, 0.0, 0.0), (0.0, 1.0, 0.9, np.pi / 4)),
    ((0.0, -1.2, np.pi / 2), (0.0, 0.0, 0.8, 0.0)),
    ((-1.2, 0.0, 0.0), (1.0, 0.0, 0.5, -np.pi / 4)),
    ((1.2, 0.5, np.pi), (-0.5, -0.5, 1.0, np.pi / 2)),
    ((0.5, 1.2, -np.pi / 2), (0.5, -1.0, 0.6, 0.0)),
]


def mean_std(values) -> dict[str, float] | None:
    """{"mean", "std"} of ``values``, None when there are none."""
    return {"mean": float(np.mean(values)), "std": float(np.std(values))} if len(values) else None


def format_stat(stat: dict[str, float] | None) -> str:
    """``mean ± std`` with one decimal, ``-`` for None (tables of this protocol)."""
    return "-" if stat is None else f"{stat['mean']:.1f} ± {stat['std']:.1f}"


def success_window(pos_err: np.ndarray, yaw_err: np.ndarray | None, dt: float, radius_m: float = 0.3,
                   max_deg: float = 15.0, hold_s: float = 3.0) -> int | None:
    """First step index from which ``hold_s`` seconds of steps are all inside the goal
    region (and then one more second exists to average the final error over), or None."""
    inside = np.asarray(pos_err) <= radius_m
    if yaw_err is not None:
        inside &= np.abs(np.asarray(yaw_err)) <= max_deg
    hold, tail = int(round(hold_s / dt)), int(round(1.0 / dt))
    for i in range(len(inside) - hold - tail + 1):
        if inside[i : i + hold].all():
            return i
    return None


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
                           hold_s: float = 3.0, seed: int = 0) -> tuple[dict[str, Any], list[dict[str, np.ndarray]]]:
    """Tables 3.3 / 3.4 for ``policy`` (``CollectionPolicy`` protocol) over the fixed
    ``pairs``: success rate, time to success, final position (cm) and yaw (degrees) errors
    (mean and std over successful flights), and the closest approach to the goal of every
    flight (cm; progress where none succeeds). Yaw counts when the env actuates it."""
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


def command_direction(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World-frame horizontal direction (..., 2) a drone-sim roll / pitch command pushes the
    craft: positive pitch accelerates towards body +x and positive roll towards body -y
    (the env's convention), turned by the yaw."""
    ax, ay = np.asarray(pitch, dtype=np.float64), -np.asarray(roll, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * ax - s * ay, s * ax + c * ay], -1)


def policy_quiver(agent, robot, data, goal: tuple[float, float, float, float] = PAIRS[0][1], cells: int = 10,
                  min_count: int = 3) -> dict[str, np.ndarray]:
    """Thesis figure 3.5b: the MBAC ``agent``'s roll and pitch commands (mean over an
    action's sub-commands, as a world-frame direction) for the goal ``goal`` (x, y, z, yaw),
    averaged over the filtered states of the recorded flights ``data`` (``Sequences`` read
    through ``robot`` with ``keep_raw``) in a ``cells`` x ``cells`` grid over the cage;
    cells with fewer than ``min_count`` steps are left out. Returns the cell centres (K, 2),
    mean directions (K, 2), step counts (K,) and the goal."""
    import torch

    from lssm_cli.config.normalise import Normaliser
    from lssm_cli.control.mbac import filtered_start_states, pool_episodes
    from lssm_cli.envs.drone import CAGE_HIGH, yaw_of_quaternion

    names = [a.name for a in robot.actions]
    roll_idx = [i for i, n in enumerate(names) if n.startswith("roll")]
    pitch_idx = [i for i, n in enumerate(names) if n.startswith("pitch")]
    goal_stream = next(s for s in robot.streams if s.goal)
    gx, gy, gz, gyaw = goal
    marker = np.array([gx, gy, gz, 0.0, 0.0, np.sin(gyaw / 2), np.cos(gyaw / 2)])
    norm = Normaliser(robot)
    g = torch.as_tensor(norm.flatten({goal_stream.name: marker}, goal=True), dtype=torch.float32)
    # the start-state pool of policy training: every filtered state with the actions before it
    states, _, prev, last = filtered_start_states(agent.model, data, agent.prev_actions)
    with torch.no_grad():
        act = agent.act(states, agent.condition(g.expand(len(states), -1), prev), last, sample=False)
    act = norm.denormalise_action(act.numpy())
    k = getattr(agent.model.params, "init_steps", 1)
    pose = np.concatenate([np.asarray(obs["mocap_pose"])[steps] for obs, steps in pool_episodes(data, k)])
    pose = pose[:, -1] if pose.ndim == 3 else pose  # the step's last measurement
    xy = pose[:, :2]
    vec = command_direction(act[:, roll_idx].mean(1), act[:, pitch_idx].mean(1), yaw_of_quaternion(pose[:, 3:7]))
    half = float(CAGE_HIGH[0])
    edges = np.linspace(-half, half, cells + 1)
    ix = np.clip(np.digitize(xy[:, 0], edges) - 1, 0, cells - 1)
    iy = np.clip(np.digitize(xy[:, 1], edges) - 1, 0, cells - 1)
    centres, means, counts = [], [], []
    for i in range(cells):
        for j in range(cells):
            sel = (ix == i) & (iy == j)
            if sel.sum() >= min_count:
                centres.append([(edges[i] + edges[i + 1]) / 2, (edges[j] + edges[j + 1]) / 2])
                means.append(vec[sel].mean(0))
                counts.append(int(sel.sum()))
    return {"centres": np.array(centres).reshape(-1, 2), "directions": np.array(means).reshape(-1, 2),
            "counts": np.array(counts, dtype=int), "goal": np.array(goal)}
