"""What the policy evaluation protocols measure; running them in an env is
``lssm_cli.run.policy_eval`` and ``lssm_cli.run.fly_to_marker``.

Table 3.6 (``summarise_episodes``): the mean return over the evaluation episodes
(``return_mean``), the final position error in cm and orientation error in degrees (from
the env's ``info``, where it provides them), and the success rate: the share of episodes
ending within ``success_cm`` and ``success_deg`` of the goal.

Fly-to-marker (thesis 3.5.2): the fixed start and goal pairs (``PAIRS``), the success
window of a flight (``success_window``), the statistics of Tables 3.3 and 3.4
(``mean_std``, ``format_stat``) and the command field of figure 3.5b (``policy_quiver``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from lssm_cli.config.normalise import Normaliser
from lssm_cli.config.rotations import yaw_of_quaternion
from lssm_cli.control.mbac import filtered_start_states, pool_episodes
from lssm_cli.data.store import Episode
from lssm_cli.envs.drone import CAGE_HIGH


def summarise_episodes(eps: Sequence[Episode], seed: int = 0, success_cm: float = 5.0,
                       success_deg: float = 15.0) -> dict[str, Any]:
    """Table 3.6's summary of evaluation episodes ``eps`` (reset from ``seed``)."""
    returns = np.array([e.rewards.sum() for e in eps])
    out: dict[str, Any] = {
        "episodes": len(eps),
        "seed": seed,
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "returns": returns.tolist(),
        "episode_length_mean": float(np.mean([e.num_steps for e in eps])),
        "terminated": int(sum(bool(e.terminations.any()) for e in eps)),
    }
    pos = [float(e.infos["position_error"][-1]) * 100 for e in eps if "position_error" in e.infos]
    ori = [float(e.infos["orientation_error"][-1]) for e in eps if "orientation_error" in e.infos]
    if pos:
        out["final_position_error_cm"] = {"mean": float(np.mean(pos)), "median": float(np.median(pos))}
    if ori:
        out["final_orientation_error_deg"] = {"mean": float(np.mean(ori)), "median": float(np.median(ori))}
    if pos:
        ok = np.array(pos) <= success_cm
        if ori:
            ok &= np.array(ori) <= success_deg
        out["success"] = {"rate": float(ok.mean()), "position_cm": success_cm, "orientation_deg": success_deg if ori else None}
    return out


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
