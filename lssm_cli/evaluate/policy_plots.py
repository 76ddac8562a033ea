"""Plots of policies: return against environment steps from a run's metrics, and
end-effector trajectories against their goals."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from lssm_cli.data.store import Episode
from lssm_cli.evaluate.plots import _pyplot


def plot_trajectories(episodes: Sequence[Episode], out_dir: str | Path, position: str = "ee_position", goal: str = "goal_position", count: int = 4) -> list[Path]:
    """Per episode, each coordinate of ``position`` over time against ``goal``."""
    plt = _pyplot()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, ep in enumerate(episodes[:count]):
        if position not in ep.observations or goal not in ep.observations:
            break
        p, g = ep.observations[position], ep.observations[goal]
        fig, axes = plt.subplots(1, p.shape[1], figsize=(4 * p.shape[1], 3), squeeze=False)
        for j, ax in enumerate(axes[0]):
            ax.plot(p[:, j], color="black", label=position)
            ax.plot(g[:, j], color="red", linestyle="--", label=goal)
            ax.set_title(f"{position}[{j}]")
            ax.set_xlabel("step")
        axes[0][0].legend()
        fig.suptitle(f"episode {i}: return {ep.rewards.sum():.1f}")
        fig.tight_layout()
        path = out_dir / f"trajectory_{i}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_returns(metrics_jsonl: str | Path, out: str | Path, key: str = "eval_return_mean") -> Path | None:
    """Return against environment steps from the ``env_steps``/``key`` lines of a run's
    metrics.jsonl; None when the file has no such lines."""
    rows = []
    for line in Path(metrics_jsonl).read_text().splitlines():
        try:
            d = json.loads(line)
        except json.JSONDecodeError:
            continue
        if key in d and "env_steps" in d:
            rows.append((d["env_steps"], d[key]))
    if not rows:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3))
    xs, ys = zip(*rows)
    ax.plot(xs, ys, marker="o")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("average return")
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return Path(out)
