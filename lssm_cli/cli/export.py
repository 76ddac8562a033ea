"""``lssm export-minari``: write a dataset in Minari's format."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from lssm_cli.cli.common import handle_errors, print_json, stderr
from lssm_cli.data.minari_export import export_minari as export, exported_summary


@handle_errors
def export_minari(
    dataset: Path = typer.Argument(..., help="The lssm dataset (.h5) to export."),
    out_dir: Path = typer.Argument(..., help="Directory to write (main_data.hdf5 and metadata.json)."),
    dataset_id: Optional[str] = typer.Option(None, "--id", help="Minari dataset id (namespace/name-vN); derived from the file name by default."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing non-empty directory."),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
) -> None:
    """Export a dataset to a directory that minari.MinariDataset(DIR) loads (needs the minari extra);
    --json gives the directory, the dataset id, episodes and steps."""
    summary = exported_summary(export(dataset, out_dir, dataset_id=dataset_id, overwrite=overwrite))
    if json_out:
        print_json(summary)
    else:
        stderr.print(f"exported {dataset} to {summary['dir']}: {summary['id']}, {summary['episodes']} episodes, {summary['steps']} steps")
