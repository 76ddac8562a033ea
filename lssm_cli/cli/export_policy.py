"""``lssm export``: a policy (or a model's filter) as ONNX / torch.export graphs for a robot."""

from __future__ import annotations

from pathlib import Path

import typer

from lssm_cli.cli.common import handle_errors, print_json, stderr


@handle_errors
def export(
    checkpoint: Path = typer.Argument(..., help="An MBAC policy checkpoint, or a model checkpoint (its filter alone)."),
    out: Path = typer.Option(..., "--out", "-o", help="Directory to write: the graphs, manifest.json and run_policy.py."),
    formats: str = typer.Option("onnx,pt2", "--format", help="Comma-separated: onnx (run by onnxruntime; needs the export extra) and pt2 (torch.export)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing export directory."),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
) -> None:
    """Export one control step, filter + policy with normalisation, as pure graphs with explicit state:
    init (the first observation) and step ((observation, previous action, belief) -> (mean action,
    belief)); every graph is checked against the library before it is written. Handles SLDS-DVBF
    models (forward q_meas(s), init_steps=1). DIR/run_policy.py runs it with numpy and onnxruntime
    only; --json gives dir, kind, formats, files and the checkpoint's sha256."""
    from lssm_cli.deploy.export import export_checkpoint  # torch: imported by the command, not by --help

    summary = export_checkpoint(checkpoint, out, formats, overwrite=overwrite)
    if json_out:
        print_json(summary)
    else:
        stderr.print(f"exported {checkpoint} ({summary['kind']}, {', '.join(summary['formats'])}) to {summary['dir']}: "
                     f"{', '.join(summary['files'])}; run it with python {summary['dir']}/run_policy.py {summary['dir']} --demo 100")
