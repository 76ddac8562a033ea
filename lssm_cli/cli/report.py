"""``lssm report``: one self-contained HTML page of datasets, checkpoints, exploration runs
and train run folders, side by side where several of a kind are given."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from lssm_cli.cli.common import (
    field_option,
    handle_errors,
    print_config,
    print_config_option,
    print_json,
    set_option,
    stderr,
)
from lssm_cli.config import tree
from lssm_cli.errors import UsageError
from lssm_cli.outputs import check_output, output_lock
from lssm_cli.report.settings import ReportParams, report_tree

F = ReportParams.model_fields


@handle_errors
def report(
    paths: Optional[list[Path]] = typer.Argument(None, help="Datasets (.h5), model or policy checkpoints (.ckpt), exploration runs (.h5), train run folders; several of a kind are compared."),
    out: Path = typer.Option(..., "--out", "-o", help="The HTML file to write (self-contained: figures embedded, no network needed)."),
    data: Optional[list[Path]] = typer.Option(None, "--data", "-d", help="Dataset(s) to evaluate models on (repeatable; default: the datasets among PATHS, else those each model was trained on)."),
    episodes: Optional[int] = field_option(F["episodes"], "--episodes"),
    set_: Optional[list[str]] = set_option("report.episodes=5, report.horizons=[1, 5, 10], report.max_windows=64, report.evaluate=false, report.figures=png"),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
    print_config_: bool = print_config_option(),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary of what went in (kinds, key metrics, the best of each comparison) on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No messages on stderr."),
) -> None:
    """Write one HTML page about the inputs: a dataset summary, a model's training curves,
    k-step error and calibration, a policy's returns, evaluation and trajectories, an
    exploration run's heatmaps, a train run's progress, and the settings and versions of
    each. Evaluations run with small budgets (report.* settings). Reads only; writes only --out."""
    values = tree.parse(set_, report_tree()).get("report", {})
    if episodes is not None and "episodes" not in values:
        values["episodes"] = episodes
    params = ReportParams(**values)
    if print_config_:
        print_config({"report": params.model_dump()}, json_out)
        return
    if not paths:
        raise UsageError("give at least one PATH (a dataset, checkpoint, explore run or train run folder)")
    check_output(out, [*paths, *(data or [])], "overwrite" if overwrite else "create", what="report")
    from lssm_cli.report.build import build_report, write_report  # torch: imported by the command, not by --help

    def say(message: str) -> None:
        if not quiet:
            stderr.print(message)

    with output_lock(out):
        rep = build_report(paths, params, data or [], on_progress=say)
        write_report(rep, out)
    summary = rep.summary()
    if not quiet:
        for note in summary["notes"]:
            stderr.print(f"note: {note}")
        best = [c for c in summary["comparisons"] if c.get("best")]
        for c in best:
            stderr.print(f"best of the {c['kind']} by {c['metric']} ({c['better']} is better): {c['best']}")
        stderr.print(f"wrote {out}: {len(summary['inputs'])} input(s), {summary['figures']} figures, {summary['tables']} tables")
    if json_out:
        print_json({"out": str(out), **summary})
