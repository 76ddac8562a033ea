"""The learn-to-control loop of Algorithm 1, resumable from its run folder.

1. An initial dataset from a randomly initialised policy (``initial_steps`` env steps;
   Table A.4: replay buffer initial size 1,000), a first model fit.
2. Then, until ``env_steps``: ``iterations`` steps of model fitting and of policy fitting
   (Table A.4: collect every 100 iterations), then ``collect_steps`` env steps (Table A.4:
   200) with the current policy, sampling its actions, the last collection only what the
   budget has left (whole episodes: the total exceeds ``env_steps`` by less than one); every
   ``eval_every`` env steps an evaluation on fixed seeds. Model and policy fit on the latest ``buffer_capacity`` env
   steps (Table A.4: 60,000); the dataset keeps every episode.

The dataset is read once and then extended in memory by each collection's new episodes.

Everything lives in the run folder: ``data.h5`` (the growing dataset), ``model.ckpt``,
``policy.ckpt``, ``metrics.jsonl`` (one line per cycle with ``env_steps`` and, at
evaluations, ``eval_return_mean``, beside the fits' own lines) and ``loop.json`` (the
settings, ``params``, with the MBAC settings resolved when the run started, so a resumed
run keeps them whatever a later release's presets say, and their resolved tree, ``config``;
the completed cycles and the last cycle's record; replaced atomically).
Episodes and checkpoints commit atomically too, so a killed run restarts where it stopped:
an interrupted collection is completed, and fitting resumes each checkpoint to its cycle's
target step. Whatever was resumed, ``metrics.jsonl`` keeps one record per cycle and per
fit step; the run holds a lock on the folder (``lssm_cli.outputs.output_lock``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lssm_cli.config import load_robot_config
from lssm_cli.control.mbac import MBACRuntime, fit_policy
from lssm_cli.control.runtime import make_collection_policy
from lssm_cli.data.sequences import Sequences
from lssm_cli.data.store import DatasetWriter, read_header
from lssm_cli.envs import default_robot_config, make_env, resolve_env_id
from lssm_cli.errors import LssmError, UsageError
from lssm_cli.models.checkpoint import read_checkpoint
from lssm_cli.models.train import fit
from lssm_cli.outputs import MetricsLog, output_lock, write_atomic
from lssm_cli.run.collect import CollectSpec, collect, ray_session
from lssm_cli.run.policy_eval import evaluate_policy
from lssm_cli.run.relabel import env_relabeller
from lssm_cli.run.settings import LoopParams, read_loop_state


def describe_run(out_dir: str | Path) -> dict[str, Any]:
    """``lssm info`` of a run folder: env, seed, progress and the resolved settings
    (``config``, as ``lssm train --set`` names them) from its ``loop.json``."""
    state_file = Path(out_dir) / "loop.json"
    state, params = read_loop_state(state_file)
    try:
        env_id = str(state["env"])
    except (KeyError, TypeError):
        raise LssmError(f"{state_file}: damaged loop state") from None
    return {"kind": "train-run", "dir": str(out_dir), "env": env_id, "seed": state.get("seed"), "cycle": state.get("cycle"),
            "last": state.get("logged"), "config": state.get("config") or params.tree(env_id)}


def _episodes_for(steps: int, episode_steps: int) -> int:
    return max(1, -(-steps // episode_steps))


def run_loop(
    env: str,
    out_dir: str | Path,
    params: LoopParams,
    seed: int = 0,
    on_event: Callable[[dict[str, Any]], None] | None = None,
    env_steps: int | None = None,
    on_progress: Callable[[str, int, int], None] | None = None,
    ray: str | None = None,
) -> dict[str, Any]:
    """Run (or resume) Algorithm 1 in ``out_dir``; returns a summary: the last metrics line
    (``cycle``, ``env_steps``, ``model_step``, ``policy_step``, ``eval_return_mean``) with
    ``run``, ``env``, ``budget``, ``seconds`` (of this call) and ``files``. A resumed run
    keeps its saved settings; ``env_steps`` (when given) sets a new total budget.
    ``on_event(line)`` after each cycle; ``on_progress(phase, done, total)`` while
    collecting (episodes) and fitting (steps). Holds ``output_lock(out_dir)`` from reading
    the saved state to the last write. ``ray`` (an address, ``local``): every collection
    runs as Ray actors on one Ray instance (``run.collect.RayEpisodes``; the same data)."""
    t0 = time.perf_counter()
    env_id = resolve_env_id(env)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: is a file; the run folder must be a directory")
    params.fit_config().resolve()  # refuse bad settings early
    if params.robot:
        load_robot_config(params.robot)
        params = params.model_copy(update={"robot": str(Path(params.robot).resolve())})
    params.mbac(env_id)
    out.mkdir(parents=True, exist_ok=True)
    with output_lock(out):
        env = make_env(env_id)  # one env for every collection and evaluation (each episode starts from its seed)
        try:
            with ray_session(ray):
                return _run(env, env_id, out, params, seed, on_event, env_steps, on_progress, t0, ray)
        finally:
            env.close()


def _run(env, env_id: str, out: Path, params: LoopParams, seed: int, on_event, env_steps: int | None, on_progress,
         t0: float, ray: str | None = None) -> dict[str, Any]:
    state_file = out / "loop.json"
    state: dict[str, Any] = {"env": env_id, "seed": seed, "params": None, "config": None, "cycle": 0, "collect_until": None}
    if state_file.exists():
        state, params = read_loop_state(state_file)
        if state.get("env") != env_id:
            raise UsageError(f"{out}: holds a run on {state.get('env')}, not {env_id}")
        seed = int(state["seed"])
    else:  # pinned: a resumed run keeps these MBAC settings even where a later release changes a preset
        params = params.model_copy(update={"policy": params.mbac(env_id).model_dump()})
    if env_steps is not None:
        params = params.model_copy(update={"env_steps": env_steps})
    state.update(params=params.model_dump(), config=params.tree(env_id))

    def save_state() -> None:  # atomic: a kill leaves the old state or the new one
        write_atomic(state_file, json.dumps(state, indent=2))

    save_state()
    robot = default_robot_config(env_id)
    episode_steps = int(getattr(env.unwrapped, "episode_steps", 50))
    data, model_ckpt, policy_ckpt = out / "data.h5", out / "model.ckpt", out / "policy.ckpt"
    metrics = MetricsLog(out / "metrics.jsonl")
    model_robot = load_robot_config(params.robot) if params.robot else None
    fit_config = params.fit_config()

    def emit(line: dict[str, Any]) -> None:  # one record per cycle, whatever was resumed
        record = {"time": time.time(), **line}
        metrics.drop(lambda r: isinstance(r.get("cycle"), int) and "checkpoint" not in r and r["cycle"] >= line["cycle"])
        metrics.append(record)
        state["logged"] = line
        save_state()
        if on_event is not None:
            on_event(record)

    def episodes_in_data() -> int:
        return read_header(data).total_episodes if data.exists() else 0

    def progress(phase: str, total: int):
        return (lambda done, *_: on_progress(phase, done, total)) if on_progress is not None else None

    def collect_until(policy: str, total_episodes: int, phase: str) -> None:
        """Collect until the dataset holds ``total_episodes`` (a killed collection resumes)."""
        missing = total_episodes - episodes_in_data()
        if missing <= 0:
            return
        mode = "append" if data.exists() else "create"
        learned = policy == str(policy_ckpt)
        settings = params.collect_policy.model_dump(exclude_defaults=True) if learned else {}
        pol = make_collection_policy(policy, robot, settings)
        with DatasetWriter(data, robot_config=robot, env_id=env_id, policy=pol.name, policy_params=pol.params(), seed=seed, mode=mode,
                           check_existing=False) as w:  # seqs read and validated every episode
            spec = CollectSpec(env=env_id, robot_config=robot, policy=policy, policy_params=settings, seed=seed)
            first = w.num_episodes
            report = progress(phase, missing)
            where = {"ray": ray} if ray else {"env": env, "policy": pol}  # Ray's actors build their own
            collect(w, spec, missing, on_episode=(lambda i, ep: report(i + 1 - first)) if report else None, **where)

    if "initial_episodes" not in state:  # within the budget; kept, so a resumed run does not add to it
        state["initial_episodes"] = _episodes_for(min(params.initial_steps, params.env_steps), episode_steps)
        save_state()
    collect_until(params.initial_policy, int(state["initial_episodes"]), f"collect ({params.initial_policy} policy)")
    per_collect = _episodes_for(params.collect_steps, episode_steps)
    if state.get("collect_until"):  # killed while collecting: finish that collection first
        collect_until(str(policy_ckpt), int(state["collect_until"]), "collect (policy)")
        state.update(cycle=int(state["cycle"]) + 1, collect_until=None)
        save_state()
    cycle = int(state["cycle"])
    last: dict[str, Any] = {}
    model_step = read_checkpoint(model_ckpt, kind="model").meta.step if model_ckpt.exists() else 0
    relabel = fit_config.resolve()[1].relabel_goals > 0  # keep the raw episodes for it
    hindsight = params.mbac(env_id).hindsight_goals > 0  # and for this
    seqs = Sequences.from_datasets([data], robot=model_robot, keep_raw=relabel or hindsight)
    while True:
        steps_now = read_header(data).total_steps
        buffer = seqs.latest(params.buffer_capacity)
        model_target = params.initial_model_steps + (cycle + 1) * params.iterations
        if model_step < model_target:
            fit([data], model_ckpt, fit_config, model_target, seed=seed, resume=model_ckpt.exists(), data=buffer,
                on_step=progress(f"cycle {cycle}: fit model", model_target), make_relabeller=env_relabeller)
            model_step = model_target
        policy_target = (cycle + 1) * params.iterations
        fit_policy(model_ckpt, [data], policy_ckpt, policy_target, preset=params.policy_preset,
                   overrides=params.policy, seed=seed, resume=policy_ckpt.exists(), refresh_model=True,
                   data=buffer, on_step=progress(f"cycle {cycle}: fit policy", policy_target))
        line: dict[str, Any] = {"cycle": cycle, "env_steps": steps_now, "model_step": model_target, "policy_step": policy_target}
        logged = state.get("logged") or {}
        if logged.get("cycle") == cycle and logged.get("env_steps") == steps_now:
            line = logged  # a rerun after this cycle's record: not evaluated or logged again
        else:
            due = cycle == 0 or steps_now // params.eval_every > (steps_now - params.collect_steps) // params.eval_every
            if due or steps_now >= params.env_steps:
                summary, _ = evaluate_policy(MBACRuntime.from_checkpoint(policy_ckpt), env, params.eval_episodes, seed=10_000 + seed,
                                             on_episode=progress(f"cycle {cycle}: evaluate", params.eval_episodes))
                line["eval_return_mean"] = summary["return_mean"]
            emit(line)
        last = line
        if steps_now >= params.env_steps:
            break
        remaining = _episodes_for(params.env_steps - steps_now, episode_steps)  # the last collection: what is left
        state["collect_until"] = episodes_in_data() + min(per_collect, remaining)
        save_state()
        collect_until(str(policy_ckpt), state["collect_until"], f"cycle {cycle}: collect (policy)")
        seqs.extend_from(data)
        cycle += 1
        state.update(cycle=cycle, collect_until=None)
        save_state()
    files = {"data": data, "model": model_ckpt, "policy": policy_ckpt, "metrics": out / "metrics.jsonl", "state": state_file}
    return {"run": str(out), "env": env_id, "budget": params.env_steps, **{k: v for k, v in last.items() if k != "time"},
            "seconds": round(time.perf_counter() - t0, 2), "files": {k: str(v) for k, v in files.items()}}
