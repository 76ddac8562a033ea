"""``lssm evaluate``: a model on recorded data, or a policy in an environment."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from lssm_cli.cli.common import (
    COUNT_MAX,
    SEED_MAX,
    BadSample,
    check_plots_dir,
    console,
    handle_errors,
    on_bad_sample_option,
    parse_values,
    print_json,
    progress,
    report_dropped,
    report_plots,
    stderr,
)
from lssm_cli.config.robot import RobotConfig
from lssm_cli.control.runtime import DRONE_POLICIES, load_policy, make_collection_policy
from lssm_cli.control.scripted import POLICIES
from lssm_cli.envs import DRONE_SIM_ID as DRONE_ID
from lssm_cli.envs import default_robot_config, make_env, resolve_env_id
from lssm_cli.errors import UsageError
from lssm_cli.outputs import check_output

# Modules that import torch are imported inside the commands, so that `lssm --help` and the
# commands that need no torch start in a fraction of a second.


def _horizons(text: str) -> list[int]:
    try:
        hs = sorted({int(h) for h in text.split(",") if h.strip()})
    except ValueError:
        raise UsageError(f"--horizons must be comma-separated integers, got {text!r}") from None
    if not hs or hs[0] < 1:
        raise UsageError("--horizons must be positive integers")
    return hs


@handle_errors
def evaluate(
    checkpoint: Path = typer.Argument(..., help="A model checkpoint (with --data), a policy checkpoint (with --env), or random / ou for a scripted baseline."),
    data: Optional[list[Path]] = typer.Option(None, "--data", "-d", help="Model: dataset(s) to evaluate on (repeatable). Drone MBAC policy with --plots: the flights the quiver plot averages over (default: the policy's training data)."),
    env: Optional[str] = typer.Option(None, "--env", help="Policy: environment (default: the one the policy was trained for)."),
    episodes: int = typer.Option(100, "--episodes", min=1, max=COUNT_MAX, help="Policy: evaluation episodes (fly-to-marker always flies its nine pairs)."),
    success_cm: float = typer.Option(5.0, "--success-cm", min=0, help="Policy: success when the final position error is within this (cm) and the orientation error within --success-deg."),
    success_deg: float = typer.Option(15.0, "--success-deg", min=0, help="Policy: the largest final orientation error of a success (degrees)."),
    filter_steps: int = typer.Option(10, "--filter-steps", "-k", min=1, help="Observations filtered before predicting open loop."),
    horizons: str = typer.Option("1,5,10", "--horizons", help="Prediction horizons, comma-separated."),
    samples: int = typer.Option(20, "--samples", min=1, max=10_000, help="Sampled rollouts per window."),
    max_windows: int = typer.Option(256, "--max-windows", min=0, help="Evaluation windows at most (0: all)."),
    seed: int = typer.Option(0, "--seed", min=0, max=SEED_MAX, help="Seed of the sampled rollouts."),
    split: Optional[str] = typer.Option(None, "--split", help="Model: which episodes of --data: val (those the model did not train on), train or all. Default: val when --data holds the model's training data, else all.", show_default=False),
    plots: Optional[Path] = typer.Option(None, "--plots", help="Write plots (PNG) into this directory; the files written are listed on stderr (and under plots in --json)."),
    planner: Optional[str] = typer.Option(None, "--planner", help="MBAC policy: plan every action in its model (mppi: MPPI warm-started from the policy, scored by imagined rewards and the learned value)."),
    planner_set: Optional[list[str]] = typer.Option(None, "--planner-set", help="Planner setting KEY=VALUE, repeatable: samples=256, horizon=5, iterations=4."),
    protocol: str = typer.Option("auto", "--protocol", help="Policy: episodes (fixed seeds), fly-to-marker (thesis 3.5.2, the drone's nine start/goal pairs), or auto (fly-to-marker on drone-sim)."),
    on_bad_sample: BadSample = on_bad_sample_option(),
    json_out: bool = typer.Option(False, "--json", help="Print the metrics as JSON on stdout."),
) -> None:
    """Evaluate a model (filter K steps, predict open loop under the recorded actions: MSE/RMSE
    per horizon against the static baseline, calibration) or a policy (average return over
    fixed evaluation seeds, final errors, success rate)."""
    from lssm_cli.models.checkpoint import read_checkpoint

    scripted = str(checkpoint) in (*POLICIES, *DRONE_POLICIES) and not checkpoint.exists()
    if plots is not None:
        check_output(plots, [None if scripted else checkpoint, *(data or [])], "update", directory=True, parents=True)
    kind = "policy" if scripted else read_checkpoint(checkpoint).meta.get("kind")
    planning = {"planner": planner, "planner_params": parse_values(planner_set, "--planner-set")}
    if (planner is None and planner_set) or (planner is not None and kind != "mbac-policy"):
        raise UsageError("--planner and --planner-set are for MBAC policies (--planner mppi)")
    if kind != "model":
        if data and kind != "mbac-policy":
            raise UsageError("--data is for models (and drone MBAC policies' quiver plots); a policy is evaluated in --env")
        if split is not None:
            raise UsageError("--split is for models evaluated on --data")
        check_plots_dir(plots)
        _evaluate_policy(checkpoint, scripted, env, episodes, seed, success_cm, success_deg, plots, json_out, protocol, data, planning)
        return
    if not data:
        raise UsageError("evaluating a model needs --data")
    if env is not None:
        raise UsageError("--env is for policies; a model is evaluated on --data")
    from lssm_cli.data.sequences import Sequences
    from lssm_cli.evaluate.model_eval import evaluate_model, prediction_examples
    from lssm_cli.evaluate.split import evaluation_split
    from lssm_cli.models.train import load_model

    hs = _horizons(horizons)
    check_plots_dir(plots)
    model, meta = load_model(checkpoint)
    every = Sequences.from_datasets(data, robot=RobotConfig.model_validate(meta["robot_config"]), on_bad_sample=on_bad_sample.value)
    chosen = evaluation_split(every, meta, split)
    seqs = chosen.data
    metrics = evaluate_model(model, seqs, filter_steps=filter_steps, horizons=hs, samples=samples, seed=seed, max_windows=max_windows)
    for warning in chosen.warnings:  # after the checks, so that an error stays one line
        stderr.print(f"warning: {warning}")
    report_dropped(every.dropped)
    stderr.print(chosen.describe())
    metrics.update(checkpoint=str(checkpoint), model_kind=meta["model"], step=meta["step"], data=[str(p) for p in data],
                   split=chosen.as_dict(), dropped_episodes=every.dropped)
    if plots is not None:
        from lssm_cli.evaluate.plots import plot_predictions

        examples = prediction_examples(model, seqs, filter_steps=filter_steps, horizon=max(hs), samples=samples, seed=seed)
        metrics["plots"] = [str(p) for p in plot_predictions(examples, plots, control_period=seqs.robot.control_period)]
        report_plots(metrics["plots"])
    if json_out:
        print_json(metrics)
        return
    out = console()
    out.print(f"{checkpoint}: {meta['model']} at step {meta['step']}, {metrics['windows']} windows, filter {filter_steps} steps")
    t = Table(title="open-loop prediction error (normalised observations)", title_justify="left")
    for col in ("horizon", "model MSE", "static MSE", "model RMSE", "within 1 std", "within 2 std"):
        t.add_column(col)
    cal = metrics["calibration"]
    for h in map(str, hs):
        t.add_row(h, f"{metrics['model']['mse'][h]:.4g}", f"{metrics['static']['mse'][h]:.4g}", f"{metrics['model']['rmse'][h]:.4g}",
                  f"{cal['within_1std'][h]:.2f}", f"{cal['within_2std'][h]:.2f}")
    out.print(t)
    out.print(f"filter reconstruction MSE {metrics['filter']['mse']:.4g}; calibration ideal 0.68 / 0.95")


def _evaluate_policy(checkpoint, scripted, env, episodes, seed, success_cm, success_deg, plots, json_out, protocol="auto", data=None,
                     planning=None) -> None:
    from lssm_cli.models.checkpoint import read_checkpoint
    from lssm_cli.run.policy_eval import evaluate_policy

    if scripted:
        if env is None:
            raise UsageError(f"evaluating the {checkpoint} policy needs --env")
        env_id = resolve_env_id(env)
        policy = make_collection_policy(str(checkpoint), default_robot_config(env_id))
    else:
        meta = read_checkpoint(checkpoint).meta
        env_id = resolve_env_id(env or meta.get("env_id") or meta.get("env") or "")
        policy = load_policy(checkpoint, deterministic=True, **(planning or {}))
    robot = getattr(policy, "robot_config", None)
    if protocol not in ("auto", "episodes", "fly-to-marker"):
        raise UsageError(f"--protocol must be auto, episodes or fly-to-marker, got {protocol!r}")
    if protocol == "fly-to-marker" or (protocol == "auto" and env_id == DRONE_ID):
        if env_id != DRONE_ID:
            raise UsageError("--protocol fly-to-marker needs --env drone-sim")
        _fly_to_marker(checkpoint, policy, env_id, robot, seed, plots, json_out, data)
        return
    if data:
        raise UsageError("--data with a policy is for the fly-to-marker quiver plot (--env drone-sim --plots DIR)")
    e = make_env(env_id, robot_config=robot)
    try:
        with progress() as bar:
            task = bar.add_task("evaluate", total=episodes, rate="")
            summary, eps = evaluate_policy(policy, e, episodes=episodes, seed=seed, success_cm=success_cm, success_deg=success_deg,
                                           on_episode=lambda done, ep: bar.update(task, completed=done))
    finally:
        e.close()
    summary.update(policy=str(checkpoint), env=env_id)
    if getattr(policy, "planner", None) is not None:
        summary["planner"] = policy.planner.params()
    if plots is not None:
        from lssm_cli.evaluate.policy_plots import plot_returns, plot_trajectories

        paths = plot_trajectories(eps, plots, robot=robot or default_robot_config(env_id))
        metrics = Path(checkpoint).parent / "metrics.jsonl"
        if not scripted and metrics.exists():
            r = plot_returns(metrics, Path(plots) / "return_vs_env_steps.png")
            paths += [r] if r else []
        summary["plots"] = [str(p) for p in paths]
        report_plots(summary["plots"])
    if json_out:
        print_json(summary)
        return
    line = f"{checkpoint} on {env_id}: return {summary['return_mean']:.2f} ± {summary['return_std']:.2f} over {episodes} episodes (seed {seed})"
    if "final_position_error_cm" in summary:
        line += f"; final position error {summary['final_position_error_cm']['mean']:.1f} cm"
    if "final_orientation_error_deg" in summary:
        line += f", orientation {summary['final_orientation_error_deg']['mean']:.1f} deg"
    if "success" in summary:
        line += f"; success {100 * summary['success']['rate']:.0f}%"
    console().print(line)


def _quiver(policy, robot, data, out: Path):
    """Figure 3.5b for an MBAC policy over ``data`` (or the datasets it was trained on, when
    they are still there); None for other policies or without flights to average over."""
    from lssm_cli.control.mbac import MBACRuntime

    if not isinstance(policy, MBACRuntime):
        return None
    if not data:
        from lssm_cli.models.checkpoint import read_checkpoint

        data = [Path(p) for p in read_checkpoint(policy.source).meta.get("datasets", []) if Path(p).exists()]
        if not data:
            return None
    from lssm_cli.data.sequences import Sequences
    from lssm_cli.evaluate.protocols import policy_quiver
    from lssm_cli.evaluate.policy_plots import plot_policy_quiver

    seqs = Sequences.from_datasets(data, robot=robot, keep_raw=True)
    return plot_policy_quiver(policy_quiver(policy.agent, robot, seqs), out)


def _fly_to_marker(checkpoint, policy, env_id, robot, seed, plots, json_out, data=None) -> None:
    from lssm_cli.evaluate.protocols import format_stat as fmt
    from lssm_cli.run.fly_to_marker import evaluate_fly_to_marker

    from lssm_cli.evaluate.protocols import PAIRS

    e = make_env(env_id, robot_config=robot)
    try:
        with progress() as bar:
            task = bar.add_task("fly to marker", total=len(PAIRS), rate="")
            summary, flights = evaluate_fly_to_marker(policy, e, seed=seed, on_flight=lambda done, f: bar.update(task, completed=done))
    finally:
        e.close()
    summary.update(policy=str(checkpoint), env=env_id)
    if plots is not None:
        from lssm_cli.evaluate.policy_plots import plot_flights

        summary["plots"] = [str(p) for p in plot_flights(flights, plots)]
        quiver = _quiver(policy, robot, data, Path(plots) / "policy_quiver.png")
        if quiver is not None:
            summary["plots"].append(str(quiver))
        report_plots(summary["plots"])
    if json_out:
        print_json(summary)
        return

    t = Table(title=f"fly to marker, yaw {'enabled' if summary['yaw'] else 'disabled'} ({summary['flights']} flights)", title_justify="left")
    for col in ("policy", "success rate", "time [s]", "final pos. [cm]", "final yaw [deg]", "closest [cm]"):
        t.add_column(col)
    t.add_row(str(checkpoint), f"{100 * summary['success_rate']:.0f}%", fmt(summary["time_to_success_s"]),
              fmt(summary["final_position_error_cm"]), fmt(summary["final_yaw_error_deg"]), fmt(summary["closest_approach_cm"]))
    console().print(t)
