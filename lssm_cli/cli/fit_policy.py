"""``lssm fit-policy``: train a controller inside a learned model (MBAC) or a model-free
SAC baseline in the environment."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from lssm_cli.cli.common import handle_errors, parse_values, print_json, progress, stderr
from lssm_cli.config.loader import read_mapping
from lssm_cli.envs import resolve_env_id
from lssm_cli.errors import UsageError


@handle_errors
def fit_policy(
    model: Optional[Path] = typer.Argument(None, help="Model checkpoint (MBAC; with --resume: refit on this model's current weights); omit for --algo sac."),
    data: Optional[list[Path]] = typer.Option(None, "--data", "-d", help="Dataset(s) whose filtered states start the imagined rollouts (MBAC)."),
    out: Path = typer.Option(..., "--out", "-o", help="Policy checkpoint to write (SAC: a directory or file)."),
    algo: str = typer.Option("mbac", "--algo", help="mbac (model-based actor-critic) or sac (stable-baselines3, model-free)."),
    preset: Optional[str] = typer.Option(None, "--preset", help="MBAC sizes: small (default; CPU demo) or thesis (Table A.4, Panda)."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="MBAC parameter file (YAML, TOML or JSON), overriding the preset."),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="Parameter override KEY=VALUE, repeatable: horizon=5, gamma=0.95."),
    critic: Optional[str] = typer.Option(None, "--critic", help="value (eq. 3.13 with the learned critic) or mc (Monte Carlo sum, the ablation)."),
    steps: int = typer.Option(1000, "--steps", "-n", min=0, help="MBAC: total policy updates."),
    env: Optional[str] = typer.Option(None, "--env", help="SAC: environment to train in."),
    env_steps: int = typer.Option(60000, "--env-steps", min=1, help="SAC: environment steps (thesis: 60,000)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed."),
    resume: bool = typer.Option(False, "--resume", help="MBAC: continue the checkpoint at --out."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing checkpoint at --out."),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Fit a policy: MBAC on imagined rollouts in a frozen model (Algorithm 1's inner loop),
    or SAC in the environment with the last 3 observations stacked (Table A.5)."""
    overrides = read_mapping(config) if config else {}
    overrides.update(parse_values(set_, "--set"))
    if critic is not None:
        if critic not in ("value", "mc"):
            raise UsageError(f"--critic must be value or mc, got {critic!r}")
        overrides["critic"] = critic
    if out.exists() and not (resume or overwrite):
        raise UsageError(f"{out}: already exists; pass --resume or --overwrite")
    if resume and overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    if algo == "sac":
        _fit_sac(env, env_steps, out, seed, overrides, json_out, quiet)
        return
    if algo != "mbac":
        raise UsageError(f"unknown --algo {algo!r}; known: mbac, sac")
    if not data or (model is None and not resume):
        raise UsageError("MBAC needs a model checkpoint and --data")
    for p in [*([model] if model else []), *data]:
        if not p.exists():
            raise UsageError(f"{p}: no such file")
    if out.is_dir() or not out.parent.is_dir():
        raise UsageError(f"{out}: not a file path in an existing directory")
    from lssm_cli.control.mbac import fit_policy as fit, resolve_params  # torch: imported by the command, not by --help

    if not resume:
        resolve_params(preset or "small", overrides)  # validate before loading anything
    elif overrides or preset:
        raise UsageError("--resume continues with the checkpoint's own parameters; drop --preset/--config/--set/--critic")
    with progress(quiet) as bar:
        task = bar.add_task("fit-policy", total=steps, rate="")
        t0 = time.perf_counter()
        first = [None]

        def on_step(step, m):
            first[0] = first[0] or step
            if step % 5 == 0 or step == steps:
                rate = (step - first[0] + 1) / max(time.perf_counter() - t0, 1e-9)
                bar.update(task, completed=step, rate=f"imagined return {m['imagined_return']:.3g} value loss {m['value_loss']:.3g} {rate:.1f} steps/s")

        result = fit(model, data, out, steps, preset=preset or "small", overrides=overrides, seed=seed, resume=resume,
                     on_step=on_step, refresh_model=resume and model is not None)
    if json_out:
        print_json(result.as_dict())
    elif not quiet:
        stderr.print(f"mbac: {result.steps} steps -> {out}; imagined return {result.metrics.get('imagined_return', float('nan')):.3f}")


def _fit_sac(env, env_steps, out, seed, overrides, json_out, quiet):
    if env is None:
        raise UsageError("--algo sac needs --env")
    resolve_env_id(env)
    try:
        from lssm_cli.control.sac import train_sac
    except ImportError:
        raise UsageError("--algo sac needs stable-baselines3: pip install 'lssm[sac]'") from None
    if out.is_dir() or out.suffix == "":
        out.mkdir(parents=True, exist_ok=True)
        out = out / "policy.ckpt"
    with progress(quiet) as bar:
        task = bar.add_task("sac", total=env_steps, rate="")

        def on_progress(step, info):
            bar.update(task, completed=step, rate=f"return {info.get('return_mean', float('nan')):.3g}")

        result = train_sac(env, env_steps, out, seed=seed, params=overrides or None, on_progress=on_progress)
    if json_out:
        print_json(result)
    elif not quiet:
        stderr.print(f"sac: {env_steps} env steps -> {out}")
