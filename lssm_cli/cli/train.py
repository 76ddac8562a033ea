"""``lssm train``: the full learn-to-control loop (Algorithm 1) in one resumable command."""

from __future__ import annotations

from pathlib import Path
from typing import Optional


import typer

from lssm_cli.cli.common import (
    COUNT_MAX,
    SEED_MAX,
    field_option,
    handle_errors,
    print_config,
    print_config_option,
    print_json,
    progress,
    set_option,
    stderr,
    warn,
)
from lssm_cli.config import tree
from lssm_cli.envs import resolve_env_id
from lssm_cli.errors import UsageError
from lssm_cli.run.settings import LoopParams, loop_legacy, loop_tree, read_loop_state


@handle_errors
def train(
    out: Path = typer.Option(..., "--out", "-o", help="Run folder (data.h5, model.ckpt, policy.ckpt, metrics.jsonl); rerun to resume."),
    env: str = typer.Option("panda-sim", "--env", help="Environment."),
    env_steps: Optional[int] = field_option(LoopParams.model_fields["env_steps"], "--env-steps", max=COUNT_MAX, note="A resumed run keeps its own unless given (it may raise its budget)."),
    set_: Optional[list[str]] = set_option("loop.collect_steps=200, loop.iterations=100, loop.initial_policy=pid, loop.robot=config.yaml, mbac.horizon=10, model.z_dim=16, train.relabel_goals=0.5"),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, max=SEED_MAX, show_default="0", help="Seed of every random draw (a resumed run keeps its own)."),
    ray: Optional[str] = typer.Option(None, "--ray", metavar="ADDRESS", help="Collect as Ray actors on one Ray instance: local (a new local one), auto (the running cluster) or HOST:PORT. Same data as without; not saved with the run (give it again when resuming). Needs pip install 'lssm\\[ray]'."),
    print_config_: bool = print_config_option(),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout: the last cycle's metrics line (env_steps, model_step, policy_step, eval_return_mean), budget, seconds and files."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, per-cycle messages or summary."),
) -> None:
    """Collect with a random policy, then alternate model fitting, policy fitting and
    collection with the current policy, evaluating on fixed seeds as it goes. Rerunning on
    the same --out resumes (with its saved settings; --env-steps raises the budget)."""
    sets = tree.assignments(set_, loop_tree(None), legacy=loop_legacy, on_deprecated=warn)
    kind = tree.peek(sets, "loop.model", LoopParams.model_fields["model"]) or LoopParams().model
    values = tree.overrides(sets, loop_tree(kind))
    params = LoopParams().updated(values)
    if "env_steps" in values.get("loop", {}):
        env_steps = None  # --set is applied last
    state = out / "loop.json"
    if state.exists() and (sets or seed is not None):
        raise UsageError(f"{out}: resuming keeps the run's own settings and seed; drop --set/--seed (--env-steps may raise the budget)")
    if print_config_:
        env_id = resolve_env_id(env)
        if state.exists():
            params = read_loop_state(state)[1]
        if env_steps is not None:
            params = params.model_copy(update={"env_steps": env_steps})
        print_config(params.tree(env_id), json_out)
        return
    from lssm_cli.run.loop import run_loop  # torch: imported by the command, not by --help

    with progress(quiet) as bar:
        task = bar.add_task("train", total=None, rate="")

        def on_event(line):
            if not quiet:
                ev = f", eval return {line['eval_return_mean']:.2f}" if "eval_return_mean" in line else ""
                bar.console.print(f"cycle {line['cycle']}: {line['env_steps']} env steps{ev}")

        def on_progress(phase: str, done: int, total: int) -> None:
            bar.update(task, description=phase, completed=done, total=total)

        summary = run_loop(env, out, params, seed=seed or 0, on_event=on_event, env_steps=env_steps, on_progress=on_progress, ray=ray)
    if json_out:
        print_json(summary)
    elif not quiet:
        ev = f", last evaluation: return {summary['eval_return_mean']:.2f}" if "eval_return_mean" in summary else ""
        stderr.print(f"train on {summary['env']}: {summary['env_steps']} env steps of {summary['budget']} after cycle {summary['cycle']} "
                     f"(model step {summary['model_step']}, policy step {summary['policy_step']}){ev}; {summary['seconds']:.0f} s -> {out}")
