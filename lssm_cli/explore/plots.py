"""Visitation heatmaps in the style of thesis figures 4.1-4.4 (dark blue: visited most,
white: never; an absolute scale from 0, so a uniform explorer looks uniform; walls grey,
lava outlined in orange, the start marked S, counts written in small maps; a colorbar and a
legend say so), action frequencies, and the lava-visit ratio against information gain of
figure 4.2f."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from lssm_cli.errors import UsageError
from lssm_cli.explore.grid import GridWorld
from lssm_cli.extras import pyplot as _pyplot

LAVA_COLOR = "#ff8c00"
WALL_COLOR = "#7f7f7f"


def _save(plt, fig, ax, path: str | Path, title: str = "") -> Path:
    """Title (if any), tight layout, PNG at 120 dpi, figure closed."""
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_visits(world: GridWorld, visits: np.ndarray, path: str | Path, title: str = "") -> Path:
    """Heatmap of ``visits`` (S,) over the map (``visits_figure``); returns the path written."""
    fig, ax = visits_figure(world, visits)
    return _save(_pyplot(), fig, ax, path, title)


def visits_figure(world: GridWorld, visits: np.ndarray):
    """The matplotlib figure and axes of the heatmap of ``visits`` (S,) over the map."""
    plt = _pyplot()
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle

    grid = np.full((world.height, world.width), np.nan)
    grid[world.cells[:, 1], world.cells[:, 0]] = visits
    fig_w = max(2.5, 0.45 * world.width + 1.4)
    fig_h = max(1.4, 0.45 * world.height + 0.8)
    fig, ax = plt.subplots(figsize=(fig_w, fig_h))
    ax.set_facecolor(WALL_COLOR)
    ax.imshow(np.where(np.isnan(grid), 0, 1), cmap=ListedColormap([WALL_COLOR, "white"]), vmin=0, vmax=1, interpolation="nearest")
    hi = max(float(np.max(visits)), 1.0)
    im = ax.imshow(np.ma.masked_invalid(grid), cmap="Blues", vmin=0.0, vmax=hi, interpolation="nearest")
    for s, (x, y) in enumerate(world.cells):
        ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, fill=False, edgecolor="#d0d0d0", lw=0.5))
        if world.width <= 12 and world.height <= 12:
            dark = visits[s] > 0.6 * hi
            ax.text(x, y, f"{int(visits[s])}", ha="center", va="center", fontsize=5.5, color="white" if dark else "black")
    for s in np.flatnonzero(world.lava):
        x, y = world.cells[s]
        ax.add_patch(Rectangle((x - 0.46, y - 0.46), 0.92, 0.92, fill=False, edgecolor=LAVA_COLOR, lw=2.0))
    sx, sy = world.cells[world.start]
    ax.text(sx - 0.42, sy - 0.42, "S", ha="left", va="top", fontsize=5, color="red")
    ax.set_xticks([])
    ax.set_yticks([])
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    bar.set_label("visits", fontsize=7)
    bar.ax.tick_params(labelsize=7)
    handles = [Line2D([], [], ls="", marker="$S$", color="red", label="start"),
               Patch(facecolor=WALL_COLOR, label="wall")]
    if world.has_lava:
        handles.append(Patch(fill=False, edgecolor=LAVA_COLOR, lw=2.0, label="lava"))
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=len(handles), fontsize=6,
              frameon=False, handlelength=1.2, columnspacing=1.0)
    return fig, ax


def actions_figure(world: GridWorld, action_counts: np.ndarray):
    """The matplotlib figure and axes of a bar chart of how often each action index was executed."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(3.0, 0.5 * world.num_actions + 1.5), 2.4))
    labels = [f"{i}:{a}" for i, a in enumerate(world.actions)]
    ax.bar(np.arange(len(labels)), action_counts, color="tab:blue")
    ax.set_xticks(np.arange(len(labels)), labels, rotation=45 if len(labels) > 5 else 0, fontsize=7)
    ax.set_ylabel("executed", fontsize=8)
    ax.tick_params(labelsize=7)
    return fig, ax


def plot_actions(world: GridWorld, action_counts: np.ndarray, path: str | Path, title: str = "") -> Path:
    """``actions_figure`` as a PNG at ``path``."""
    fig, ax = actions_figure(world, action_counts)
    return _save(_pyplot(), fig, ax, path, title)


def plot_lava_ratio(label: str, ratio_vs_ig: float, path: str | Path) -> Path:
    """Figure 4.2f: lava visits relative to other visits, normalised to the IG explorer."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(3.0, 2.4))
    ax.bar([0, 1], [1.0, ratio_vs_ig], color=["tab:gray", "tab:blue"])
    ax.set_xticks([0, 1], ["IG", label], fontsize=8)
    ax.axhline(1.0, color="black", lw=0.6, ls="--")
    ax.set_ylabel("lava / other visits\n(relative to IG)", fontsize=8)
    ax.tick_params(labelsize=7)
    return _save(plt, fig, ax, path)


def plot_run(
    world: GridWorld,
    visits: np.ndarray,
    action_counts: np.ndarray,
    out_dir: str | Path,
    label: str,
    prefix: str = "",
    reference_ig: Optional[np.ndarray] = None,
    ratio_vs_ig: Optional[float] = None,
) -> list[Path]:
    """All PNGs of one run into ``out_dir`` (created): ``{prefix}visits.png``,
    ``{prefix}actions.png`` and, for lava maps, ``{prefix}ig_visits.png`` and
    ``{prefix}lava_ratio.png``. Returns the paths written."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--plots {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    paths = [
        plot_visits(world, visits, out / f"{prefix}visits.png", f"{world.name}: {label}"),
        plot_actions(world, action_counts, out / f"{prefix}actions.png", f"{world.name}: {label}"),
    ]
    if reference_ig is not None:
        paths.append(plot_visits(world, reference_ig, out / f"{prefix}ig_visits.png", f"{world.name}: IG (reference)"))
    if ratio_vs_ig is not None and np.isfinite(ratio_vs_ig):
        paths.append(plot_lava_ratio(label, ratio_vs_ig, out / f"{prefix}lava_ratio.png"))
    return paths
