"""``lssm fit-model``: fit a latent state-space model on one or more datasets."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from lssm_cli.cli.common import handle_errors, parse_assignments, print_json, progress, stderr
from lssm_cli.config import load_robot_config
from lssm_cli.config.loader import load_model
from lssm_cli.errors import UsageError


@handle_errors
def fit_model(
    data: list[Path] = typer.Argument(..., help="Dataset files (.h5) of one robot."),
    out: Path = typer.Option(..., "--out", "-o", help="Checkpoint to write (metrics.jsonl goes beside it)."),
    model: Optional[str] = typer.Option(None, "--model", "-m", help="slds-dvbf (default), rssm or lstm."),
    preset: Optional[str] = typer.Option(None, "--preset", help="Sizes: small (default; CPU demo) or thesis (Table A.4)."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="Model config file (YAML, TOML or JSON): model, preset, params, train."),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="Override KEY=VALUE, repeatable: z_dim=32, switching=concrete, train.batch_size=64."),
    steps: Optional[int] = typer.Option(None, "--steps", "-n", min=0, help="Total training steps [default: 1000] (with --resume: the total to reach)."),
    extra_steps: Optional[int] = typer.Option(None, "--extra-steps", min=1, help="With --resume: train this many steps beyond the checkpoint."),
    robot: Optional[Path] = typer.Option(None, "--robot", "-r", help="Robot config file to read the datasets through (e.g. a subset of their streams: examples/robots/drone-mocap.yaml); default: the datasets' own."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of initialisation, windows and noise."),
    resume: bool = typer.Option(False, "--resume", help="Continue the checkpoint at --out with its own config."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing checkpoint at --out."),
    tensorboard: Optional[Path] = typer.Option(None, "--tensorboard", help="Also log to TensorBoard in this directory."),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Fit an SLDS-DVBF (or an RSSM / LSTM baseline) on the ELBO; checkpoints are atomic."""
    from lssm_cli.models.checkpoint import read_checkpoint  # torch: imported by the command, not by --help
    from lssm_cli.models.train import FitConfig, apply_overrides, fit
    from lssm_cli.run.relabel import env_relabeller

    if resume and overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    if resume:
        if model or preset or config or set_ or robot:
            raise UsageError("--resume continues with the checkpoint's own config; drop --model/--preset/--config/--set/--robot")
        ck_meta = read_checkpoint(out).meta
        if ck_meta.get("kind") != "model":
            raise UsageError(f"{out}: holds a {ck_meta.get('kind')} checkpoint, not a model to resume")
        start = int(ck_meta["step"])
        if (steps is None) == (extra_steps is None):
            raise UsageError("--resume needs exactly one of --steps (the total) or --extra-steps")
        if extra_steps is not None:
            steps = start + extra_steps
        fit_config = None
    else:
        if extra_steps is not None:
            raise UsageError("--extra-steps needs --resume")
        steps = 1000 if steps is None else steps
        if out.exists() and not overwrite:
            raise UsageError(f"{out}: already exists; pass --resume or --overwrite")
        if out.is_dir() or not out.parent.is_dir():
            raise UsageError(f"{out}: not a file path in an existing directory")
        fit_config = load_model(FitConfig, config) if config else FitConfig()
        top = {k: v for k, v in (("model", model), ("preset", preset)) if v is not None}
        fit_config = apply_overrides(fit_config, {**{k: f'"{v}"' for k, v in top.items()}, **parse_assignments(set_, "--set")})
        fit_config.resolve()  # validate before reading data
    for p in data:
        if not p.exists():
            raise UsageError(f"{p}: no such dataset")
    robot_config = None
    if robot is not None:
        robot_config = load_robot_config(robot)

    with progress(quiet) as bar:
        task = bar.add_task("fit-model", total=steps, rate="")
        t0 = [time.perf_counter(), 0]

        def on_step(step: int, m: dict[str, float]) -> None:
            t0[1] += 1
            if step % 5 == 0 or step == steps:
                rate = t0[1] / max(time.perf_counter() - t0[0], 1e-9)
                bar.update(task, completed=step, rate=f"ELBO {m['elbo']:.3g} recon {m['recon']:.3g} KL z {m['kl_z']:.3g} s {m.get('kl_s', 0):.3g} {rate:.1f} steps/s")

        if resume:
            bar.update(task, completed=int(read_checkpoint(out).meta["step"]))
        result = fit(data, out, fit_config or FitConfig(), steps, seed=seed, resume=resume, tensorboard=tensorboard,
                     on_step=on_step, robot=robot_config, make_relabeller=env_relabeller)
    if json_out:
        print_json(result.as_dict())
    elif not quiet:
        val = result.val.get("elbo")
        stderr.print(
            f"{result.model}: {result.steps} steps ({result.steps_per_second:.1f} steps/s) -> {out}; "
            f"train ELBO {result.train.get('elbo', float('nan')):.3f}" + (f", val ELBO {val:.3f}" if val is not None else "")
        )
