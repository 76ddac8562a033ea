"""``lssm train``: the full learn-to-control loop (Algorithm 1) in one resumable command."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from pydantic import ValidationError

from lssm_cli.cli.common import COUNT_MAX, SEED_MAX, handle_errors, parse_values, print_json, progress, stderr
from lssm_cli.config.loader import format_validation_error
from lssm_cli.errors import ConfigError, UsageError


@handle_errors
def train(
    out: Path = typer.Option(..., "--out", "-o", help="Run folder (data.h5, model.ckpt, policy.ckpt, metrics.jsonl); rerun to resume."),
    env: str = typer.Option("panda-sim", "--env", help="Environment."),
    env_steps: Optional[int] = typer.Option(None, "--env-steps", min=1, max=COUNT_MAX, show_default="60000; a resumed run: its own", help="Environment steps in total (thesis: 60,000); a resumed run may raise its budget."),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="Loop setting KEY=VALUE, repeatable: collect_steps=200, iterations=100, eval_every=5000, buffer_capacity=60000, policy={\"horizon\": 10} (MBAC overrides), initial_policy=\"pid\", robot=\"config.yaml\", model_params={...}, model_train={...}."),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, max=SEED_MAX, show_default="0", help="Seed of every random draw (a resumed run keeps its own)."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout: the last cycle's metrics line (env_steps, model_step, policy_step, eval_return_mean), budget, seconds and files."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, per-cycle messages or summary."),
) -> None:
    """Collect with a random policy, then alternate model fitting, policy fitting and
    collection with the current policy, evaluating on fixed seeds as it goes. Rerunning on
    the same --out resumes (with its saved settings; --env-steps raises the budget)."""
    from lssm_cli.run.loop import LoopParams, run_loop  # torch: imported by the command, not by --help

    values = parse_values(set_, "--set")
    try:
        params = LoopParams(**values)
    except ValidationError as e:
        raise ConfigError(f"loop settings: {format_validation_error(e)}") from None

    if (out / "loop.json").exists() and (values or seed is not None):
        raise UsageError(f"{out}: resuming keeps the run's own settings and seed; drop --set/--seed (--env-steps may raise the budget)")

    with progress(quiet) as bar:
        task = bar.add_task("train", total=None, rate="")

        def on_event(line):
            if not quiet:
                ev = f", eval return {line['eval_return_mean']:.2f}" if "eval_return_mean" in line else ""
                bar.console.print(f"cycle {line['cycle']}: {line['env_steps']} env steps{ev}")

        def on_progress(phase: str, done: int, total: int) -> None:
            bar.update(task, description=phase, completed=done, total=total)

        summary = run_loop(env, out, params, seed=seed or 0, on_event=on_event, env_steps=env_steps, on_progress=on_progress)
    if json_out:
        print_json(summary)
    elif not quiet:
        ev = f", last evaluation: return {summary['eval_return_mean']:.2f}" if "eval_return_mean" in summary else ""
        stderr.print(f"train on {summary['env']}: {summary['env_steps']} env steps of {summary['budget']} after cycle {summary['cycle']} "
                     f"(model step {summary['model_step']}, policy step {summary['policy_step']}){ev}; {summary['seconds']:.0f} s -> {out}")
