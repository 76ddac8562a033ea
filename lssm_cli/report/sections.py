"""One section of a report per input: what ``lssm info`` says of it, what ``lssm evaluate``
measures on it (with a report's small budgets, ``ReportParams``), and the figures of both.

``section(path, ...)`` decides by what the path holds: a dataset, a model or policy
checkpoint, an exploration run file, or a ``lssm train`` run folder (a section for the run
with subsections for its dataset, model and policy). A section's ``summary`` (plain JSON
types) is what ``--json`` prints and what comparisons (``report.compare``) read.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lssm_cli.config.tree import flatten
from lssm_cli.data.describe import describe_dataset
from lssm_cli.data.store import DatasetReader
from lssm_cli.envs import DRONE_SIM_ID, default_robot_config
from lssm_cli.errors import LssmError
from lssm_cli.evaluate.plots import prediction_figure
from lssm_cli.evaluate.policy_plots import (
    flight_error_figure,
    flights_top_figure,
    quiver_figure,
    return_rows,
    returns_figure,
    trajectory_figure,
    trajectory_streams,
)
from lssm_cli.explore.plots import actions_figure, visits_figure
from lssm_cli.explore.run import ExplorationRun, describe_run as describe_explore_run, is_run_file, summarise
from lssm_cli.models.describe import describe
from lssm_cli.outputs import MetricsLog
from lssm_cli.report.figures import CURVES, Figure, calibration_figure, curves_figure, embed, horizon_error_figure, streams_figure
from lssm_cli.report.settings import ReportParams
from lssm_cli.run.evaluation import evaluate
from lssm_cli.run.loop import describe_run as describe_train_run

KINDS = ("dataset", "model", "mbac-policy", "sac-policy", "explore-run", "train-run")
"""What an input of a report can be."""


@dataclass
class Table:
    """A table of strings; ``marked`` rows are highlighted (the best of a comparison,
    features clipped by their range)."""

    title: str
    columns: list[str]
    rows: list[list[str]]
    marked: list[int] = field(default_factory=list)
    note: str = ""


@dataclass
class Section:
    """What a report shows of one input (``kind`` one of ``KINDS``) or one comparison."""

    title: str
    kind: str
    path: str = ""
    facts: list[tuple[str, str]] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    curves: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    records: list[dict[str, Any]] = field(default_factory=list)
    subsections: list["Section"] = field(default_factory=list)

    def walk(self):
        """This section and its subsections, depth first."""
        yield self
        for s in self.subsections:
            yield from s.walk()


Progress = Callable[[str], None]
"""``on_progress(message)``: what the report works on now."""


def fmt(v: Any, digits: int = 4) -> str:
    """A value for a table cell: numbers to ``digits`` significant digits, None as '-'."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(fmt(x, 3) for x in v) + "]"
    if isinstance(v, dict):
        return json.dumps(v)
    return str(v)


def kind_of(path: str | Path) -> tuple[str, dict[str, Any] | None]:
    """The kind of input at ``path`` (one of ``KINDS``) and, for datasets and checkpoints,
    ``lssm info``'s description of it (read once)."""
    path = Path(path)
    if path.is_dir() and (path / "loop.json").is_file():
        return "train-run", None
    if is_run_file(path):
        return "explore-run", None
    d = describe(path)
    return d["kind"], d


def section(path: str | Path, params: ReportParams, data: Sequence[str | Path] = (), on_progress: Progress | None = None,
            known: tuple[str, dict[str, Any] | None] | None = None) -> Section:
    """The section of the input at ``path`` (``known``: its ``kind_of``, when read already);
    ``data`` are the datasets a model is evaluated on (default: those it was trained on,
    where they still exist)."""
    kind, d = known or kind_of(path)
    say = on_progress or (lambda _m: None)
    if kind == "train-run":
        return train_run_section(Path(path), params, on_progress)
    if kind == "explore-run":
        return explore_section(Path(path), params)
    if kind == "dataset":
        return dataset_section(Path(path), params, d)
    if kind == "model":
        say(f"evaluate {path}")
        return model_section(Path(path), params, d, data)
    say(f"evaluate {path}")
    return policy_section(Path(path), params, d, data)


def public(summary: dict[str, Any]) -> dict[str, Any]:
    """``summary`` without the entries kept for comparisons only (names starting with _)."""
    return {k: v for k, v in summary.items() if not k.startswith("_")}


