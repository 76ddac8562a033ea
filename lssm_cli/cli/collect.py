"""``lssm collect``: record episodes from an environment into an HDF5 dataset."""

from __future__ import annotations

import secrets
import time
from pathlib import Path
from typing import Optional

import typer

from lssm_cli.cli.common import (
    COUNT_MAX,
    SEED_MAX,
    handle_errors,
    print_config,
    print_config_option,
    print_json,
    progress,
    set_option,
    stderr,
    warn,
)
from lssm_cli.config import load_robot_config, tree
from lssm_cli.control.runtime import collection_params_model, make_collection_policy
from lssm_cli.control.scripted import policy_params
from lssm_cli.data.store import DatasetWriter
from lssm_cli.envs import ENV_ALIASES, default_robot_config, make_env, resolve_env_id
from lssm_cli.errors import UsageError
from lssm_cli.outputs import check_output
from lssm_cli.run.collect import CollectSpec, collect as collect_episodes


@handle_errors
def collect(
    out: Path = typer.Option(..., "--out", "-o", help="Dataset file to write (HDF5)."),
    env: str = typer.Option(
        "panda-sim", "--env", help=f"Environment: {', '.join(ENV_ALIASES)} or a registered lssm/ id."
    ),
    episodes: int = typer.Option(10, "--episodes", "-n", min=1, max=COUNT_MAX, help="Number of episodes to collect."),
    policy: str = typer.Option("random", "--policy", help="Collection policy: random (uniform in the limits), ou (Ornstein-Uhlenbeck), reach (panda-sim: P control to the goal's IK joints, from the env's privileged reset info), pid or pid-goal (drone-sim) or a policy checkpoint (MBAC or SAC)."),
    set_: Optional[list[str]] = set_option("policy.damping=0.05, policy.std=0.2 (ou); policy.gain=1.0, policy.fraction=0.5 (reach); policy.land_prob=0.2, policy.ceiling_prob=0.1 (pid); policy.deterministic=true (checkpoints)"),
    policy_param: Optional[list[str]] = typer.Option(
        None, "--policy-param", "-p", help="Deprecated: -p KEY=VALUE is --set policy.KEY=VALUE."
    ),
    seed: Optional[int] = typer.Option(
        None, "--seed", min=0, max=SEED_MAX, help="Base seed (0 to 2**63-1); episode i is seeded from (seed, i). Drawn at random and recorded when omitted."
    ),
    workers: int = typer.Option(1, "--workers", "-w", min=1, max=256, help="Environment processes; the data does not depend on it."),
    ray: Optional[str] = typer.Option(None, "--ray", metavar="ADDRESS", help="Run the episodes as Ray actors: local (a new local Ray instance), auto (the running cluster) or HOST:PORT; --workers caps the actors (default: Ray's CPUs). Same data as without. Needs pip install 'lssm\\[ray]'."),
    append: bool = typer.Option(False, "--append", help="Add episodes to an existing dataset (robot config and env must match)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset (the old one stays until the first episode is committed)."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="Robot config file (YAML, TOML or JSON); defaults to the env's own."),
    print_config_: bool = print_config_option(),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Collect episodes from an environment into a crash-safe HDF5 dataset."""
    legacy = []
    for item in policy_param or []:
        key, value = tree.split(item, "--policy-param", form="KEY=VALUE")
        legacy.append(f"policy.{key}={value}")
        warn(f"-p {item} is deprecated; use {tree.spelling('policy.' + key, value)}")
    params_model = collection_params_model(policy)
    params = tree.parse([*legacy, *(set_ or [])], {"policy": params_model}).get("policy", {})
    if print_config_:
        print_config({"policy": policy_params(policy, params_model, params).model_dump()}, json_out)
        return
    if append and overwrite:
        raise UsageError("--append and --overwrite exclude each other")
    mode = "append" if append else "overwrite" if overwrite else "create"
    policy_file = Path(policy) if Path(policy).is_file() else None
    check_output(out, [config, policy_file], "update" if append else mode, what="dataset", hint="pass --append or --overwrite")
    env_id = resolve_env_id(env)
    robot = load_robot_config(config) if config is not None else default_robot_config(env_id)
    pol = make_collection_policy(policy, robot, params)
    make_env(env_id, robot_config=robot).close()  # validates the config against the env
    base_seed = seed if seed is not None else secrets.randbits(31)
    spec = CollectSpec(env=env_id, robot_config=robot, policy=policy, policy_params=params, seed=base_seed)
    with DatasetWriter(
        out, robot_config=robot, env_id=env_id, policy=getattr(pol, 'name', policy), policy_params=pol.params(), seed=base_seed, mode=mode
    ) as writer, progress(quiet) as bar:
        task = bar.add_task("collect", total=episodes, rate="")
        steps = [0]
        t0 = time.perf_counter()

        def on_episode(i, ep):
            steps[0] += ep.num_steps
            rate = steps[0] / max(time.perf_counter() - t0, 1e-9)
            bar.update(task, advance=1, rate=f"{rate:,.0f} steps/s")

        result = collect_episodes(writer, spec, episodes, workers=workers, on_episode=on_episode, ray=ray)
    if json_out:
        print_json(result.as_dict())
    elif not quiet:
        stderr.print(
            f"wrote {result.episodes} episodes ({result.steps} steps, {result.steps_per_second:,.0f} steps/s) "
            f"to {out}; it holds {result.total_episodes} episodes; seed {base_seed}"
        )
