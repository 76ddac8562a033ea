"""``lssm evaluate``: a model on recorded data, or a policy in an environment."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from lssm_cli.cli.common import (
    COUNT_MAX,
    SEED_MAX,
    BadSample,
    console,
    handle_errors,
    on_bad_sample_option,
    set_option,
    print_json,
    progress,
    report_dropped,
    report_plots,
    stderr,
    warn,
)
from lssm_cli.errors import UsageError
from lssm_cli.outputs import check_output

# Modules that import torch are imported inside the commands, so that `lssm --help` and the
# commands that need no torch start in a fraction of a second.


class Split(str, Enum):
    """Which episodes of the data a model is evaluated on (``evaluate.split.SPLITS``)."""

    val = "val"
    train = "train"
    all = "all"


class Protocol(str, Enum):
    """How a policy is evaluated (``run.evaluation.PROTOCOLS``)."""

    auto = "auto"
    episodes = "episodes"
    fly_to_marker = "fly-to-marker"


def planner_settings(items: Optional[list[str]]) -> dict:
    """The planner's ``--set planner.FIELD=VALUE`` overrides (``control.planner.PlannerParams``)."""
    if not items:
        return {}
    from lssm_cli.config.tree import parse
    from lssm_cli.control.planner import PlannerParams  # torch: imported by the command, not by --help

    return parse(items, {"planner": PlannerParams}).get("planner", {})


def _horizons(text: str) -> list[int]:
    try:
        hs = sorted({int(h) for h in text.split(",") if h.strip()})
    except ValueError:
        raise UsageError(f"--horizons must be comma-separated integers, got {text!r}") from None
    if not hs or hs[0] < 1:
        raise UsageError("--horizons must be positive integers")
    return hs


@handle_errors
def evaluate(
    checkpoint: Path = typer.Argument(..., help="A model checkpoint (with --data), a policy checkpoint (with --env), or random / ou for a scripted baseline."),
    data: Optional[list[Path]] = typer.Option(None, "--data", "-d", help="Model: dataset(s) to evaluate on (repeatable). Drone MBAC policy with --plots: the flights the quiver plot averages over (default: the policy's training data)."),
    env: Optional[str] = typer.Option(None, "--env", help="Policy: environment (default: the one the policy was trained for)."),
    episodes: int = typer.Option(100, "--episodes", min=1, max=COUNT_MAX, help="Policy: evaluation episodes (fly-to-marker always flies its nine pairs)."),
    success_cm: float = typer.Option(5.0, "--success-cm", min=0, help="Policy: success when the final position error is within this (cm) and the orientation error within --success-deg."),
    success_deg: float = typer.Option(15.0, "--success-deg", min=0, help="Policy: the largest final orientation error of a success (degrees)."),
    filter_steps: int = typer.Option(10, "--filter-steps", "-k", min=1, help="Observations filtered before predicting open loop."),
    horizons: str = typer.Option("1,5,10", "--horizons", help="Prediction horizons, comma-separated."),
    samples: int = typer.Option(20, "--samples", min=1, max=10_000, help="Sampled rollouts per window."),
    max_windows: int = typer.Option(256, "--max-windows", min=0, help="Evaluation windows at most (0: all)."),
    seed: int = typer.Option(0, "--seed", min=0, max=SEED_MAX, help="Seed of the sampled rollouts."),
    split: Optional[Split] = typer.Option(None, "--split", help="Model: which episodes of --data: val (those the model did not train on), train or all. Default: val when --data holds the model's training data, else all.", show_default=False),
    plots: Optional[Path] = typer.Option(None, "--plots", help="Write plots (PNG) into this directory; the files written are listed on stderr (and under plots in --json)."),
    planner: Optional[str] = typer.Option(None, "--planner", help="MBAC policy: plan every action in its model, warm-started from the policy and scored by imagined rewards and the learned value: mppi (MPPI, sampled) or grad (Adam on the command sequence through the model)."),
    set_: Optional[list[str]] = set_option("with --planner: planner.horizon=5, planner.iterations=4; mppi: planner.samples=256; grad: planner.lr=0.05"),
    protocol: Protocol = typer.Option(Protocol.auto, "--protocol", help="Policy: episodes (fixed seeds), fly-to-marker (thesis 3.5.2, the drone's nine start/goal pairs), or auto (fly-to-marker on drone-sim)."),
    probe: Optional[list[str]] = typer.Option(None, "--probe", help="Model: also read this hidden quantity (a key of the episodes' infos, e.g. a velocity or a physics parameter) out of the filtered latent state: ridge R² (continuous) or logistic and decision-tree F1 (events) from z, s, [z, s] and the raw observations, fitted on training episodes, scored on held-out ones (repeatable; see docs/dataset-format.md).", show_default=False),
    on_bad_sample: BadSample = on_bad_sample_option(),
    json_out: bool = typer.Option(False, "--json", help="Print the metrics as JSON on stdout."),
) -> None:
    """Evaluate a model (filter K steps, predict open loop under the recorded actions: MSE/RMSE
    per horizon against the static baseline, calibration) or a policy (average return over
    fixed evaluation seeds, final errors, success rate)."""
    from lssm_cli.run.evaluation import evaluate as run_evaluation, is_scripted  # torch: imported by the command, not by --help

    if plots is not None:
        check_output(plots, [None if is_scripted(checkpoint) else checkpoint, *(data or [])], "update", directory=True, parents=True)
    with progress() as bar:
        tasks: dict[str, int] = {}

        def on_progress(phase: str, done: int, total: int) -> None:
            if phase not in tasks:
                tasks[phase] = bar.add_task(phase, total=total, rate="")
            bar.update(tasks[phase], completed=done)

        result = run_evaluation(
            checkpoint, data or [], env, protocol=protocol.value, episodes=episodes, success_cm=success_cm, success_deg=success_deg,
            filter_steps=filter_steps, horizons=_horizons(horizons), samples=samples, max_windows=max_windows, seed=seed,
            split=split.value if split else None, plots=plots, on_bad_sample=on_bad_sample.value, on_progress=on_progress,
            planner=planner, planner_params=planner_settings(set_), probes=probe or ())
    for warning in result.warnings:  # after the work, so that an error stays one line
        warn(warning)
    m = result.metrics
    if result.split is not None:
        report_dropped(m["dropped_episodes"])
        stderr.print(f"{result.split.describe()} (--split {result.split.name})")
    if result.plots:
        report_plots(result.plots)
    if json_out:
        print_json(m)
    elif result.protocol == "prediction":
        _print_model(m, filter_steps)
        if "probes" in m:
            _print_probes(m["probes"])
    elif result.protocol == "episodes":
        _print_episodes(m, episodes, seed)
    else:
        _print_flights(m)