def _settings_table(settings: dict[str, Any], title: str = "settings (--set names)") -> Table:
    return Table(title, ["name", "value"], [[k, fmt(v)] for k, v in flatten(settings).items()])


def training_records(checkpoint: Path) -> list[dict[str, Any]]:
    """The records of ``metrics.jsonl`` beside ``checkpoint`` that name it and a step."""
    records = MetricsLog(checkpoint.parent / "metrics.jsonl").records()
    return [r for r in records if r.get("checkpoint") == checkpoint.name and isinstance(r.get("step"), int)]


def _curves(s: Section, path: Path, kind: str, fmt_: str) -> None:
    s.records = training_records(path)
    fig = curves_figure({path.name: s.records}, CURVES[kind]) if s.records else None
    if fig is not None:
        s.figures.append(embed(fig, "training curves", f"from {path.parent / 'metrics.jsonl'}, {len(s.records)} records", fmt_))


def dataset_section(path: Path, params: ReportParams, d: dict[str, Any] | None = None) -> Section:
    """Episodes, steps, streams with shapes and observed against configured ranges,
    collection runs and seeds (``describe_dataset``), and the first episodes of each stream."""
    d = d or describe_dataset(path)
    s = Section(f"dataset {path.name}", "dataset", str(path))
    length, ret = d["episode_length"], d["return"]
    s.facts = [("file", d["file"]), ("format", f"lssm dataset v{d['format_version']}"), ("created", f"{d['created_at']} by lssm {d['lssm_version']}"),
               ("env", d["env_id"]), ("robot", d["robot"]), ("control period", f"{d['control_period_s']} s"),
               ("episodes", str(d["episodes"])), ("steps", str(d["steps"])),
               ("episode length", f"{length['min']:.0f}-{length['max']:.0f} (mean {length['mean']:.1f})" if length else "-"),
               ("ended", f"{d['episodes_terminated']} terminated, {d['episodes_truncated']} truncated"),
               ("return", f"{ret['mean']:.3g} ± {ret['std']:.3g} (min {ret['min']:.3g}, max {ret['max']:.3g})" if ret else "-")]
    s.tables.append(Table("collection runs", ["first episode", "episodes", "policy", "params", "seed", "started"],
                          [[fmt(c.get("first_episode")), fmt(c.get("episodes")), fmt(c.get("policy")), fmt(c.get("params") or "-"),
                            fmt(c.get("seed")), fmt(c.get("started_at"))] for c in d["collections"]]))
    s.tables.append(Table("sensor streams", ["stream", "raw shape", "period s", "unit", "transform", "observed min", "observed max"],
                          [[st["name"] + (" (goal)" if st["goal"] else ""), fmt(tuple(st["shape"])), fmt(st["period_s"]), st["unit"] or "-",
                            st["transform"] or "-", fmt(st["observed_min"]), fmt(st["observed_max"])] for st in d["streams"]]))
    rows, clipped = [], []
    for st in d["streams"]:
        for f in st["features"]:
            if f["outside_range"] > 0:
                clipped.append(len(rows))
            rows.append([st["name"], f["label"], fmt(f["range"]), fmt(f["observed_min"]), fmt(f["observed_max"]), f"{100 * f['outside_range']:.1f}%"])
    s.tables.append(Table("features against their configured normalisation ranges", ["stream", "dim", "configured range", "observed min",
                          "observed max", "clipped"], rows, clipped, "highlighted: features the normaliser clips"))
    s.tables.append(Table("actions", ["action", "unit", "limits", "observed min", "observed max"],
                          [[a["name"], a["unit"], fmt(a["limits"]), fmt(a["observed_min"]), fmt(a["observed_max"])] for a in d["actions"]]))
    if params.trajectories and d["episodes"]:
        with DatasetReader(path) as r:
            robot = r.header.robot_config
            eps = [r.episode(i) for i in range(min(params.trajectories, len(r)))]
        s.figures.append(embed(streams_figure(eps, robot), f"the first {len(eps)} episodes",
                               "raw values of every stream (a row each) and the commands (last row)", params.figures))
    s.summary = {"kind": "dataset", "path": str(path), "episodes": d["episodes"], "steps": d["steps"],
                 "return_mean": ret["mean"] if ret else None, "env": d["env_id"], "robot": d["robot"],
                 "collections": len(d["collections"]), "lssm_version": d["lssm_version"]}
    return s


