"""``lssm train``: the full learn-to-control loop (Algorithm 1) in one resumable command."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from pydantic import ValidationError

from lssm_cli.cli.common import handle_errors, parse_values, print_json, stderr
from lssm_cli.config.loader import format_validation_error
from lssm_cli.errors import ConfigError, UsageError


@handle_errors
def train(
    out: Path = typer.Option(..., "--out", "-o", help="Run folder (data.h5, model.ckpt, policy.ckpt, metrics.jsonl); rerun to resume."),
    env: str = typer.Option("panda-sim", "--env", help="Environment."),
    env_steps: Optional[int] = typer.Option(None, "--env-steps", min=1, help="Environment steps in total (thesis: 60,000)."),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="Loop setting KEY=VALUE, repeatable: collect_steps=200, iterations=100, eval_every=5000, buffer_capacity=60000, policy={\"horizon\": 10} (MBAC overrides), initial_policy=\"pid\", robot=\"config.yaml\", model_params={...}, model_train={...}."),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, help="Seed [default: 0]."),
    json_out: bool = typer.Option(False, "--json", help="Print the last metrics line as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No per-cycle messages."),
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

    def on_event(line):
        if not quiet:
            ev = f", eval return {line['eval_return_mean']:.2f}" if "eval_return_mean" in line else ""
            stderr.print(f"cycle {line['cycle']}: {line['env_steps']} env steps{ev}")

    last = run_loop(env, out, params, seed=seed or 0, on_event=on_event, env_steps=env_steps)
    if json_out:
        print_json(last)
