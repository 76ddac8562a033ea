"""Side by side: several inputs of one kind (successive refits of a model, policies, train
runs, datasets, exploration runs) in one table, with overlaid curves, the best marked and
the change of the ranking metric against the previous input (in the order given).

Models rank by the prediction MSE averaged over the horizons evaluated (lower is better;
unevaluated ones by their validation ELBO, higher is better), policies by their evaluation
return (fly-to-marker: success rate), train runs by their last evaluation return.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional

from lssm_cli.evaluate.policy_plots import returns_figure
from lssm_cli.report.figures import CURVES, curves_figure, embed, horizon_error_figure
from lssm_cli.report.sections import Section, Table, fmt
from lssm_cli.report.settings import ReportParams

GROUPS = {"dataset": "datasets", "model": "models", "mbac-policy": "policies", "sac-policy": "policies",
          "train-run": "train runs", "explore-run": "exploration runs"}
"""Input kind -> the comparison it goes into (MBAC and SAC policies side by side)."""


def comparisons(sections: Sequence[Section], params: ReportParams) -> list[Section]:
    """One comparison section per group of ``GROUPS`` that holds two inputs or more."""
    groups: dict[str, list[Section]] = {}
    for s in sections:
        groups.setdefault(GROUPS[s.kind], []).append(s)
    out = []
    for group, members in groups.items():
        if len(members) > 1:
            out.append(_COMPARE[group](members, params))
    return out


def _name(s: Section) -> str:
    return Path(s.path).name or s.path


def _comparison(group: str, members: list[Section]) -> Section:
    """An empty comparison section of ``members``, a group of ``GROUPS``."""
    return Section(f"comparison of {len(members)} {group}", "comparison", summary={"kind": group, "inputs": [m.path for m in members]})


def _change(values: list[Optional[float]]) -> list[str]:
    """Each value's change against the previous one: absolute and relative."""
    out = ["-"]
    for prev, cur in zip(values, values[1:]):
        if prev is None or cur is None:
            out.append("-")
            continue
        rel = f" ({100 * (cur - prev) / abs(prev):+.0f}%)" if prev else ""
        out.append(f"{cur - prev:+.4g}{rel}")
    return out


def _ranked(c: Section, members: list[Section], metric: str, values: list[Optional[float]], higher: bool) -> None:
    """Mark the best of ``values`` in the table and record the ranking in ``c.summary``."""
    known = [(v, i) for i, v in enumerate(values) if v is not None]
    c.summary.update(metric=metric, better="higher" if higher else "lower",
                     values={m.path: v for m, v in zip(members, values)},
                     change={m.path: (None if p is None or v is None else v - p) for m, p, v in zip(members[1:], values, values[1:])})
    if not known:
        c.summary["best"] = None
        c.notes.append(f"no {metric} to rank by")
        return
    best = (max if higher else min)(known)[1]
    c.summary["best"] = members[best].path
    c.tables[0].marked = [best]
    c.tables[0].rows[best][0] += " ★ best"
    c.facts.append(("best", f"{_name(members[best])} ({metric} {fmt(values[best])}, {'higher' if higher else 'lower'} is better)"))


def _models(members: list[Section], params: ReportParams) -> Section:
    c = _comparison("models", members)
    evals = [m.summary.get("evaluation") for m in members]
    if all(evals):
        metric, values, higher = "mean prediction MSE", [e["mean_mse"] for e in evals], False
    else:
        metric, higher = "validation ELBO", True
        values = [(m.summary.get("val") or {}).get("elbo") for m in members]
    horizons = sorted({h for e in evals if e for h in e["mse"]}, key=int)
    rows = []
    for m, e, ch in zip(members, evals, _change(values)):
        rows.append([_name(m), fmt(m.summary["step"]), fmt((m.summary.get("val") or {}).get("elbo")), fmt(e["mean_mse"]) if e else "-",
                     *(fmt(e["mse"].get(h)) if e else "-" for h in horizons), ch])
    c.tables.append(Table("models side by side", ["checkpoint", "step", "validation ELBO", "mean MSE", *(f"MSE h={h}" for h in horizons),
                          f"change of {metric} vs previous"], rows, note="MSE of open-loop predictions on normalised observations"))
    _ranked(c, members, metric, values, higher)
    fig = curves_figure({_name(m): m.records for m in members}, [("validation ELBO", ("val_elbo",))])
    if fig is not None:
        c.figures.append(embed(fig, "training curves, overlaid", "", params.figures))
    evaluated = {_name(m): m.summary["_metrics"] for m in members if "_metrics" in m.summary}
    if evaluated:
        c.figures.append(embed(horizon_error_figure(evaluated), "k-step prediction error, overlaid", "dashed: each model's static baseline", params.figures))
    return c