def model_data(d: dict[str, Any], data: Sequence[str | Path]) -> list[Path]:
    """The datasets a model is evaluated on: ``data``, else those it was trained on that
    still exist."""
    if data:
        return [Path(p) for p in data]
    return [Path(p) for p in d.get("datasets") or [] if Path(p).is_file()]


def model_section(path: Path, params: ReportParams, d: dict[str, Any], data: Sequence[str | Path] = ()) -> Section:
    """Config, training curves, and (``params.evaluate``) the k-step prediction error per
    horizon and per stream against the static baseline, calibration and prediction plots
    (``lssm evaluate``'s protocol on a report's budget)."""
    s = Section(f"model {path.name}", "model", str(path))
    s.facts = [("file", d["file"]), ("checkpoint", f"lssm model v{d['format_version']}, saved {d['saved_at']} by lssm {d['lssm_version']} (torch {d['torch_version']})"),
               ("model", d["model"]), ("step", str(d["step"])), ("robot", fmt(d["robot"])), ("state dim", fmt(d["dims"]["state"])),
               ("seed", fmt(d["seed"])), ("trained on", ", ".join(d["datasets"]) or "-"),
               ("episodes", f"{d['train_episodes']} train / {d['val_episodes']} validation")]
    if d.get("val"):
        s.tables.append(Table("validation loss at the checkpoint", list(d["val"]), [[fmt(v) for v in d["val"].values()]]))
    s.settings = {"model": d["params"], "train": d["train"]}
    _curves(s, path, "model", params.figures)
    s.summary = {"kind": "model", "path": str(path), "model": d["model"], "step": d["step"], "val": d.get("val")}
    datasets = model_data(d, data)
    if params.evaluate and not datasets:
        s.notes.append("not evaluated: none of the datasets it was trained on is here; pass data to evaluate it on")
    else:
        _evaluated(s, params, lambda: evaluate(path, datasets, filter_steps=params.filter_steps, horizons=params.horizons, samples=params.samples,
                                                max_windows=params.max_windows, seed=params.seed, examples=params.predictions > 0,
                                                probes=probe_keys(datasets[0], params.probes)),
                   _model_evaluation)
    s.tables.append(_settings_table(s.settings, "hyperparameters (--set names)"))
    return s


MAX_AUTO_PROBES = 6


def probe_keys(dataset: str | Path, asked: Sequence[str] | None) -> list[str]:
    """The infos keys to probe: ``asked``, or (None) every per-step scalar the first episode
    of ``dataset`` records (one value per observation, numbers or flags; ``time`` aside), at
    most ``MAX_AUTO_PROBES``."""
    if asked is not None:
        return list(asked)
    with DatasetReader(dataset) as r:
        if not len(r):
            return []
        ep = r.episode(0)
    steps = len(ep.actions) + 1
    return [k for k, v in ep.infos.items() if k != "time" and np.asarray(v).shape == (steps,)
            and np.asarray(v).dtype.kind in "biuf"][:MAX_AUTO_PROBES]


def _evaluated(s: Section, params: ReportParams, run: Callable[[], Any], record: Callable[[Section, Any, ReportParams], None]) -> None:
    """``record`` into ``s`` the result of ``run`` (an ``evaluate``), unless evaluations are
    off; an evaluation that fails is a note of the section, not the end of the report."""
    if not params.evaluate:
        s.notes.append("not evaluated (report.evaluate=false)")
        return
    try:
        result = run()
    except LssmError as e:
        s.notes.append(f"not evaluated: {e}")
        return
    record(s, result, params)


def mean_mse(metrics: dict[str, Any]) -> float:
    """A model's prediction MSE averaged over the horizons evaluated: what comparisons rank by."""
    v = list(metrics["model"]["mse"].values())
    return sum(v) / len(v)


