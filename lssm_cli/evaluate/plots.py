"""Prediction plots in the style of thesis figures 2.9 and 3.8: per observation dimension
the data (black), the filtered reconstruction over the first K steps (cyan) and the
open-loop prediction mean (magenta) with a shaded band of one predictive standard deviation,
on the normalised scale the model sees; a dashed line where filtering ends.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lssm_cli.evaluate.model_eval import PredictionExample
from lssm_cli.extras import pyplot as _pyplot


def prediction_figure(ex: PredictionExample, control_period: float | None = None):
    """The matplotlib figure of one example: one subplot per observation dimension; time in
    seconds when ``control_period`` is given, else in steps."""
    plt = _pyplot()
    k, length, d = ex.filter_steps, len(ex.x), ex.x.shape[1]
    dt = control_period or 1.0
    t = np.arange(length) * dt
    cols = min(d, 3 if d > 4 else 2 if d > 1 else 1)
    rows = math.ceil(d / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.0 * cols, 2.2 * rows), sharex=True, squeeze=False)
    for i in range(d):
        ax = axes[i // cols][i % cols]
        ax.plot(t, ex.x[:, i], color="black", lw=1.2, label="data")
        ax.plot(t[:k], ex.filtered[:, i], color="c", lw=1.2, label="filtered")
        tp = t[k:]
        # the prediction line starts at the last filtered point, where it branches off
        ax.plot(t[k - 1 :], np.r_[ex.filtered[-1, i], ex.mean[:, i]], color="m", lw=1.2, label="prediction (mean)")
        ax.fill_between(tp, ex.mean[:, i] - ex.std[:, i], ex.mean[:, i] + ex.std[:, i], color="m", alpha=0.25, lw=0,
                        label="prediction ± 1 std")
        ax.axvline(t[k - 1], color="red", lw=0.8, ls="--", label="end of filtering")
        ax.set_title(ex.labels[i] if i < len(ex.labels) else str(i), fontsize=9)
        ax.tick_params(labelsize=7)
        if i % cols == 0:
            ax.set_ylabel("normalised value", fontsize=8)
    for j in range(d, rows * cols):
        axes[j // cols][j % cols].axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]" if control_period else "step", fontsize=8)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle(f"episode {ex.episode}, from step {ex.start}: filter {k} steps, predict {length - k}", fontsize=10)
    fig.tight_layout()
    return fig


def plot_predictions(
    examples: Sequence[PredictionExample],
    out_dir: str | Path,
    control_period: float | None = None,
    prefix: str = "prediction",
) -> list[Path]:
    """One PNG per example (``prediction_figure``), ``{prefix}_ep{episode}_t{start}.png`` in
    ``out_dir`` (created). Returns the paths written."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for ex in examples:
        fig = prediction_figure(ex, control_period)
        path = out / f"{prefix}_ep{ex.episode}_t{ex.start}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