def _print_model(m: dict, filter_steps: int) -> None:
    out = console()
    out.print(f"{m['checkpoint']}: {m['model_kind']} at step {m['step']}, {m['windows']} windows, filter {filter_steps} steps")
    t = Table(title="open-loop prediction error (normalised observations)", title_justify="left")
    for col in ("horizon", "model MSE", "static MSE", "model RMSE", "within 1 std", "within 2 std"):
        t.add_column(col)
    cal = m["calibration"]
    for h in m["model"]["mse"]:
        t.add_row(h, f"{m['model']['mse'][h]:.4g}", f"{m['static']['mse'][h]:.4g}", f"{m['model']['rmse'][h]:.4g}",
                  f"{cal['within_1std'][h]:.2f}", f"{cal['within_2std'][h]:.2f}")
    out.print(t)
    out.print(f"filter reconstruction MSE {m['filter']['mse']:.4g}; calibration ideal 0.68 / 0.95")


def _print_probes(p: dict) -> None:
    keys = p["keys"]
    sets = list(next(iter(keys.values()))["scores"])
    t = Table(title=f"latent probes ({p['split']}, each after {p['skip']} observations)", title_justify="left")
    for col in ("quantity", "score", *sets):
        t.add_column(col)
    for key, e in keys.items():
        t.add_row(key, e["metric"].upper() + (" (logistic)" if "tree_scores" in e else ""), *(f"{e['scores'][s]:.3f}" for s in sets))
        if "tree_scores" in e:
            t.add_row(key, "F1 (tree)", *(f"{e['tree_scores'][s]:.3f}" for s in sets))
    console().print(t)
    for key, e in keys.items():
        if "correlation" in e:
            c = e["correlation"]
            console().print(f"{key}: most correlated {c['part']}[{c['best_dim']}], r = {c['best']:.3f}")


def _print_episodes(m: dict, episodes: int, seed: int) -> None:
    line = f"{m['policy']} on {m['env']}: return {m['return_mean']:.2f} ± {m['return_std']:.2f} over {episodes} episodes (seed {seed})"
    if "final_position_error_cm" in m:
        line += f"; final position error {m['final_position_error_cm']['mean']:.1f} cm"
    if "final_orientation_error_deg" in m:
        line += f", orientation {m['final_orientation_error_deg']['mean']:.1f} deg"
    if "success" in m:
        line += f"; success {100 * m['success']['rate']:.0f}%"
    console().print(line)


def _print_flights(m: dict) -> None:
    from lssm_cli.evaluate.protocols import format_stat  # torch: imported by the command, not by --help

    t = Table(title=f"fly to marker, yaw {'enabled' if m['yaw'] else 'disabled'} ({m['flights']} flights)", title_justify="left")
    for col in ("policy", "success rate", "time [s]", "final pos. [cm]", "final yaw [deg]", "closest [cm]"):
        t.add_column(col)
    t.add_row(m["policy"], f"{100 * m['success_rate']:.0f}%", format_stat(m["time_to_success_s"]),
              format_stat(m["final_position_error_cm"]), format_stat(m["final_yaw_error_deg"]), format_stat(m["closest_approach_cm"]))
    console().print(t)