def _model_evaluation(s: Section, r, params: ReportParams) -> None:
    m = r.metrics
    s.notes += r.warnings
    s.facts.append(("evaluated on", f"{r.split.describe()}; {m['windows']} windows, filter {m['filter_steps']} steps, {m['samples']} samples, seed {m['seed']}"))
    cal = m["calibration"]
    rows = [[h, fmt(m["model"]["mse"][h]), fmt(m["static"]["mse"][h]), fmt(m["model"]["mse"][h] / m["static"]["mse"][h] if m["static"]["mse"][h] else None, 3),
             fmt(m["model"]["rmse"][h]), f"{cal['within_1std'][h]:.2f}", f"{cal['within_2std'][h]:.2f}"] for h in m["model"]["mse"]]
    s.tables.append(Table("open-loop prediction error (normalised observations)", ["horizon", "model MSE", "static MSE", "model / static",
                          "model RMSE", "within 1 std", "within 2 std"], rows,
                          note=f"filter reconstruction MSE {m['filter']['mse']:.4g}; calibration ideal 0.68 / 0.95"))
    hs = list(m["model"]["mse"])
    streams = m["model"]["per_stream"]
    s.tables.append(Table("RMSE per stream: model / static", ["stream", *(f"h={h}" for h in hs)],
                          [[name, *(f"{v['rmse'][h]:.3g} / {m['static']['per_stream'][name]['rmse'][h]:.3g}" for h in hs)] for name, v in streams.items()]))
    s.figures.append(embed(horizon_error_figure({s.title: m}), "k-step prediction error", "model against the static baseline (repeat the last filtered observation)", params.figures))
    s.figures.append(embed(calibration_figure(m), "calibration", "share of true values within 1 and 2 predictive std (dashed: Gaussian ideal)", params.figures))
    for ex in r.examples[: params.predictions]:
        s.figures.append(embed(prediction_figure(ex), f"prediction, episode {ex.episode}",
                               "data (black), filtered (cyan), open-loop prediction mean ± 1 std (magenta); thesis figures 2.9/3.8", params.figures))
    s.summary["evaluation"] = {"split": m["split"], "windows": m["windows"], "mse": m["model"]["mse"], "static_mse": m["static"]["mse"],
                               "mean_mse": mean_mse(m), "calibration": {"within_1std": cal["within_1std"], "within_2std": cal["within_2std"]},
                               "data": m["data"]}
    if m.get("probes"):
        _probe_table(s, m["probes"])
    s.summary["_metrics"] = m


def _probe_table(s: Section, probes: dict[str, Any]) -> None:
    """The latent probes (``evaluate.probes``): each info's read-out score per feature set,
    the raw observation the reference of what the latent adds."""
    keys = probes["keys"]
    sets = list(next(iter(keys.values()))["scores"]) if keys else []
    rows = [[key, e["metric"], *(fmt(e["scores"][f], 3) for f in sets),
             fmt(e["correlation"]["best"], 3) if "correlation" in e else "-"] for key, e in keys.items()]
    s.tables.append(Table("latent probes (held-out episodes)", ["info", "score", *(f"from {f}" for f in sets), "best |corr| dim of s"],
                          rows, note=f"{probes['split']}; R² for quantities, F1 for events; lssm evaluate --probe"))
    s.summary["probes"] = {key: {"metric": e["metric"], "scores": e["scores"]} for key, e in keys.items()}


def policy_section(path: Path, params: ReportParams, d: dict[str, Any], data: Sequence[str | Path] = ()) -> Section:
    """Config, training curves, return over env steps (from a run's metrics), and
    (``params.evaluate``) an evaluation in its env: returns, final errors, success rate,
    trajectories against goals; on drone-sim the fly-to-marker flights and, for an MBAC
    policy, the quiver plot over ``data`` (default: the flights it was trained on)."""
    kind = d["kind"]
    s = Section(f"policy {path.name}", kind, str(path))
    s.facts = [("file", d["file"]), ("checkpoint", f"lssm {kind} v{d['format_version']}, saved {d['saved_at']} by lssm {d['lssm_version']}"),
               ("env", d["env_id"]), ("robot", fmt(d["robot"])), ("seed", fmt(d["seed"]))]
    if kind == "mbac-policy":
        s.facts += [("step", str(d["step"])), ("model", f"{d['model_kind']} from {d['model_checkpoint']} (step {d['model_step']})"),
                    ("trained on", ", ".join(d["datasets"] or []) or "-")]
        if d.get("metrics"):
            s.tables.append(Table("last update", list(d["metrics"]), [[fmt(v) for v in d["metrics"].values()]]))
        s.settings = {"mbac": d["params"] or {}}
    else:
        s.facts += [("env steps", f"{d['env_steps']} ({d['episodes']} episodes)"), ("mean return, last 100 training episodes", fmt(d.get("return_mean_last100")))]
        s.settings = {"sac": d["hyperparameters"] or {}}
    _curves(s, path, kind, params.figures)
    s.summary = {"kind": kind, "path": str(path), "env": d["env_id"], "step": d.get("step", d.get("env_steps"))}
    if not (path.parent / "loop.json").is_file():  # a train run's section draws its own
        rows = return_rows(path.parent / "metrics.jsonl")
        if rows:
            s.curves[path.name] = rows
            s.figures.append(embed(returns_figure({path.name: rows}), "return over environment steps", "evaluations on fixed seeds", params.figures))
    flights = list(data) if kind == "mbac-policy" and d["env_id"] == DRONE_SIM_ID else []
    _evaluated(s, params, lambda: evaluate(path, flights, episodes=params.episodes, seed=params.seed, examples=True), _policy_evaluation)
    s.tables.append(_settings_table(s.settings, "hyperparameters (--set names)"))
    return s


