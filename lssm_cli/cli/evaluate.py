"""``lssm evaluate``: evaluate a trained model checkpoint on recorded data."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from lssm_cli.cli.common import handle_errors, print_json, stderr
from lssm_cli.errors import UsageError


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
    checkpoint: Path = typer.Argument(..., help="A model checkpoint written by lssm fit-model."),
    data: list[Path] = typer.Option(..., "--data", "-d", help="Dataset(s) to evaluate on (repeatable)."),
    filter_steps: int = typer.Option(10, "--filter-steps", "-k", min=1, help="Observations filtered before predicting open loop."),
    horizons: str = typer.Option("1,5,10", "--horizons", help="Prediction horizons, comma-separated."),
    samples: int = typer.Option(20, "--samples", min=1, help="Sampled rollouts per window."),
    max_windows: int = typer.Option(256, "--max-windows", min=0, help="Evaluation windows at most (0: all)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the sampled rollouts."),
    plots: Optional[Path] = typer.Option(None, "--plots", help="Write prediction plots (PNG) into this directory."),
    json_out: bool = typer.Option(False, "--json", help="Print the metrics as JSON on stdout."),
) -> None:
    """Filter K steps, predict open loop under the recorded actions, and report MSE/RMSE per
    horizon (model and static baseline, overall and per stream) and calibration."""
    from lssm_cli.data.sequences import Sequences
    from lssm_cli.evaluate.model_eval import evaluate_model, prediction_examples
    from lssm_cli.models.train import load_model

    hs = _horizons(horizons)
    model, meta = load_model(checkpoint)
    seqs = Sequences.from_datasets(data)
    from lssm_cli.config.robot import RobotConfig

    if RobotConfig.model_validate(meta["robot_config"]) != seqs.robot:
        raise UsageError(f"{data[0]}: recorded with another robot config than {checkpoint} was trained on")
    metrics = evaluate_model(model, seqs, filter_steps=filter_steps, horizons=hs, samples=samples, seed=seed, max_windows=max_windows)
    metrics.update(checkpoint=str(checkpoint), model_kind=meta["model"], step=meta["step"], data=[str(p) for p in data])
    if plots is not None:
        from lssm_cli.evaluate.plots import plot_predictions

        plots.mkdir(parents=True, exist_ok=True)
        examples = prediction_examples(model, seqs, filter_steps=filter_steps, horizon=max(hs), samples=samples, seed=seed)
        metrics["plots"] = [str(p) for p in plot_predictions(examples, plots, control_period=seqs.robot.control_period)]
    if json_out:
        print_json(metrics)
        return
    out = Console()
    out.print(f"{checkpoint}: {meta['model']} at step {meta['step']}, {metrics['windows']} windows, filter {filter_steps} steps")
    t = Table(title="open-loop prediction error (normalised observations)", title_justify="left")
    for col in ("horizon", "model MSE", "static MSE", "model RMSE", "within 1 std", "within 2 std"):
        t.add_column(col)
    cal = metrics["calibration"]
    for h in map(str, hs):
        t.add_row(h, f"{metrics['model']['mse'][h]:.4g}", f"{metrics['static']['mse'][h]:.4g}", f"{metrics['model']['rmse'][h]:.4g}",
                  f"{cal['within_1std'][h]:.2f}", f"{cal['within_2std'][h]:.2f}")
    out.print(t)
    out.print(f"filter reconstruction MSE {metrics['filter']['mse']:.4g}; calibration ideal 0.68 / 0.95")
    if plots is not None:
        stderr.print(f"wrote {len(metrics['plots'])} plots to {plots}")
