"""Thesis figure 2.9 with the adaptation protocol's curves (``adaptation``): per model one
row, on the left one episode around the physics change (data black, filtered reconstruction
green, open-loop prediction blue with one predictive standard deviation shaded, the change
red), on the right the RMSE of the h-step predictions launched at every offset from the
change (solid), on the episodes without a change (dashed) and the static baseline's (grey).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lssm_cli.evaluate.model_eval import PredictionExample
from lssm_cli.extras import pyplot as _pyplot


def plot_adaptation(rows: Sequence[tuple[str, PredictionExample, Sequence[dict]]], change_at: int,
                    path: str | Path) -> Path:
    """One PNG at ``path``: per (name, example, curves of its runs) a row; the curves
    (``adaptation_curves`` of each training run) are averaged over the runs. ``change_at``:
    the example's t_c (its first transition under the new physics)."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 2.6 * len(rows)), squeeze=False,
                             gridspec_kw={"width_ratios": [3, 2]})
    for (name, ex, runs), (left, right) in zip(rows, axes):
        k, t = ex.filter_steps, np.arange(len(ex.x))
        for i in range(ex.x.shape[1]):
            label = ex.labels[i] if i < len(ex.labels) else str(i)
            left.plot(t, ex.x[:, i], color="black", lw=1.1, label="data" if i == 0 else None)
            left.plot(t[:k], ex.filtered[:, i], color="tab:green", lw=1.1, label="filtered" if i == 0 else None)
            left.plot(t[k - 1 :], np.r_[ex.filtered[-1, i], ex.mean[:, i]], color="tab:blue", lw=1.1,
                      label="prediction" if i == 0 else None)
            left.fill_between(t[k:], ex.mean[:, i] - ex.std[:, i], ex.mean[:, i] + ex.std[:, i], color="tab:blue",
                              alpha=0.25, lw=0)
            left.annotate(label, (t[-1], ex.x[-1, i]), fontsize=7, xytext=(3, 0), textcoords="offset points")
        left.axvline(change_at, color="red", lw=1.0, label="physics change")
        left.axvline(k - 1, color="grey", lw=0.8, ls="--", label="end of filtering")
        left.set_title(f"{name}: episode {ex.episode}, filter {k}, predict {len(ex.x) - k}", fontsize=9)
        left.set_xlabel("step", fontsize=8)
        r = np.asarray(runs[0]["offsets"])
        for h, color in zip(runs[0]["horizons"], ("tab:orange", "tab:purple", "tab:cyan", "tab:olive")):
            for part, ls in (("change", "-"), ("control", "--")):
                if part in runs[0]["model"]:
                    mean = np.mean([c["model"][part][str(h)] for c in runs], 0)
                    right.plot(r, mean, color=color, ls=ls, lw=1.1, label=f"{h}-step, {'changed' if part == 'change' else 'no change'}")
            right.plot(r, runs[0]["static"]["change"][str(h)], color="grey", lw=0.8, ls=":",
                       label="static (last observation)" if h == runs[0]["horizons"][0] else None)
        right.axvline(0, color="red", lw=1.0)
        right.set_yscale("log")
        right.set_xlabel("launch step - change step", fontsize=8)
        right.set_ylabel("RMSE", fontsize=8)
        right.set_title(f"prediction error around the change (mean of {len(runs)} runs)", fontsize=9)
        for ax in (left, right):
            ax.tick_params(labelsize=7)
    axes[0][0].legend(fontsize=7, loc="lower left")
    axes[0][1].legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