def _stat(d: dict | None, unit: str = "") -> str:
    return "-" if not d else f"mean {d['mean']:.3g}{unit}, median {d['median']:.3g}{unit}"


def _policy_evaluation(s: Section, r, params: ReportParams) -> None:
    m = r.metrics
    ev: dict[str, Any] = {"protocol": r.protocol}
    if r.protocol == "episodes":
        ev.update(return_mean=m["return_mean"], return_std=m["return_std"], episodes=len(m["returns"]), seed=params.seed,
                  success_rate=m["success"]["rate"] if "success" in m else None,
                  final_position_error_cm=(m.get("final_position_error_cm") or {}).get("mean"),
                  final_orientation_error_deg=(m.get("final_orientation_error_deg") or {}).get("mean"))
        s.tables.append(Table(f"evaluation in {m['env']}: {len(m['returns'])} episodes on fixed seeds from {params.seed}",
                              ["return", "success rate", "final position error", "final orientation error"],
                              [[f"{m['return_mean']:.3g} ± {m['return_std']:.2g}", "-" if ev["success_rate"] is None else f"{100 * ev['success_rate']:.0f}%",
                                _stat(m.get("final_position_error_cm"), " cm"), _stat(m.get("final_orientation_error_deg"), " deg")]]))
        robot = default_robot_config(m["env"])
        for i, ep in enumerate(r.examples[: params.trajectories]):
            streams = trajectory_streams(ep)
            if streams is None:
                break
            s.figures.append(embed(trajectory_figure(ep, i, *streams, robot=robot), f"trajectory {i} against its goal", "", params.figures))
    else:
        from lssm_cli.evaluate.protocols import format_stat

        ev.update(return_mean=None, success_rate=m["success_rate"], final_position_error_cm=(m["final_position_error_cm"] or {}).get("mean"),
                  flights=m["flights"])
        s.tables.append(Table(f"fly to marker, yaw {'enabled' if m['yaw'] else 'disabled'} ({m['flights']} flights)",
                              ["success rate", "time [s]", "final pos. [cm]", "final yaw [deg]", "closest [cm]"],
                              [[f"{100 * m['success_rate']:.0f}%", format_stat(m["time_to_success_s"]), format_stat(m["final_position_error_cm"]),
                                format_stat(m["final_yaw_error_deg"]), format_stat(m["closest_approach_cm"])]]))
        s.figures.append(embed(flight_error_figure(r.examples), "position error of the flights", "thesis figures 3.6/3.7", params.figures))
        s.figures.append(embed(flights_top_figure(r.examples), "flights from above", "", params.figures))
        if r.quiver is not None:
            s.figures.append(embed(quiver_figure(r.quiver), "policy quiver", "mean roll / pitch command per cell; thesis figure 3.5b", params.figures))
    s.summary["evaluation"] = ev


