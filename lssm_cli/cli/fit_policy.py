"""``lssm fit-policy``: train a controller inside a learned model (MBAC) or a model-free
SAC baseline in the environment."""

from __future__ import annotations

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
from lssm_cli.config import tree
from lssm_cli.config.loader import read_mapping
from lssm_cli.control.settings import (
    MBACFit,
    MBACParams,
    mbac_settings,
    mbac_tree,
    resolve_params,
    resolve_sac,
    sac_tree,
    section_legacy,
)
from lssm_cli.data.store import read_header
from lssm_cli.envs import resolve_env_id
from lssm_cli.errors import UsageError
from lssm_cli.outputs import check_output, output_lock


@handle_errors
def fit_policy(
    model: Optional[Path] = typer.Argument(None, help="Model checkpoint (MBAC; with --resume: refit on this model's current weights); omit for --algo sac."),
    data: Optional[list[Path]] = typer.Option(None, "--data", "-d", help="Dataset(s) whose filtered states start the imagined rollouts (MBAC)."),
    out: Path = typer.Option(..., "--out", "-o", help="Policy checkpoint to write (SAC: a directory or file)."),
    algo: str = typer.Option("mbac", "--algo", help="mbac (model-based actor-critic) or sac (stable-baselines3, model-free)."),
    preset: Optional[str] = field_option(MBACFit.model_fields["preset"], "--preset"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="Parameter file (YAML, TOML or JSON) of MBAC (or with --algo sac SAC) parameters, overriding the presets."),
    set_: Optional[list[str]] = set_option("mbac.horizon=10, mbac.gamma=0.95; with --algo sac: sac.net_arch=[256, 256], sac.her=true (hindsight relabelling, SB3's HerReplayBuffer on the env's goal view)"),
    critic: Optional[str] = field_option(MBACParams.model_fields["critic"], "--critic"),
    steps: int = typer.Option(1000, "--steps", "-n", min=0, max=COUNT_MAX, help="MBAC: total policy updates."),
    env: Optional[str] = typer.Option(None, "--env", help="SAC: environment to train in."),
    env_steps: int = typer.Option(60000, "--env-steps", min=1, max=COUNT_MAX, help="SAC: environment steps (thesis: 60,000)."),
    seed: int = typer.Option(0, "--seed", min=0, max=SEED_MAX, help="Seed."),
    resume: bool = typer.Option(False, "--resume", help="MBAC: continue the checkpoint at --out (none yet: start a fresh fit on the model given)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing checkpoint at --out."),
    on_bad_sample: BadSample = on_bad_sample_option(),
    print_config_: bool = print_config_option(),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Fit a policy: MBAC on imagined rollouts in a frozen model (Algorithm 1's inner loop),
    or SAC in the environment with the last 3 observations stacked (Table A.5; --set sac.her=true
    adds hindsight relabelling)."""
    if algo not in ("mbac", "sac"):
        raise UsageError(f"unknown --algo {algo!r}; known: mbac, sac")
    if resume and overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    mode = "update" if resume else "overwrite" if overwrite else "create"
    sets = tree.parse(set_, mbac_tree() if algo == "mbac" else sac_tree(), legacy=section_legacy(algo), on_deprecated=warn)
    if critic is not None and algo == "sac":
        raise UsageError("--critic is for MBAC (--algo mbac)")
    given = {"critic": tree.coerce(MBACParams.model_fields["critic"], critic, "--critic", what="")} if critic is not None else {}
    overrides = {**(read_mapping(config) if config else {}), **given, **sets.get(algo, {})}
    if algo == "sac":
        _fit_sac(env, env_steps, out, mode, config, seed, overrides, json_out, quiet, print_config_)
        return
    preset_name = sets.get("preset") or preset or MBACFit.model_fields["preset"].default
    if not data or (model is None and not resume):
        raise UsageError("MBAC needs a model checkpoint and --data")
    for p in [*([model] if model else []), *data]:
        if not p.exists():
            raise UsageError(f"{p}: no such file")
    if resume and (overrides or set_ or preset is not None):
        raise UsageError("--resume continues with the checkpoint's own parameters; drop --preset/--config/--set/--critic")
    if config:  # validated before loading anything
        resolve_params(preset_name, read_mapping(config), source=str(config))
    env_id = read_header(data[0]).env_id
    params = resolve_params(preset_name, overrides, source="--set/--critic", env_id=env_id)
    if print_config_:
        if resume and out.exists():  # the checkpoint's own (it records the values, not the presets' names)
            from lssm_cli.models.checkpoint import read_checkpoint  # torch: imported by the command, not by --help

            params, preset_name = MBACParams(**read_checkpoint(out, kind="mbac-policy").meta.params), None
        print_config(mbac_settings(preset_name, params, env_id), json_out)
        return
    check_output(out, [model, *data, config], mode, what="policy checkpoint", hint="pass --resume or --overwrite")
    from lssm_cli.control.mbac import fit_policy as fit  # torch: imported by the command, not by --help

    with output_lock(out):  # from the checkpoint's first read to its last write
        if resume and not out.exists():
            if model is None:
                raise UsageError(f"{out}: no policy checkpoint to resume yet; give the model checkpoint to start one")
            if not quiet:
                stderr.print(f"{out}: no policy checkpoint yet; starting a fresh fit")
            resume = False
        with progress(quiet) as bar:
            task = bar.add_task("fit-policy", total=steps, rate="")
            rate = StepRate()

            def on_step(step, m):
                per_s = rate(step)
                if step % 5 == 0 or step == steps:
                    bar.update(task, completed=step, rate=f"imagined return {m['imagined_return']:.3g} value loss {m['value_loss']:.3g} {per_s}")

            result = fit(model, data, out, steps, preset=preset_name, overrides=overrides, seed=seed, resume=resume,
                         on_step=on_step, refresh_model=resume and model is not None, on_bad_sample=on_bad_sample.value)
    report_dropped(result.dropped_episodes)
    if json_out:
        print_json(result.as_dict())
    elif not quiet:
        stderr.print(f"mbac: {result.steps} steps -> {out}; imagined return {result.metrics.get('imagined_return', float('nan')):.3f}")


def _fit_sac(env, env_steps, out, mode, config, seed, overrides, json_out, quiet, print_config_):
    if env is None:
        raise UsageError("--algo sac needs --env")
    resolve_env_id(env)
    params = resolve_sac(overrides)
    if print_config_:
        print_config({"sac": params.model_dump()}, json_out)
        return
    from lssm_cli.control.sac import require_sb3, snapshot_path, train_sac

    require_sb3()  # before creating --out
    if mode == "update":
        raise UsageError("--resume is for MBAC; --algo sac trains afresh (--overwrite replaces the checkpoint)")
    if out.is_dir() or out.suffix == "":
        check_output(out, [config], "update", directory=True)
        out.mkdir(exist_ok=True)
        out = out / "policy.ckpt"
    check_output(out, [config], mode, what="policy checkpoint", hint="pass --overwrite")
    for steps in range(params.save_every, env_steps, params.save_every) if params.save_every else ():
        check_output(snapshot_path(out, steps), [config], mode, what="policy snapshot", hint="pass --overwrite")
    with output_lock(out), progress(quiet) as bar:
        task = bar.add_task("sac", total=env_steps, rate="")

        def on_progress(step, info):
            bar.update(task, completed=step, rate=f"return {info.get('return_mean', float('nan')):.3g}")

        result = train_sac(env, env_steps, out, seed=seed, params=params.model_dump(), on_progress=on_progress)
    if json_out:
        print_json(result)
    elif not quiet:
        stderr.print(f"sac: {env_steps} env steps -> {out}")
