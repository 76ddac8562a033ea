"""``lssm sweep``: search hyperparameters with Optuna, each trial running the stage commands."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Optional

import typer

from lssm_cli.cli.common import COUNT_MAX, handle_errors, print_json, stderr
from lssm_cli.config.loader import load_model
from lssm_cli.errors import LssmError
from lssm_cli.outputs import check_output, output_lock


@handle_errors
def sweep(
    config: Path = typer.Argument(..., help="Sweep file (YAML, TOML or JSON): the stages' arguments, the search space over --set fields, the objective (docs/scaling.md)."),
    trials: int = typer.Option(..., "--trials", "-n", min=1, max=COUNT_MAX, help="Trials to finish in total (a rerun on the same --out continues up to it)."),
    out: Path = typer.Option(..., "--out", "-o", help="Sweep folder: Optuna's journal, one folder per trial, best.json and the best configs."),
    parallel: Optional[int] = typer.Option(None, "--parallel", "-j", min=1, max=256, help="Trials run at once (default 1; with --ray: the CPUs Ray offers)."),
    ray: Optional[str] = typer.Option(None, "--ray", metavar="ADDRESS", help="Run each trial's stages as Ray tasks of one CPU: local (a new local Ray instance), auto (the running cluster) or HOST:PORT; on a cluster the sweep folder and the stages' files must be on a file system every node shares. Needs pip install 'lssm\\[ray]'."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Start afresh in an existing sweep folder (its contents are removed)."),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No line per trial."),
) -> None:
    """Search hyperparameters with Optuna: each trial samples the space's --set values, runs
    fit-model (and fit-policy) and evaluate --json in subprocesses and scores one figure of
    the evaluation; pruning on fit-model's metrics. Rerun to resume (a killed sweep loses no
    trial); best-model.yaml (and best-policy.yaml) hold the best trial's settings for --config.
    --ray runs the stages on Ray. Needs the sweep extra (pip install 'lssm\\[sweep]')."""
    from lssm_cli.run.sweep import JOURNAL, Sweep, SweepConfig, check_resumable, check_sweep_folder, summary

    settings = load_model(SweepConfig, config)
    out = out.resolve()  # the stages run in the sweep file's folder
    check_output(out, [config, *settings.inputs(config.resolve().parent)], "overwrite" if overwrite else "update",
                 what="sweep folder", directory=True, parents=True)
    with output_lock(out):
        if overwrite and out.exists():
            check_sweep_folder(out)
            shutil.rmtree(out)
        out.mkdir(parents=True, exist_ok=True)
        if not overwrite:
            check_resumable(settings, out)
        resumed = (out / JOURNAL).exists()

        def on_trial(number: int, state: str, value: float | None, error: str | None) -> None:
            if not quiet:
                stderr.print(f"trial {number}: {state}" + (f", {settings.objective} = {value:.6g}" if value is not None else "")
                             + (f": {error}" if error else ""))

        run = Sweep(settings, config.resolve().parent, out, on_trial)
        if resumed and not quiet:
            stderr.print(f"{out}: resuming the sweep ({len(run.finished())} of {trials} trials finished)")
        run.run(trials, parallel, ray=ray)
        result = summary(run)
    if json_out:
        print_json(result)
    elif not quiet:
        best = result["best"]
        stderr.print(f"{result['trials']} trials -> {out}" + (
            f"; best: trial {best['trial']}, {settings.objective} = {best['value']:.6g} ({out / 'best-model.yaml'})" if best else "; no trial completed"))
    if result["best"] is None:
        raise LssmError(f"no trial of the sweep completed; each trial's stage logs are in {out}/trial-*/")