def explore_section(path: Path, params: ReportParams) -> Section:
    """An exploration run: settings, progress, visitation heatmap (and the information-gain
    reference on lava maps), action histogram."""
    d = describe_explore_run(path)
    run = ExplorationRun.load(path)
    summ = summarise(run, path)
    w = run.world
    s = Section(f"exploration {path.name}", "explore-run", str(path))
    visits = run.visit_counts()
    coverage = float((visits > 0).mean()) if len(visits) else 0.0
    lava = summ["lava"]
    s.facts = [("file", str(path)), ("run", f"lssm exploration run v{d['format_version']}, created {d['created_at']} by lssm {d['lssm_version']}"),
               ("env", f"{w.name} ({d['layout'] or 'built in'})"), ("criterion", summ["criterion"]), ("horizon", str(summ["horizon"])),
               ("steps", f"{summ['completed_steps']} of {summ['steps']}" + ("" if summ["complete"] else " (incomplete)")),
               ("seed", str(summ["seed"])), ("cells visited", f"{100 * coverage:.0f}% of {len(visits)}"), ("time", f"{summ['seconds']:.1f} s")]
    if lava:
        s.facts.append(("lava visits", f"{lava['visits']} (ratio to other visits {fmt(lava['visit_ratio'], 3)}, relative to IG {fmt(lava['ratio_vs_ig'], 3)})"))
    fig, ax = visits_figure(w, visits)
    ax.set_title(f"{w.name}: {summ['criterion']}", fontsize=9)
    s.figures.append(embed(fig, "visitation heatmap", "thesis figures 4.1-4.4", params.figures))
    if run.reference_ig_visits is not None and summ["criterion"] != "ig":
        fig, ax = visits_figure(w, run.reference_ig_visits)
        ax.set_title(f"{w.name}: IG (reference)", fontsize=9)
        s.figures.append(embed(fig, "visitation heatmap of the information-gain reference", "same seed and steps", params.figures))
    fig, _ = actions_figure(w, run.action_counts())
    s.figures.append(embed(fig, "actions executed", "", params.figures))
    s.settings = d["config"]
    s.tables.append(_settings_table(s.settings))
    s.summary = {"kind": "explore-run", "path": str(path), "env": w.name, "criterion": summ["criterion"], "steps": summ["completed_steps"],
                 "coverage": coverage, "lava_ratio_vs_ig": lava["ratio_vs_ig"] if lava else None}
    return s


def train_run_section(path: Path, params: ReportParams, on_progress: Progress | None = None) -> Section:
    """A ``lssm train`` run folder: progress, return over env steps, the cycles, the
    resolved settings, and subsections for its dataset, model (evaluated on its dataset) and policy."""
    d = describe_train_run(path)
    s = Section(f"train run {path.name or path}", "train-run", str(path))
    last = d.get("last") or {}
    s.facts = [("folder", str(path)), ("env", d["env"]), ("seed", fmt(d["seed"])), ("cycles done", fmt(d["cycle"])),
               ("env steps", fmt(last.get("env_steps"))), ("last evaluation return", fmt(last.get("eval_return_mean")))]
    cycles = [r for r in MetricsLog(path / "metrics.jsonl").records() if "cycle" in r]
    rows = return_rows(path / "metrics.jsonl")
    if rows:
        s.curves[s.title] = rows
        s.figures.append(embed(returns_figure({path.name: rows}), "return over environment steps", "evaluations on fixed seeds during the run", params.figures))
    s.tables.append(Table("cycles", ["cycle", "env steps", "model step", "policy step", "evaluation return"],
                          [[fmt(r.get("cycle")), fmt(r.get("env_steps")), fmt(r.get("model_step")), fmt(r.get("policy_step")),
                            fmt(r.get("eval_return_mean"))] for r in cycles[-50:]], note="the last 50" if len(cycles) > 50 else ""))
    s.settings = d["config"]
    s.tables.append(_settings_table(s.settings))
    returns = [v for _, v in rows]
    s.summary = {"kind": "train-run", "path": str(path), "env": d["env"], "cycles": d["cycle"], "env_steps": last.get("env_steps"),
                 "last_return": returns[-1] if returns else None, "best_return": max(returns) if returns else None}
    data = path / "data.h5"
    for name in ("data.h5", "model.ckpt", "policy.ckpt"):
        if (path / name).is_file():
            sub = section(path / name, params, [data] if data.is_file() else [], on_progress)
            s.subsections.append(sub)
            s.summary[{"dataset": "dataset", "model": "model"}.get(sub.kind, "policy")] = public(sub.summary)
    return s
