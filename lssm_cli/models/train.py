"""Fitting a latent model on datasets: the training loop, resumption (its settings:
``lssm_cli.models.settings``).

Adam with exponential learning-rate decay (appendix A.1.2), random sliding windows of
40-80 steps (section 3.5.1), train/validation split by episode. Checkpoints are written
atomically every ``checkpoint_every`` steps and at the end; metrics are appended to
``metrics.jsonl`` beside the checkpoint.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import ValidationError

from lssm_cli.config.loader import format_validation_error
from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.relabel import GoalRelabeller
from lssm_cli.data.sequences import Sequences, split_record
from lssm_cli.errors import LssmError, MissingExtraError, UsageError
from lssm_cli.models import model_class
from lssm_cli.models.base import LatentModel
from lssm_cli.models.checkpoint import CheckpointError, load_weights, read_checkpoint, save_checkpoint
from lssm_cli.models.nn import check_fits_in_memory
from lssm_cli.models.settings import FitConfig, TrainParams, load_fit_config  # noqa: F401 (the fit's settings)
from lssm_cli.outputs import MetricsLog, locks_output


RelabellerFactory = Callable[[Sequence[Any], Sequences, float, float], tuple[GoalRelabeller, Any]]
"""(datasets, sequences, share, hindsight share) -> (the relabeller, a resource with ``close()``
to release after training); see ``lssm_cli.run.relabel.env_relabeller``."""


def build_model(config: FitConfig, obs_dim: int, act_dim: int, goal_dim: int) -> LatentModel:
    """The model ``config`` describes for these dimensions, refused (UsageError) before any
    allocation when it would not fit in memory."""
    params, _ = config.resolve()
    cls = model_class(config.model)
    check_fits_in_memory(lambda: cls(params, obs_dim, act_dim, goal_dim), f"the {config.model} model")
    return cls(params, obs_dim, act_dim, goal_dim)


def model_meta(config: FitConfig, robot: RobotConfig, model: LatentModel) -> dict[str, Any]:
    params, train = config.resolve()
    return {
        "kind": "model",
        "model": config.model,
        "fit_config": config.resolved().model_dump(),
        "params": params.model_dump(),
        "train": train.model_dump(),
        "dims": {"obs": model.obs_dim, "act": model.act_dim, "goal": model.goal_dim, "state": model.state_dim},
        "robot_config": json.loads(robot.to_json()),
    }


def recorded_fit_config(meta: dict[str, Any], path: str | Path, key: str = "fit_config") -> FitConfig:
    """The ``FitConfig`` a checkpoint's metadata records under ``key``, validated; one line
    where it does not describe a model."""
    try:
        config = FitConfig(**meta[key])
        config.resolve()
    except ValidationError as e:
        raise CheckpointError(f"{path}: damaged checkpoint metadata: {key}: {format_validation_error(e)}") from None
    except (UsageError, TypeError) as e:
        raise CheckpointError(f"{path}: damaged checkpoint metadata: {key}: {e}") from None
    return config


def recorded_model(meta: dict[str, Any], path: str | Path, key: str = "fit_config", dims: str = "dims") -> LatentModel:
    """The model (random weights) whose architecture a checkpoint's metadata records under
    ``key`` and ``dims``; one line where they do not describe one."""
    config = recorded_fit_config(meta, path, key)
    d = meta[dims]
    try:
        return build_model(config, int(d["obs"]), int(d["act"]), int(d["goal"]))
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: damaged checkpoint metadata: {dims}: {type(e).__name__}: {e}") from None


def load_model(path: str | Path) -> tuple[LatentModel, dict[str, Any]]:
    """A trained model (eval mode) and its checkpoint metadata."""
    ck = read_checkpoint(path)
    meta = ck.meta
    if meta.get("kind") != "model":
        raise UsageError(f"{path}: holds a {meta.get('kind')} checkpoint, not a model")
    model = recorded_model(meta, path)
    load_weights(model, ck.model_state, path)
    model.eval()
    return model, meta


@dataclass
class FitResult:
    checkpoint: str
    model: str
    steps: int
    start_step: int
    seconds: float
    train: dict[str, float]
    val: dict[str, float]
    train_episodes: int
    val_episodes: int
    dropped_episodes: int = 0

    @property
    def steps_per_second(self) -> float:
        return (self.steps - self.start_step) / self.seconds if self.seconds > 0 else float("nan")

    def as_dict(self) -> dict[str, Any]:
        return {
            "checkpoint": self.checkpoint,
            "model": self.model,
            "steps": self.steps,
            "resumed_from": self.start_step,
            "seconds": round(self.seconds, 2),
            "steps_per_s": round(self.steps_per_second, 2),
            "train": self.train,
            "val": self.val,
            "train_episodes": self.train_episodes,
            "val_episodes": self.val_episodes,
            "dropped_episodes": self.dropped_episodes,
        }


@torch.no_grad()
def evaluate_loss(model: LatentModel, data: Sequences, train: TrainParams, seed: int, step: int) -> dict[str, float]:
    """Mean metrics over fixed validation windows (same windows at every call)."""
    if len(data) == 0:
        return {}
    rng = np.random.default_rng(seed + 1)
    length = data.window_length(train.max_window)
    batch = data.sample(rng, train.val_windows, length)
    model.eval()
    with torch.random.fork_rng():  # leaves the training noise stream untouched
        torch.manual_seed(seed + 1)
        _, metrics = model.loss(batch, step)
    model.train()
    return metrics


@locks_output("out")
def fit(
    datasets: Sequence[str | Path],
    out: str | Path,
    config: FitConfig,
    steps: int,
    seed: int = 0,
    resume: bool = False,
    tensorboard: str | Path | None = None,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
    data: Sequences | None = None,
    robot: RobotConfig | None = None,
    on_bad_sample: str = "error",
    make_relabeller: RelabellerFactory | None = None,
) -> FitResult:
    """Train ``config.model`` on ``datasets`` up to ``steps`` total steps, checkpointing to
    ``out``; with ``resume`` continue from the checkpoint at ``out`` (same config). ``data``:
    the datasets' sequences already in memory (or a buffer of them), used instead of
    reading ``datasets`` again. ``robot``: read the datasets through this robot config (a
    resumed fit reads them through its checkpoint's). ``on_bad_sample``: episodes with NaN or
    Inf values raise (``error``) or are left out (``drop``, counted in the result). Holds
    ``output_lock(out)`` throughout; drops the records of ``out`` in ``metrics.jsonl`` logged
    after the step it starts from (a resumed fit logs them again). ``make_relabeller``: builds the goal
    relabeller ``train.relabel_goals`` asks for (``lssm_cli.run.relabel.env_relabeller``,
    from the datasets' env)."""
    out = Path(out)
    start_step, optimizer_state, rng_state, np_state = 0, None, None, None
    if resume:
        ck = read_checkpoint(out)
        if ck.meta.get("kind") != "model":
            raise UsageError(f"{out}: holds a {ck.meta.get('kind')} checkpoint, not a model to resume")
        config = recorded_fit_config(ck.meta, out)
        start_step = int(ck.meta["step"])
        seed = int(ck.meta["seed"])
        optimizer_state, rng_state = ck.optimizer_state, ck.rng_state
        np_state = ck.meta.get("numpy_rng")
        robot = RobotConfig.model_validate(ck.meta["robot_config"])
    params, train = config.resolve()
    if data is None:  # the raw episodes too when relabelling recomputes rewards from them
        data = Sequences.from_datasets(datasets, robot=robot, keep_raw=train.relabel_goals > 0, on_bad_sample=on_bad_sample)
    if resume and data.robot != robot:
        raise UsageError(f"{out}: cannot resume: datasets come from another robot config")
    train_data, val_data = data.split(train.val_fraction, seed)
    if min(len(u) for u in train_data.u) < getattr(params, "init_steps", 1):
        raise UsageError("episodes are shorter than the model's init_steps")
    if train.threads:
        torch.set_num_threads(train.threads)
    torch.manual_seed(seed)
    model = build_model(config, data.obs_dim, data.act_dim, data.goal_dim)
    opt = torch.optim.Adam(model.parameters(), lr=train.lr)
    rng = np.random.default_rng(seed)
    if resume:
        load_weights(model, ck.model_state, out)
        opt.load_state_dict(optimizer_state)
        if rng_state is not None:
            torch.set_rng_state(rng_state)
        if np_state is not None:
            rng.bit_generator.state = np_state
    meta = model_meta(config, data.robot, model)
    meta.update(seed=seed, datasets=[str(p) for p in datasets], train_episodes=len(train_data), val_episodes=len(val_data),
                split=split_record(train_data, val_data))
    writer = _tensorboard(tensorboard)
    if steps < start_step:
        raise UsageError(f"--steps {steps} is below the checkpoint's step {start_step}")
    metrics_log = MetricsLog(out.parent / "metrics.jsonl")
    metrics_log.drop_steps_after(out.name, start_step)

    def lr_at(step: int) -> float:
        return train.lr * train.lr_decay_rate ** (step / train.lr_decay_steps)

    saved = [start_step if resume else None]  # the step of this fit's checkpoint at ``out``

    def checkpoint(step: int, val: dict[str, float]) -> None:
        save_checkpoint(out, {**meta, "step": step, "val": val, "numpy_rng": rng.bit_generator.state}, model, opt)
        saved[0] = step

    if train.relabel_goals > 0 and make_relabeller is None:
        raise UsageError("train.relabel_goals needs a relabeller built from the datasets' env (make_relabeller)")
    relabeller, reward_env = make_relabeller(datasets, data, train.relabel_goals, train.relabel_hindsight) if train.relabel_goals > 0 else (None, None)
    model.train()
    model.warm_up()  # a first-use build (the native loops) stays out of the timings
    t0 = time.perf_counter()
    last: dict[str, float] = {}
    val: dict[str, float] = {}
    window_t0, window_steps = time.perf_counter(), 0
    for step in range(start_step, steps):
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        length = int(rng.integers(train.min_window, train.max_window + 1))
        eps, starts, length = train_data.sample_spans(rng, train.batch_size, length)
        batch = train_data.batch(list(zip(eps, starts)), length)
        if relabeller is not None:
            batch = relabeller(batch, [train_data.ids[e] for e in eps], starts, rng)
        loss, metrics = model.loss(batch, step)
        if not math.isfinite(loss.item()):
            raise LssmError(_divergence(loss.item(), step, batch, out, saved[0]))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), train.grad_clip)
        opt.step()
        last = metrics
        window_steps += 1
        done = step + 1
        if on_step is not None:
            on_step(done, metrics)
        if done % train.log_every == 0 or done == steps:
            val = evaluate_loss(model, val_data, train, seed, done)
            rate = window_steps / max(time.perf_counter() - window_t0, 1e-9)
            window_t0, window_steps = time.perf_counter(), 0
            line = {"time": time.time(), "checkpoint": out.name, "model": config.model, "step": done,
                    "lr": lr_at(step), "steps_per_s": rate, **{f"train_{k}": v for k, v in metrics.items()},
                    **{f"val_{k}": v for k, v in val.items()}}
            metrics_log.append(line)
            if writer is not None:
                for k, v in line.items():
                    if isinstance(v, float) and k != "time":
                        writer.add_scalar(k, v, done)
        if done % train.checkpoint_every == 0 or done == steps:
            checkpoint(done, val)
    if steps == start_step and not resume:
        checkpoint(steps, val)
    if steps == start_step and resume:  # nothing to train: keep the checkpoint as it is
        val = ck.meta.get("val") or {}
        last = {}
    if writer is not None:
        writer.close()
    if reward_env is not None:
        reward_env.close()
    return FitResult(str(out), config.model, steps, start_step, time.perf_counter() - t0, last, val, len(train_data), len(val_data),
                     data.dropped)


def _divergence(loss: float, step: int, batch, out: Path, saved: int | None) -> str:
    """Why the loss went non-finite: the batch (the data, as normalised) or the optimisation
    (the datasets were read as finite), and what checkpoint of this fit is left."""
    kept = f"the checkpoint at {out} keeps step {saved}" if saved is not None else "no checkpoint was written"
    if not all(bool(torch.isfinite(t).all()) for t in (batch.x, batch.u, batch.r, batch.g)):
        return f"loss became {loss} at step {step}: the training batch holds non-finite values (the data as normalised); {kept}"
    return (f"loss became {loss} at step {step}: the optimisation diverged (the data is finite); {kept}; "
            "try a lower train.lr or train.grad_clip")


def _tensorboard(logdir):
    if logdir is None:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise MissingExtraError("--tensorboard", "tensorboard") from None
    return SummaryWriter(str(logdir))
