"""Plots of policies: return against environment steps from a run's metrics, and
end-effector trajectories against their goals."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.store import Episode
from lssm_cli.envs.drone import CAGE_HIGH, CAGE_LOW
from lssm_cli.evaluate.protocols import PAIRS
from lssm_cli.extras import pyplot as _pyplot
from lssm_cli.outputs import MetricsLog

POSITION_STREAMS = (("ee_position", "goal_position"), ("position", "goal_position"))
"""(position, goal) stream pairs ``plot_trajectories`` looks for, first found drawn."""

AXES = ("x", "y", "z")


def trajectory_streams(episode: Episode) -> tuple[str, str] | None:
    """The first of ``POSITION_STREAMS`` the episode records, None without one."""
    return next(((p, g) for p, g in POSITION_STREAMS if p in episode.observations and g in episode.observations), None)


def trajectory_figure(episode: Episode, index: int, position: str, goal: str, robot: RobotConfig | None = None):
    """The matplotlib figure of one episode: a panel per coordinate of ``position`` (named
    by the robot config's labels, else x / y / z, with its unit) over time against ``goal``."""
    plt = _pyplot()
    p, g = episode.observations[position], episode.observations[goal]
    stream = next((s for s in robot.streams if s.name == position), None) if robot is not None else None
    unit = f" [{stream.unit}]" if stream is not None and stream.unit else ""
    labels = stream.labels if stream is not None and stream.labels and len(stream.labels) == p.shape[1] else None
    labels = labels or (list(AXES[: p.shape[1]]) if p.shape[1] <= len(AXES) else [str(j) for j in range(p.shape[1])])
    dt = robot.control_period if robot is not None else None
    t = [k * dt for k in range(len(p))] if dt else list(range(len(p)))
    fig, axes = plt.subplots(1, p.shape[1], figsize=(4 * p.shape[1], 3), squeeze=False)
    for j, ax in enumerate(axes[0]):
        ax.plot(t, p[:, j], color="black", label=position)
        ax.plot(t, g[:, j], color="red", linestyle="--", label=goal)
        ax.set_title(labels[j])
        ax.set_ylabel(f"{labels[j]}{unit}")
        ax.set_xlabel("time [s]" if dt else "step")
    axes[0][0].legend()
    fig.suptitle(f"episode {index}: return {episode.rewards.sum():.1f}")
    fig.tight_layout()
    return fig


def plot_trajectories(episodes: Sequence[Episode], out_dir: str | Path, robot: RobotConfig | None = None, count: int = 4) -> list[Path]:
    """``trajectory_figure`` of the first ``count`` episodes as ``trajectory_{i}.png`` in
    ``out_dir``; none when the episodes hold no ``POSITION_STREAMS``."""
    plt = _pyplot()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, ep in enumerate(episodes[:count]):
        streams = trajectory_streams(ep)
        if streams is None:
            break
        fig = trajectory_figure(ep, i, *streams, robot=robot)
        path = out_dir / f"trajectory_{i}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        paths.append(path)
    return paths


def return_rows(metrics_jsonl: str | Path, key: str = "eval_return_mean") -> list[tuple[float, float]]:
    """(env_steps, ``key``) of the lines of a run's metrics.jsonl that hold both."""
    return [(d["env_steps"], d[key]) for d in MetricsLog(metrics_jsonl).records() if key in d and "env_steps" in d]


def returns_figure(curves: dict[str, Sequence[tuple[float, float]]]):
    """Average return against environment steps, one line per ``curves`` entry (label:
    (env_steps, return) rows); the legend names them when there are several."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3))
    for label, rows in curves.items():
        xs, ys = zip(*rows)
        ax.plot(xs, ys, marker="o", label=label)
    if len(curves) > 1:
        ax.legend(fontsize=8)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("average return")
    fig.tight_layout()
    return fig


def plot_returns(metrics_jsonl: str | Path, out: str | Path, key: str = "eval_return_mean") -> Path | None:
    """``returns_figure`` of the ``env_steps``/``key`` lines of a run's metrics.jsonl;
    None when the file has no such lines."""
    rows = return_rows(metrics_jsonl, key)
    if not rows:
        return None
    plt = _pyplot()
    fig = returns_figure({key: rows})
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return Path(out)


def _cage_from_above(ax, title: str) -> None:
    """Axes showing drone-sim's cage from above, to scale."""
    ax.set_xlim(CAGE_LOW[0], CAGE_HIGH[0])
    ax.set_ylim(CAGE_LOW[1], CAGE_HIGH[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)


def flight_error_figure(flights: Sequence[dict], radius_m: float = 0.3):
    """Position error over time of every flight (thin grey lines) with the mean and one
    standard deviation (grey band) of the successful ones and the success radius (thesis
    figures 3.6 and 3.7), each named in the legend."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ok = [f for f in flights if f["success_index"] >= 0]
    for i, f in enumerate(flights):
        ax.plot(f["time"], 100 * f["position_error"], color="grey", alpha=0.4, lw=0.8, label="each flight" if i == 0 else None)
    if ok:
        n = min(len(f["time"]) for f in ok)
        errs = np.stack([100 * f["position_error"][:n] for f in ok])
        t = ok[0]["time"][:n]
        ax.plot(t, errs.mean(0), color="black", label=f"mean of {len(ok)} successful")
        ax.fill_between(t, errs.mean(0) - errs.std(0), errs.mean(0) + errs.std(0), color="black", alpha=0.15,
                        label="± 1 std of the successful")
    ax.axhline(100 * radius_m, color="red", ls="--", lw=0.8, label=f"success radius ({100 * radius_m:.0f} cm)")
    ax.legend(fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error [cm]")
    fig.tight_layout()
    return fig


def flights_top_figure(flights: Sequence[dict]):
    """The flights seen from above against their goals (stars), in the cage to scale."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    for i, f in enumerate(flights):
        xy = f["position"][:, :2]
        line = ax.plot(xy[:, 0], xy[:, 1], lw=0.9)[0]
        if i < len(PAIRS):
            gx, gy = PAIRS[i][1][:2]
            ax.plot(gx, gy, marker="*", ms=10, color=line.get_color())
    _cage_from_above(ax, "flights from above (stars: goals)")
    fig.tight_layout()
    return fig


def plot_flights(flights: Sequence[dict], out_dir: str | Path, radius_m: float = 0.3) -> list[Path]:
    """Fly-to-marker figures: ``flight_error_figure`` and the flights seen from above
    against their goals."""
    plt = _pyplot()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fig = flight_error_figure(flights, radius_m)
    error_path = out_dir / "position_error.png"
    fig.savefig(error_path, dpi=80)
    plt.close(fig)
    fig = flights_top_figure(flights)
    top_path = out_dir / "flights_top.png"
    fig.savefig(top_path, dpi=80)
    plt.close(fig)
    return [error_path, top_path]


def quiver_figure(quiver: dict):
    """Thesis figure 3.5b from ``evaluate.protocols.policy_quiver``: the cage from above, arrows
    for the policy's mean roll / pitch command per cell, coloured by their magnitude relative
    to the largest, and the goal."""
    plt = _pyplot()
    c, d = quiver["centres"], quiver["directions"]
    mag = np.linalg.norm(d, axis=1) if len(d) else np.zeros(0)
    fig, ax = plt.subplots(figsize=(5, 4.5))
    if len(d):
        q = ax.quiver(c[:, 0], c[:, 1], d[:, 0], d[:, 1], mag / max(mag.max(), 1e-9), cmap="viridis", pivot="mid")
        fig.colorbar(q, ax=ax, label="relative command magnitude")
    ax.plot(*quiver["goal"][:2], marker="*", ms=14, color="red")
    _cage_from_above(ax, "policy roll / pitch commands (star: goal)")
    fig.tight_layout()
    return fig


def plot_policy_quiver(quiver: dict, out: str | Path) -> Path:
    """``quiver_figure`` as a PNG at ``out``."""
    plt = _pyplot()
    fig = quiver_figure(quiver)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return Path(out)
