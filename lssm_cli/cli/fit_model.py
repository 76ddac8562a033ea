"""``lssm fit-model``: fit a latent state-space model on one or more datasets."""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path
from typing import Optional

import typer

from lssm_cli.cli.common import (
    COUNT_MAX,
    SEED_MAX,
    StepRate,
    BadSample,
    field_option,
    handle_errors,
    on_bad_sample_option,
    print_config,
    print_config_option,
    print_json,
    progress,
    report_dropped,
    set_option,
    stderr,
    warn,
)
from lssm_cli.config import load_model as load_config, load_robot_config, tree
from lssm_cli.errors import UsageError
from lssm_cli.models.settings import FitConfig, fit_legacy, fit_tree
from lssm_cli.outputs import check_output, output_lock

FIELDS = FitConfig.model_fields


@handle_errors
def fit_model(
    data: list[Path] = typer.Argument(..., help="Dataset files (.h5) of one robot."),
    out: Path = typer.Option(..., "--out", "-o", help="Checkpoint to write (metrics.jsonl goes beside it)."),
    model: Optional[str] = field_option(FIELDS["model"], "--model", "-m"),
    preset: Optional[str] = field_option(FIELDS["preset"], "--preset"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="Model config file (YAML, TOML or JSON): model, preset, params, train."),
    set_: Optional[list[str]] = set_option("model.z_dim=32, model.switching=concrete, train.batch_size=64"),
    steps: Optional[int] = typer.Option(None, "--steps", "-n", min=0, max=COUNT_MAX, show_default="1000", help="Total training steps (with --resume: the total to reach)."),
    extra_steps: Optional[int] = typer.Option(None, "--extra-steps", min=1, max=COUNT_MAX, help="With --resume: train this many steps beyond the checkpoint."),
    robot: Optional[Path] = typer.Option(None, "--robot", "-r", help="Robot config file to read the datasets through (e.g. a subset of their streams: examples/robots/drone-mocap.yaml); default: the datasets' own."),
    seed: int = typer.Option(0, "--seed", min=0, max=SEED_MAX, help="Seed of initialisation, windows and noise."),
    resume: bool = typer.Option(False, "--resume", help="Continue the checkpoint at --out with its own config (none yet: start a fresh fit)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing checkpoint at --out."),
    tensorboard: Optional[Path] = typer.Option(None, "--tensorboard", help="Also log to TensorBoard in this directory."),
    on_bad_sample: BadSample = on_bad_sample_option(),
    print_config_: bool = print_config_option(),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Fit an SLDS-DVBF (or an RSSM / LSTM baseline) on the ELBO; checkpoints are atomic.

    The progress line shows the ELBO per time step (higher is better) and its parts: the
    reconstruction negative log-likelihood (recon NLL, lower is better; negative once the
    decoder's density of the normalised observations exceeds 1) and the KL terms.

    Under torchrun (torchrun --nproc_per_node=N -m lssm_cli fit-model ...) it trains with
    DistributedDataParallel, each process on its share of every batch; rank 0 alone writes
    the checkpoint, metrics.jsonl, TensorBoard and messages (docs/scaling.md)."""
    from lssm_cli.models.checkpoint import read_checkpoint  # torch: imported by the command, not by --help
    from lssm_cli.models.distributed import World
    from lssm_cli.models.train import fit, recorded_fit_config
    from lssm_cli.run.relabel import env_relabeller

    if resume and overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    if resume:
        if model or preset or config or set_ or robot:
            raise UsageError("--resume continues with the checkpoint's own config; drop --model/--preset/--config/--set/--robot")
        if (steps is None) == (extra_steps is None):
            raise UsageError("--resume needs exactly one of --steps (the total) or --extra-steps")
    elif extra_steps is not None:
        raise UsageError("--extra-steps needs --resume")
    mode = "update" if resume else "overwrite" if overwrite else "create"
    fit_config = FitConfig()
    if not resume:  # validated before reading data
        base = load_config(FitConfig, config) if config else fit_config
        given = [str(config)] * bool(config) + ["--model"] * bool(model) + ["--preset"] * bool(preset) + ["--set"] * bool(set_)
        source = " and ".join(given) or "model config"
        sets = tree.assignments(set_, fit_tree(None), legacy=fit_legacy, on_deprecated=warn)
        kind = tree.peek(sets, "kind", FIELDS["model"]) or model or base.model
        values = {"kind": model or base.model, "preset": preset or base.preset, **tree.overrides(sets, fit_tree(kind, source))}
        fit_config = base.updated(values, source)
    if print_config_:
        if resume and out.exists():
            fit_config = recorded_fit_config(read_checkpoint(out, kind="model").meta.fit_config, out)
        print_config(fit_config.tree(), json_out)
        return
    check_output(out, [*data, config, robot], mode, what="checkpoint", hint="pass --resume or --overwrite")
    for p in data:
        if not p.exists():
            raise UsageError(f"{p}: no such dataset")
    robot_config = None
    if robot is not None:
        robot_config = load_robot_config(robot)
    main = World.from_env().main  # under torchrun rank 0 alone writes and speaks
    quiet, json_out = quiet or not main, json_out and main

    with output_lock(out) if main else nullcontext():  # from the checkpoint's first read to its last write
        start = 0
        if resume and not out.exists():  # the first run of a cron job
            if not quiet:
                stderr.print(f"{out}: no checkpoint yet; starting a fresh fit")
            resume = False
        elif resume:
            start = read_checkpoint(out, kind="model").meta.step
        steps = start + extra_steps if extra_steps is not None else 1000 if steps is None else steps
        with progress(quiet) as bar:
            task = bar.add_task("fit-model", total=steps, completed=start, rate="")
            rate = StepRate()

            def on_step(step: int, m: dict[str, float]) -> None:
                per_s = rate(step)
                if step % 5 == 0 or step == steps:
                    bar.update(task, completed=step, rate=f"ELBO {m['elbo']:.3g} (recon NLL {m['recon']:.3g}, KL z {m['kl_z']:.3g}, KL s {m.get('kl_s', 0):.3g}) {per_s}")

            result = fit(data, out, fit_config, steps, seed=seed, resume=resume, tensorboard=tensorboard,
                         on_step=on_step, robot=robot_config, on_bad_sample=on_bad_sample.value,
                         make_relabeller=env_relabeller)
    if main:
        report_dropped(result.dropped_episodes)
    if json_out:
        print_json(result.as_dict())
    elif not quiet:
        val = result.val.get("elbo")
        stderr.print(
            f"{result.model}: {result.steps} steps ({result.steps_per_second:.1f} steps/s) -> {out}; "
            f"train ELBO {result.train.get('elbo', float('nan')):.3f}" + (f", val ELBO {val:.3f}" if val is not None else "")
        )
