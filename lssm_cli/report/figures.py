"""Figures of a report that no command draws on its own (training curves, k-step error
against horizon, calibration, dataset streams), and embedding any matplotlib figure in the
page: inline SVG or a base64 PNG, so the file needs nothing beside it."""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.store import Episode
from lssm_cli.extras import pyplot as _pyplot

CURVES = {
    "model": (("ELBO", ("train_elbo", "val_elbo")), ("reconstruction NLL", ("train_recon", "val_recon")),
              ("KL", ("train_kl_z", "val_kl_z", "train_kl_s", "val_kl_s"))),
    "mbac-policy": (("imagined return", ("imagined_return",)), ("value loss", ("value_loss",)), ("policy std", ("policy_std",))),
    "sac-policy": (("return (last 100 training episodes)", ("return_mean",)),),
}
"""Per checkpoint kind, the panels of its training curves: title and the metrics.jsonl keys drawn."""

MAX_LINES = 10
"""Dimensions of a stream drawn at most (the first ones)."""


@dataclass
class Figure:
    """One embedded figure: ``html`` is an ``<svg>`` element or an ``<img>`` with a data URL."""

    title: str
    html: str
    caption: str = ""


def embed(fig, title: str, caption: str = "", fmt: str = "svg") -> Figure:
    """``fig`` as a ``Figure`` (closed afterwards): inline SVG (its XML prologue dropped), or
    a PNG at 90 dpi as a data URL."""
    plt = _pyplot()
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format=fmt, dpi=90)
    finally:
        plt.close(fig)
    if fmt == "png":
        data = base64.b64encode(buf.getvalue()).decode("ascii")
        html = f'<img alt="{_attr(title)}" src="data:image/png;base64,{data}">'
    else:
        text = buf.getvalue().decode("utf-8")
        html = text[text.index("<svg"):]
    return Figure(title, html, caption)


def _attr(text: str) -> str:
    return text.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;")


def curves_figure(runs: Mapping[str, Sequence[dict]], panels: Sequence[tuple[str, Sequence[str]]], x: str = "step"):
    """Training curves: a panel per ``panels`` entry (title, keys), each key of each run
    (label: its metrics.jsonl records) a line against ``x``; None when no panel has data."""
    drawn = [(t, keys) for t, keys in panels if any(k in r for recs in runs.values() for r in recs for k in keys)]
    if not drawn:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(drawn), figsize=(4.2 * len(drawn), 3), squeeze=False)
    for ax, (title, keys) in zip(axes[0], drawn):
        for label, recs in runs.items():
            for k in keys:
                pts = [(r[x], r[k]) for r in recs if isinstance(r.get(k), (int, float)) and x in r]
                if pts:
                    xs, ys = zip(*pts)
                    name = k if len(runs) == 1 else f"{label}: {k}" if len(keys) > 1 else label
                    ax.plot(xs, ys, marker="." if len(pts) < 30 else None, label=name)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(x.replace("_", " "), fontsize=8)
        ax.tick_params(labelsize=7)
        if len(keys) > 1 or len(runs) > 1:
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def horizon_error_figure(models: Mapping[str, dict]):
    """k-step prediction MSE against horizon: each model (label: ``evaluate_model``'s
    metrics) a line, its static baseline dashed in the same colour."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for label, m in models.items():
        hs = [int(h) for h in m["model"]["mse"]]
        line = ax.plot(hs, list(m["model"]["mse"].values()), marker="o", label=f"{label} model" if len(models) > 1 else "model")[0]
        ax.plot(hs, list(m["static"]["mse"].values()), ls="--", marker="x", color=line.get_color(),
                label=f"{label} static" if len(models) > 1 else "static (last observation)")
    ax.set_xlabel("horizon [steps]")
    ax.set_ylabel("MSE (normalised)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def calibration_figure(metrics: dict):
    """Share of true values within 1 and 2 predictive standard deviations against horizon,
    with the Gaussian ideal (0.68, 0.95) dashed."""
    plt = _pyplot()
    cal = metrics["calibration"]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for key, ideal, colour in (("within_1std", cal["ideal"]["within_1std"], "tab:blue"), ("within_2std", cal["ideal"]["within_2std"], "tab:orange")):
        hs = [int(h) for h in cal[key]]
        ax.plot(hs, list(cal[key].values()), marker="o", color=colour, label=key.replace("_", " "))
        ax.axhline(ideal, color=colour, ls="--", lw=0.8)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("horizon [steps]")
    ax.set_ylabel("share of true values")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def streams_figure(episodes: Sequence[Episode], robot: RobotConfig):
    """Raw values of every stream (a row each, the actions last) over time in each of
    ``episodes`` (a column each), one line per dimension (at most ``MAX_LINES``, named in
    the first column's legends)."""
    plt = _pyplot()
    rows = [(s.name, s.unit, robot.control_period / robot.per_step(s), s.labels if s.labels and len(s.labels) == s.dim else None,
             [np.reshape(ep.observations[s.name], (-1, s.dim)) for ep in episodes]) for s in robot.streams]  # stacked measurements in order
    rows.append(("actions", robot.actions[0].unit if robot.actions else "", robot.control_period, [a.name for a in robot.actions],
                 [ep.actions for ep in episodes]))
    cols = len(episodes)
    fig, axes = plt.subplots(len(rows), cols, figsize=(3.6 * cols + 1.2, 1.7 * len(rows)), squeeze=False, sharex="col")
    for r, (name, unit, period, labels, series) in enumerate(rows):
        for c, v in enumerate(series):
            ax = axes[r][c]
            t = np.arange(len(v)) * period
            for j in range(min(v.shape[1], MAX_LINES)):
                ax.plot(t, v[:, j], lw=0.9, label=labels[j] if labels else str(j))
            ax.tick_params(labelsize=7)
            if r == 0:
                ax.set_title(f"episode {c}", fontsize=9)
            if c == 0:
                ax.set_ylabel(name + (f" [{unit}]" if unit else ""), fontsize=8)
            if c == cols - 1:
                ax.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False, handlelength=1.0)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]", fontsize=8)
    fig.tight_layout()
    return fig
