"""``lssm info``: describe a dataset or a checkpoint (model or policy)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from lssm_cli.cli.common import console, handle_errors, print_json
from lssm_cli.config.tree import flatten
from lssm_cli.explore.run import describe_run as describe_explore_run, is_run_file


def _fmt(values) -> str:
    if values is None:
        return "-"
    if isinstance(values, (int, float)):
        return f"{values:.4g}"
    return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"


@handle_errors
def info(
    path: Path = typer.Argument(..., help="An lssm dataset (.h5), checkpoint (.ckpt), exploration run (.h5) or train run folder."),
    json_out: bool = typer.Option(False, "--json", help="Print the description as JSON on stdout."),
) -> None:
    """Describe a dataset (episodes, steps, streams with shapes and ranges, robot, policy,
    seeds), a checkpoint (model, hyperparameters, training progress, data), an exploration
    run or a train run folder (progress and resolved settings)."""
    from lssm_cli.models.describe import describe  # torch: imported by the command, not by --help

    if path.is_dir() and (path / "loop.json").is_file():
        from lssm_cli.run.loop import describe_run  # torch: imported by the command, not by --help

        d = describe_run(path)
    else:
        d = describe_explore_run(path) if is_run_file(path) else describe(path)
    if json_out:
        print_json(d)
        return
    out = console()
    if d["kind"] in ("train-run", "explore-run"):
        _print_run(out, d)
        return
    if d["kind"] != "dataset":
        _print_checkpoint(out, d)
        return
    out.print(f"[bold]{d['file']}[/bold]: lssm dataset v{d['format_version']}, created {d['created_at']} by lssm {d['lssm_version']}")
    out.print(f"env {d['env_id']}, robot {d['robot']}, control period {d['control_period_s']} s")
    ret = d["return"]
    length = d["episode_length"]
    out.print(
        f"{d['episodes']} episodes, {d['steps']} steps"
        + (f" (length {length['min']:.0f}-{length['max']:.0f}, {d['episodes_terminated']} terminated early)" if length else "")
        + (f"; return mean {ret['mean']:.2f} ± {ret['std']:.2f}" if ret else "")
    )
    runs = Table(title="collection runs", title_justify="left")
    for col in ("first episode", "episodes", "policy", "params", "seed", "started"):
        runs.add_column(col)
    for c in d["collections"]:
        runs.add_row(str(c.get("first_episode")), str(c.get("episodes")), c["policy"], str(c["params"] or "-"), str(c["seed"]), c["started_at"])
    out.print(runs)
    streams = Table(title="sensor streams", title_justify="left")
    for col in ("stream", "raw shape", "period s", "unit", "transform"):
        streams.add_column(col)
    for s in d["streams"]:
        name = s["name"] + (" (goal)" if s["goal"] else "")
        streams.add_row(name, str(tuple(s["shape"])), f"{s['period_s']:g}", s["unit"] or "-", s["transform"] or "-")
    out.print(streams)
    ranges = Table(title="features against their normalisation ranges", title_justify="left")
    for col in ("stream", "dim", "range", "observed min", "observed max", "clipped"):
        ranges.add_column(col)
    for s in d["streams"]:
        for f in s["features"]:
            ranges.add_row(s["name"], f["label"], _fmt(f["range"]), _fmt(f["observed_min"]), _fmt(f["observed_max"]), f"{100 * f['outside_range']:.1f}%")
    out.print(ranges)
    actions = Table(title="actions", title_justify="left")
    for col in ("action", "unit", "limits", "observed min", "observed max"):
        actions.add_column(col)
    for a in d["actions"]:
        actions.add_row(a["name"], a["unit"], _fmt(a["limits"]), _fmt(a["observed_min"]), _fmt(a["observed_max"]))
    out.print(actions)


def _print_run(out: Console, d: dict) -> None:
    if d["kind"] == "train-run":
        last = d.get("last") or {}
        ev = f", last evaluation return {last['eval_return_mean']:.2f}" if "eval_return_mean" in last else ""
        out.print(f"[bold]{d['dir']}[/bold]: lssm train run on {d['env']}, seed {d['seed']}, cycle {d['cycle']}"
                  + (f", {last['env_steps']} env steps" if "env_steps" in last else "") + ev)
    else:
        out.print(f"[bold]{d['file']}[/bold]: lssm exploration run v{d['format_version']} on {d['env']}, "
                  f"{d['completed_steps']} steps{'' if d['complete'] else ' (incomplete)'}, created {d['created_at']} by lssm {d['lssm_version']}")
    _print_settings(out, d["config"])


def _print_settings(out: Console, settings: dict, title: str = "settings (--set names)") -> None:
    t = Table(title=title, title_justify="left")
    t.add_column("name")
    t.add_column("value")
    for k, v in flatten(settings).items():
        t.add_row(k, str(v))
    out.print(t)


def _print_checkpoint(out: Console, d: dict) -> None:
    if d["kind"] != "model":
        _print_policy(out, d)
        return
    out.print(f"[bold]{d['file']}[/bold]: lssm {d['kind']} checkpoint v{d['format_version']}, saved {d['saved_at']} by lssm {d['lssm_version']} (torch {d['torch_version']})")
    out.print(f"model {d['model']}, step {d['step']}, robot {d['robot']}, state dim {d['dims']['state']}, seed {d['seed']}")
    out.print(f"data: {', '.join(d['datasets'])} ({d['train_episodes']} train / {d['val_episodes']} validation episodes)")
    if d.get("val"):
        out.print("validation: " + ", ".join(f"{k} {v:.4g}" for k, v in d["val"].items()))
    _print_settings(out, {"model": d["params"], "train": d["train"]}, "hyperparameters (--set names)")


def _print_policy(out: Console, d: dict) -> None:
    out.print(f"[bold]{d['file']}[/bold]: lssm {d['kind']} checkpoint v{d['format_version']}, saved {d['saved_at']} by lssm {d['lssm_version']}")
    if d["kind"] == "mbac-policy":
        out.print(f"MBAC policy, step {d['step']}, env {d['env_id']}, robot {d['robot']}, seed {d['seed']}")
        out.print(f"model {d['model_kind']} from {d['model_checkpoint']} (step {d['model_step']}); data: {', '.join(d['datasets'] or [])}")
        if d.get("metrics"):
            out.print("last update: " + ", ".join(f"{k} {v:.4g}" for k, v in d["metrics"].items()))
        settings = {"mbac": d["params"] or {}}
    else:
        ret = d.get("return_mean_last100")
        out.print(f"SAC policy, {d['env_steps']} env steps ({d['episodes']} episodes), env {d['env_id']}, robot {d['robot']}, seed {d['seed']}"
                  + (f"; mean return of the last 100 training episodes {ret:.2f}" if ret is not None else ""))
        settings = {"sac": d["hyperparameters"] or {}}
    _print_settings(out, settings, "hyperparameters (--set names)")
