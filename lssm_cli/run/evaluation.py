"""``lssm evaluate``'s work: a model on recorded data, or a policy in an environment.

``evaluate(target, ...)`` decides by what ``target`` is (its checkpoint, read once): a model
is scored on datasets (open-loop prediction, ``evaluate.model_eval``); a learned policy, or a
scripted baseline named instead of a file, acts in an env on fixed evaluation seeds
(``policy_eval``) or flies thesis 3.5.2's fly-to-marker pairs (``fly_to_marker``, by default
on drone-sim). It draws the plots asked for and returns an ``EvaluationResult``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from lssm_cli.control.mbac import MBACRuntime
from lssm_cli.control.runtime import DRONE_POLICIES, load_policy, make_collection_policy
from lssm_cli.control.scripted import POLICIES
from lssm_cli.data.sequences import Sequences
from lssm_cli.envs import DRONE_SIM_ID, default_robot_config, make_env, resolve_env_id
from lssm_cli.errors import UsageError
from lssm_cli.evaluate.model_eval import evaluate_model, prediction_examples
from lssm_cli.evaluate.plots import plot_predictions
from lssm_cli.evaluate.policy_plots import plot_flights, plot_policy_quiver, plot_returns, plot_trajectories
from lssm_cli.evaluate.probe_plots import plot_probe_correlations
from lssm_cli.evaluate.probes import probe_model
from lssm_cli.evaluate.protocols import PAIRS, policy_quiver
from lssm_cli.evaluate.split import EvaluationSplit, evaluation_split
from lssm_cli.models.checkpoint import Checkpoint, read_checkpoint
from lssm_cli.models.train import load_model
from lssm_cli.run.fly_to_marker import evaluate_fly_to_marker
from lssm_cli.run.policy_eval import evaluate_policy

PROTOCOLS = ("auto", "episodes", "fly-to-marker")
"""How a policy is evaluated: auto is fly-to-marker on drone-sim, episodes elsewhere."""

Progress = Callable[[str, int, int], None]
"""``on_progress(phase, done, total)``: episodes or flights done."""


@dataclass
class EvaluationResult:
    """What ``evaluate`` measured.

    Attributes:
        target: the checkpoint or scripted policy evaluated.
        protocol: ``prediction`` (a model on data), ``episodes`` or ``fly-to-marker`` (a policy).
        metrics: the summary, plain JSON types (``plots``: the files drawn, when asked).
        split: the episodes a model was evaluated on.
        warnings: what to tell the user beside the metrics.
        examples: what the plots are drawn from: a model's ``PredictionExample``s (with
            plots or ``examples``), a policy's evaluation episodes or its flights.
        quiver: a drone MBAC policy's ``policy_quiver`` (with plots or ``examples``).
    """

    target: str
    protocol: str
    metrics: dict[str, Any]
    split: Optional[EvaluationSplit] = None
    warnings: list[str] = field(default_factory=list)
    examples: list[Any] = field(default_factory=list)
    quiver: Optional[dict[str, Any]] = None

    @property
    def plots(self) -> list[str]:
        return self.metrics.get("plots", [])


def is_scripted(target: str | Path) -> bool:
    """Whether ``target`` names a scripted baseline policy (and no file of that name exists)."""
    return str(target) in (*POLICIES, *DRONE_POLICIES) and not Path(target).exists()


def evaluate(
    target: str | Path,
    data: Sequence[str | Path] = (),
    env: str | None = None,
    protocol: str = "auto",
    episodes: int = 100,
    success_cm: float = 5.0,
    success_deg: float = 15.0,
    filter_steps: int = 10,
    horizons: Sequence[int] = (1, 5, 10),
    samples: int = 20,
    max_windows: int = 256,
    seed: int = 0,
    split: str | None = None,
    plots: str | Path | None = None,
    on_bad_sample: str = "error",
    on_progress: Progress | None = None,
    planner: str | None = None,
    planner_params: dict | None = None,
    examples: bool = False,
    probes: Sequence[str] = (),
) -> EvaluationResult:
    """Evaluate a model checkpoint on ``data`` or a policy (a checkpoint, or a scripted
    baseline's name) in ``env`` (a learned policy: default its own) with ``protocol``;
    plots (PNG) into the directory ``plots``. ``split`` (val, train, all) picks a model's
    episodes (``evaluate.split``); ``episodes``, ``success_cm`` and ``success_deg`` are the
    episodes protocol's; ``filter_steps``, ``horizons``, ``samples`` and ``max_windows`` the
    model's (``evaluate_model``). With data, a drone MBAC policy's quiver plot averages over
    them (default: its training data). ``planner`` (``mppi`` or ``grad``, with ``planner_params``) plans
    an MBAC policy's every action in its model (``control.planner``). ``examples`` keeps
    what plots are drawn from in the result without drawing them. ``probes``, keys of the
    episodes' infos, adds a model's latent probes (``evaluate.probes``)."""
    if protocol not in PROTOCOLS:
        raise UsageError(f"protocol must be auto, episodes or fly-to-marker, got {protocol!r}")
    planning = {"planner": planner, "planner_params": planner_params}
    if is_scripted(target):
        if planner is not None or planner_params:
            raise UsageError("a planner (mppi or grad, with its settings) is for MBAC policies")
        return _policy(str(target), None, data, env, protocol, episodes, success_cm, success_deg, seed, plots, on_progress,
                       examples=examples)
    ck = read_checkpoint(target)
    if (planner is None and planner_params) or (planner is not None and ck.meta.kind != "mbac-policy"):
        raise UsageError("a planner (mppi or grad, with its settings) is for MBAC policies")
    if probes and ck.meta.kind != "model":
        raise UsageError("probes read hidden quantities out of a model's latent state; they need a model checkpoint")
    if ck.meta.kind == "model":
        if not data:
            raise UsageError("evaluating a model needs datasets")
        if env is not None:
            raise UsageError("a model is evaluated on datasets, not in an env")
        return _model(ck, data, filter_steps, horizons, samples, max_windows, seed, split, plots, on_bad_sample, examples,
                      probes)
    if data and ck.meta.kind != "mbac-policy":
        raise UsageError("a policy is evaluated in an env; datasets are for models (and drone MBAC policies' quiver plots)")
    if split is not None:
        raise UsageError("a split is for models evaluated on datasets")
    return _policy(str(target), ck, data, env, protocol, episodes, success_cm, success_deg, seed, plots, on_progress, planning,
                   examples)


def _model(ck: Checkpoint, data, filter_steps, horizons, samples, max_windows, seed, split, plots, on_bad_sample,
           keep: bool = False, probes=()) -> EvaluationResult:
    """Open-loop prediction after filtering (``evaluate_model``) on the split's episodes,
    and the latent probes asked for."""
    model, meta = load_model(ck)
    every = Sequences.from_datasets(data, robot=meta.robot, on_bad_sample=on_bad_sample, keep_raw=bool(probes))
    chosen = evaluation_split(every, meta, split)
    seqs = chosen.data
    hs = list(horizons)
    metrics = evaluate_model(model, seqs, filter_steps=filter_steps, horizons=hs, samples=samples, seed=seed, max_windows=max_windows)
    metrics.update(checkpoint=str(ck.path), model_kind=meta.model, step=meta.step, data=[str(p) for p in data],
                   split=chosen.as_dict(), dropped_episodes=every.dropped)
    examples = []
    if plots is not None or keep:
        examples = prediction_examples(model, seqs, filter_steps=filter_steps, horizon=max(hs), samples=samples, seed=seed)
    if plots is not None:
        metrics["plots"] = [str(p) for p in plot_predictions(examples, plots, control_period=seqs.robot.control_period)]
    warnings = list(chosen.warnings)
    if probes:
        metrics["probes"], test, more = probe_model(model, every, meta, probes, skip=filter_steps, seed=seed)
        warnings += more
        if plots is not None:
            metrics["plots"] += [str(p) for p in plot_probe_correlations(metrics["probes"]["keys"], test, plots)]
    return EvaluationResult(str(ck.path), "prediction", metrics, chosen, warnings, examples)


def _policy(target: str, ck: Checkpoint | None, data, env, protocol, episodes, success_cm, success_deg, seed, plots,
            on_progress: Progress | None, planning: dict | None = None, examples: bool = False) -> EvaluationResult:
    """A scripted policy (``ck`` None) or a learned one, by the protocol."""
    if ck is None:
        if env is None:
            raise UsageError(f"evaluating the {target} policy needs an env")
        env_id = resolve_env_id(env)
        policy = make_collection_policy(target, default_robot_config(env_id))
    else:
        env_id = resolve_env_id(env or ck.meta.env_id)
        policy = load_policy(ck, deterministic=True, **(planning or {}))
    robot = getattr(policy, "robot_config", None)
    if protocol == "fly-to-marker" or (protocol == "auto" and env_id == DRONE_SIM_ID):
        if env_id != DRONE_SIM_ID:
            raise UsageError("the fly-to-marker protocol needs the drone-sim env")
        return _fly_to_marker(target, policy, env_id, robot, seed, plots, data, on_progress, examples)
    if data:
        raise UsageError("datasets with a policy are for the fly-to-marker quiver plot (drone-sim, with plots)")
    e = make_env(env_id, robot_config=robot)
    report = (lambda done, _: on_progress("evaluate", done, episodes)) if on_progress else None
    try:
        summary, eps = evaluate_policy(policy, e, episodes=episodes, seed=seed, success_cm=success_cm, success_deg=success_deg,
                                       on_episode=report)
    finally:
        e.close()
    _name_policy(summary, target, env_id, policy)
    if plots is not None:
        paths = plot_trajectories(eps, plots, robot=robot or default_robot_config(env_id))
        metrics = Path(target).parent / "metrics.jsonl"
        if ck is not None and metrics.exists():
            r = plot_returns(metrics, Path(plots) / "return_vs_env_steps.png")
            paths += [r] if r else []
        summary["plots"] = [str(p) for p in paths]
    return EvaluationResult(target, "episodes", summary, examples=list(eps))


def _name_policy(summary: dict, target: str, env_id: str, policy) -> None:
    """Say in ``summary`` which policy ran in which env (and with which planner)."""
    summary.update(policy=target, env=env_id)
    if getattr(policy, "planner", None) is not None:
        summary["planner"] = policy.planner.params()


def _fly_to_marker(target, policy, env_id, robot, seed, plots, data, on_progress: Progress | None,
                   keep: bool = False) -> EvaluationResult:
    """Thesis 3.5.2's nine flights; with plots also their errors, tracks and (an MBAC
    policy) the quiver plot."""
    e = make_env(env_id, robot_config=robot)
    report = (lambda done, _: on_progress("fly to marker", done, len(PAIRS))) if on_progress else None
    try:
        summary, flights = evaluate_fly_to_marker(policy, e, seed=seed, on_flight=report)
    finally:
        e.close()
    _name_policy(summary, target, env_id, policy)
    quiver = _quiver(policy, robot, data) if plots is not None or keep else None
    if plots is not None:
        summary["plots"] = [str(p) for p in plot_flights(flights, plots)]
        if quiver is not None:
            summary["plots"].append(str(plot_policy_quiver(quiver, Path(plots) / "policy_quiver.png")))
    return EvaluationResult(target, "fly-to-marker", summary, examples=list(flights), quiver=quiver)


def _quiver(policy, robot, data) -> dict | None:
    """Figure 3.5b's arrows for an MBAC policy over ``data`` (or the datasets it was trained
    on, when they are still there); None for other policies or without flights to average over."""
    if not isinstance(policy, MBACRuntime):
        return None
    if not data:
        data = [Path(p) for p in (policy.meta.datasets if policy.meta else []) if Path(p).exists()]
        if not data:
            return None
    seqs = Sequences.from_datasets(data, robot=robot, keep_raw=True)
    return policy_quiver(policy.agent, robot, seqs)