def _policies(members: list[Section], params: ReportParams) -> Section:
    c = _comparison("policies", members)
    evals = [m.summary.get("evaluation") or {} for m in members]
    if any(e.get("protocol") == "fly-to-marker" for e in evals):
        metric, values = "success rate", [e.get("success_rate") for e in evals]
    else:
        metric, values = "evaluation return", [e.get("return_mean") for e in evals]
    rows = [[_name(m), m.kind, fmt(m.summary.get("step")), fmt(e.get("return_mean")), fmt(e.get("return_std")),
             "-" if e.get("success_rate") is None else f"{100 * e['success_rate']:.0f}%", ch]
            for m, e, ch in zip(members, evals, _change(values))]
    c.tables.append(Table("policies side by side", ["checkpoint", "kind", "step", "return mean", "return std", "success rate",
                          f"change of {metric} vs previous"], rows, note=f"evaluated on the same fixed seeds from {params.seed}"))
    _ranked(c, members, metric, values, True)
    curves = {k: v for m in members for k, v in m.curves.items()}
    if curves:
        c.figures.append(embed(returns_figure(curves), "return over environment steps, overlaid", "", params.figures))
    kinds = {m.kind for m in members}
    if len(kinds) == 1:
        fig = curves_figure({_name(m): m.records for m in members}, CURVES[kinds.pop()][:1])
        if fig is not None:
            c.figures.append(embed(fig, "training curves, overlaid", "", params.figures))
    return c


def _train_runs(members: list[Section], params: ReportParams) -> Section:
    c = _comparison("train runs", members)
    values = [m.summary.get("last_return") for m in members]
    rows = [[_name(m), m.summary["env"], fmt(m.summary.get("env_steps")), fmt(m.summary.get("cycles")), fmt(m.summary.get("last_return")),
             fmt(m.summary.get("best_return")), ch] for m, ch in zip(members, _change(values))]
    c.tables.append(Table("train runs side by side", ["run", "env", "env steps", "cycles", "last evaluation return", "best evaluation return",
                          "change of the last return vs previous"], rows))
    _ranked(c, members, "last evaluation return", values, True)
    curves = {_name(m): v for m in members for v in m.curves.values()}
    if curves:
        c.figures.append(embed(returns_figure(curves), "return over environment steps, overlaid", "", params.figures))
    return c


def _datasets(members: list[Section], params: ReportParams) -> Section:
    c = _comparison("datasets", members)
    steps = [float(m.summary["steps"]) for m in members]
    rows = [[_name(m), m.summary["env"], fmt(m.summary["episodes"]), fmt(m.summary["steps"]), fmt(m.summary["return_mean"]),
             fmt(m.summary["collections"]), ch] for m, ch in zip(members, _change(steps))]
    c.tables.append(Table("datasets side by side", ["dataset", "env", "episodes", "steps", "mean return", "collection runs",
                          "change of steps vs previous"], rows))
    return c


def _explore_runs(members: list[Section], params: ReportParams) -> Section:
    c = _comparison("exploration runs", members)
    coverage = [m.summary["coverage"] for m in members]
    rows = [[_name(m), m.summary["env"], m.summary["criterion"], fmt(m.summary["steps"]), f"{100 * m.summary['coverage']:.0f}%",
             fmt(m.summary["lava_ratio_vs_ig"], 3), ch] for m, ch in zip(members, _change(coverage))]
    c.tables.append(Table("exploration runs side by side", ["run", "env", "criterion", "steps", "cells visited", "lava visits vs IG",
                          "change of cells visited vs previous"], rows))
    return c


_COMPARE: dict[str, Any] = {"models": _models, "policies": _policies, "train runs": _train_runs, "datasets": _datasets,
                            "exploration runs": _explore_runs}
