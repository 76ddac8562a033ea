"""``lssm explore``: empowerment-gain exploration of a grid world against novelty, surprise
and information gain (thesis chapter 4)."""

from __future__ import annotations

import secrets
from pathlib import Path
from typing import Optional

import typer

from lssm_cli.cli.common import (
    field_option,
    handle_errors,
    print_config,
    print_config_option,
    print_json,
    progress,
    set_option,
    stderr,
)
from lssm_cli.config import tree
from lssm_cli.errors import UsageError
from lssm_cli.explore.grid import load_grid
from lssm_cli.outputs import check_output, output_lock
from lssm_cli.explore.plots import plot_run
from lssm_cli.explore.run import (
    ExploreConfig,
    read_config,
    run_to_file,
    start_or_resume,
    summarise,
)


F = ExploreConfig.model_fields


@handle_errors
def explore(
    env: Path = typer.Option(..., "--env", help="Grid layout file (format: examples/grids/README.md)."),
    criterion: Optional[str] = field_option(F["criterion"], "--criterion"),
    horizon: Optional[int] = field_option(F["horizon"], "--horizon", "-T"),
    steps: Optional[int] = field_option(F["steps"], "--steps", "-n"),
    seed: Optional[int] = field_option(F["seed"], "--seed", show_default=False, note="Drawn at random and recorded when omitted (resume: the file's)."),
    out: Path = typer.Option(..., "--out", "-o", help="Run file to write (HDF5)."),
    plots: Optional[Path] = typer.Option(None, "--plots", help="Directory for visitation heatmaps and action counts (PNG)."),
    samples: Optional[int] = field_option(F["samples"], "--samples"),
    sequences: bool = field_option(F["sequences"], "--sequences"),
    warm_start: bool = field_option(F["warm_start"], "--warm-start"),
    set_: Optional[list[str]] = set_option("explorer.samples=5, explorer.alpha=0.5, explorer.ba_tol=1e-8"),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing run file."),
    resume: bool = typer.Option(
        False, "--resume", help="Continue the interrupted (or shorter) run in --out up to --steps; starts afresh when it is missing."
    ),
    checkpoint_every: float = typer.Option(
        300.0, "--checkpoint-every", min=1.0, help="Seconds between checkpoints written to --out during the run."
    ),
    print_config_: bool = print_config_option(),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar or messages."),
) -> None:
    """Explore a grid world with one intrinsic motivation and record what it visits.

    Lava layouts also run the information-gain explorer with the same seed and steps, for
    the lava-visit ratio of thesis figure 4.2f.
    """
    options = dict(criterion=criterion, horizon=horizon, steps=steps, seed=seed, samples=samples,
                   sequences=sequences or None, warm_start=warm_start or None)
    values = {k: v for k, v in options.items() if v is not None}
    values.update(tree.parse(set_, {"explorer": ExploreConfig}).get("explorer", {}))
    checked = ExploreConfig.of(**values)  # before any output
    if print_config_:
        shown = checked.model_dump()
        if resume and out.exists():  # the run's own settings, checked as a resume checks them
            config = ExploreConfig.of(**{"seed": read_config(out).seed, **values})
            shown = start_or_resume(load_grid(env), config, out, resume, layout_path=str(env)).config.model_dump()
        elif "seed" not in values:
            shown["seed"] = None  # drawn when the run starts
        print_config({"explorer": shown}, json_out)
        return
    world = load_grid(env)
    if overwrite and resume:
        raise UsageError("--overwrite and --resume exclude each other")
    mode = "update" if resume else "overwrite" if overwrite else "create"
    check_output(out, [env], mode, what="run", hint="pass --overwrite or --resume")
    if plots is not None:
        check_output(plots, [env, out], "update", directory=True, parents=True)
    with output_lock(out):
        stored = read_config(out) if resume and out.exists() else None
        if resume and stored is None and not quiet:
            stderr.print(f"{out}: no run to resume yet; starting a fresh one")
        if "seed" not in values:
            values["seed"] = stored.seed if stored is not None else secrets.randbits(31)
        config = ExploreConfig.of(**values)
        run = start_or_resume(world, config, out, resume, layout_path=str(env))
        with progress(quiet) as bar:
            task = bar.add_task("explore", total=run.config.steps, completed=run.t, rate="")
            ref_task = None

            def on_progress(done: int, total: int, rate: float) -> None:
                bar.update(task, completed=done, rate=f"{rate:,.0f} steps/s")

            def on_reference(done: int, total: int, rate: float) -> None:
                nonlocal ref_task
                if ref_task is None:
                    ref_task = bar.add_task("ig reference", total=total, rate="")
                bar.update(ref_task, completed=done, rate=f"{rate:,.0f} steps/s")

            run_to_file(run, out, on_progress=on_progress, on_reference_progress=on_reference, checkpoint_every=checkpoint_every)

    summary = summarise(run, out)
    summary["plots"] = []
    if plots is not None:
        label = _label(run.config)
        lava = summary["lava"]
        paths = plot_run(
            world, run.visit_counts(), run.action_counts(), plots, label, prefix=f"{out.stem}-",
            reference_ig=run.reference_ig_visits if world.has_lava and run.config.criterion != "ig" else None,
            ratio_vs_ig=lava["ratio_vs_ig"] if lava else None,
        )
        summary["plots"] = [str(p) for p in paths]
    if json_out:
        print_json(summary)
        return
    typer.echo(_render_visits(world, run.visit_counts()))
    if not quiet:
        msg = (
            f"{_label(run.config)} on {world.name}: {run.t} steps ({summary['steps_per_s']:,.0f} steps/s), "
            f"seed {run.config.seed}, written to {out}"
        )
        if summary["lava"] and summary["lava"]["ratio_vs_ig"] is not None:
            msg += f"; lava visits relative to IG: {summary['lava']['ratio_vs_ig']:.3f}"
        stderr.print(msg)


def _label(cfg: ExploreConfig) -> str:
    if cfg.criterion == "eg":
        return f"EG{' (sequences)' if cfg.sequences else ''}, T = {cfg.horizon}{' (warm start)' if cfg.warm_start else ''}"
    return {"ig": "IG", "novelty": "Novelty", "surprise": "Surprise"}[cfg.criterion]


def _render_visits(world, visits) -> str:
    """The visit counts drawn on the map (walls as #)."""
    width = max(len(str(int(v))) for v in visits)
    lines = []
    for y in range(world.height):
        cells = []
        for x in range(world.width):
            s = world.index[y, x]
            cells.append("#".rjust(width) if s < 0 else str(int(visits[s])).rjust(width))
        lines.append(" ".join(cells))
    return "\n".join(lines)
