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
from lssm_cli.errors import UsageError
from lssm_cli.models import model_class
from lssm_cli.models.base import LatentModel
from lssm_cli.models.checkpoint import Checkpoint, CheckpointError, ModelDims, ModelMeta, load_weights, read_checkpoint
from lssm_cli.models.distributed import World, data_parallel, device_for, mean_over, process_group
from lssm_cli.models.nn import adam, check_fits_in_memory
from lssm_cli.models.settings import FitConfig, TrainParams  # noqa: F401 (the fit's settings)
from lssm_cli.models.trainer import Diverged, OnStep, Trainer, restore
from lssm_cli.outputs import locks_output


RelabellerFactory = Callable[[Sequence[Any], Sequences, float, float], tuple[GoalRelabeller, Any]]
"""(datasets, sequences, share, hindsight share) -> (the relabeller, a resource with ``close()``
to release after training); see ``lssm_cli.run.relabel.env_relabeller``."""


def build_model(config: FitConfig, obs_dim: int, act_dim: int, goal_dim: int) -> LatentModel:
    """The model ``config`` describes for these dimensions (random weights)."""
    params, _ = config.resolve()
    return model_class(config.model)(params, obs_dim, act_dim, goal_dim)


def model_meta(config: FitConfig, robot: RobotConfig, model: LatentModel, **fields: Any) -> ModelMeta:
    """The checkpoint metadata of ``model`` fitted with ``config``; ``fields``: the rest of
    ``ModelMeta`` (seed, step, datasets, ...)."""
    params, train = config.resolve()
    dims = ModelDims(obs=model.obs_dim, act=model.act_dim, goal=model.goal_dim, state=model.state_dim)
    return ModelMeta(model=config.model, fit_config=config.resolved().model_dump(), params=params.model_dump(), train=train.model_dump(),
                     dims=dims, robot_config=json.loads(robot.to_json()), **fields)


def recorded_fit_config(recorded: dict[str, Any], path: str | Path, what: str = "fit_config") -> FitConfig:
    """The ``FitConfig`` a checkpoint records (``recorded``, under ``what``), validated; one
    line where it does not describe a model."""
    try:
        config = FitConfig(**recorded)
        config.resolve()
    except ValidationError as e:
        raise CheckpointError(f"{path}: damaged checkpoint metadata: {what}: {format_validation_error(e)}") from None
    except (UsageError, TypeError) as e:
        raise CheckpointError(f"{path}: damaged checkpoint metadata: {what}: {e}") from None
    return config


def recorded_model(recorded: dict[str, Any], dims: ModelDims, path: str | Path, what: str = "fit_config") -> LatentModel:
    """The model (random weights) of the ``FitConfig`` a checkpoint records (``recorded``,
    under ``what``) for ``dims``; one line where they do not describe one."""
    config = recorded_fit_config(recorded, path, what)
    return build_model(config, dims.obs, dims.act, dims.goal)


def load_model(source: str | Path | Checkpoint) -> tuple[LatentModel, ModelMeta]:
    """A trained model (eval mode) and its checkpoint metadata, from a checkpoint file or
    one already read."""
    ck = read_checkpoint(source, kind="model")
    model = recorded_model(ck.meta.fit_config, ck.meta.dims, ck.path)
    load_weights(model, ck.model_state, ck.path)
    model.eval()
    return model, ck.meta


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
    batch = data.sample(rng, train.val_windows, length).to(next(model.parameters()).device)
    model.eval()
    with torch.random.fork_rng():  # leaves the training noise stream untouched
        torch.manual_seed(seed + 1)
        _, metrics = model.loss(batch, step)
    model.train()
    return metrics


class ELBOUpdate:
    """Model fitting's update rule for ``Trainer``: one Adam step on the negative ELBO of a
    batch of random windows (learning rate decayed exponentially, gradient norm clipped;
    appendix A.1.2), goals relabelled where asked; validation at every record.

    Data-parallel over ``world`` (``lssm_cli.models.distributed``): every process draws the
    same global batch (and relabels it) and the loss's noise for all of it, and trains on
    its rows; DDP averages the gradients and the metrics are averaged over the processes,
    so N processes take the steps one would (within float rounding)."""

    def __init__(self, model: LatentModel, train: TrainParams, train_data: Sequences, val_data: Sequences,
                 seed: int, rng: np.random.Generator, meta: ModelMeta, relabeller: GoalRelabeller | None = None,
                 reward_env: Any = None, world: World = World(), device: torch.device = torch.device("cpu")):
        self.model, self.train, self.train_data, self.val_data = model, train, train_data, val_data
        self.seed, self.rng, self.meta, self.relabeller, self.reward_env = seed, rng, meta, relabeller, reward_env
        self.world, self.device, self.rows = world, device, world.rows(train.batch_size)
        self.net = data_parallel(model, world, device)
        self.opt = adam(model.parameters(), train.lr)
        self.val: dict[str, float] = {}

    def lr_at(self, step: int) -> float:
        return self.train.lr * self.train.lr_decay_rate ** (step / self.train.lr_decay_steps)

    def step(self, step: int) -> dict[str, float]:
        train, data = self.train, self.train_data
        for g in self.opt.param_groups:
            g["lr"] = self.lr_at(step)
        length = int(self.rng.integers(train.min_window, train.max_window + 1))
        eps, starts, length = data.sample_spans(self.rng, train.batch_size, length)
        batch = data.batch(list(zip(eps, starts)), length)
        if self.relabeller is not None:
            batch = self.relabeller(batch, [data.ids[e] for e in eps], starts, self.rng)
        batch = batch.rows(self.rows).to(self.device)
        with self.model.global_noise(self.rows, train.batch_size):
            loss, metrics = self.net(batch, step)
        value = loss.item()
        if self.world.size > 1:  # every process sees the same figures (and stops together)
            means = mean_over(self.world, torch.tensor([value, *metrics.values()], dtype=torch.float64, device=self.device)).tolist()
            value, metrics = means[0], dict(zip(metrics, means[1:]))
        if not math.isfinite(value):
            finite = all(bool(torch.isfinite(t).all()) for t in (batch.x, batch.u, batch.r, batch.g))
            raise Diverged("loss", value, finite, "try a lower train.lr or train.grad_clip" if finite else "")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), train.grad_clip)
        self.opt.step()
        return metrics

    def record(self, done: int, metrics: dict[str, float], steps_per_s: float) -> dict[str, Any]:
        self.val = evaluate_loss(self.model, self.val_data, self.train, self.seed, done)
        return {"lr": self.lr_at(done - 1), "steps_per_s": steps_per_s, **{f"train_{k}": v for k, v in metrics.items()},
                **{f"val_{k}": v for k, v in self.val.items()}}

    def state(self, done: int):
        return self.meta.model_copy(update={"step": done, "val": self.val, "numpy_rng": self.rng.bit_generator.state}), self.model, self.opt

    def close(self) -> None:
        if self.reward_env is not None:
            self.reward_env.close()


@locks_output("out", when=lambda: World.from_env().main)
def fit(
    datasets: Sequence[str | Path],
    out: str | Path,
    config: FitConfig,
    steps: int,
    seed: int = 0,
    resume: bool = False,
    tensorboard: str | Path | None = None,
    on_step: OnStep | None = None,
    data: Sequences | None = None,
    robot: RobotConfig | None = None,
    on_bad_sample: str = "error",
    make_relabeller: RelabellerFactory | None = None,
) -> FitResult:
    """Train ``config.model`` on ``datasets`` up to ``steps`` total steps, checkpointing to
    ``out`` (``ELBOUpdate`` run by ``Trainer``); with ``resume`` continue from the checkpoint
    at ``out`` (same config) exactly as an uninterrupted fit would. ``data``:
    the datasets' sequences already in memory (or a buffer of them), used instead of
    reading ``datasets`` again. ``robot``: read the datasets through this robot config (a
    resumed fit reads them through its checkpoint's). ``on_bad_sample``: episodes with NaN or
    Inf values raise (``error``) or are left out (``drop``, counted in the result). Holds
    ``output_lock(out)`` throughout; drops the records of ``out`` in ``metrics.jsonl`` logged
    after the step it starts from (a resumed fit logs them again). ``make_relabeller``: builds the goal
    relabeller ``train.relabel_goals`` asks for (``lssm_cli.run.relabel.env_relabeller``,
    from the datasets' env).

    Under ``torchrun`` (``World.from_env``) each process trains on its share of every batch
    (DDP; see ``ELBOUpdate``) and rank 0 alone holds the lock and writes the checkpoint and
    the log; the result is each process's (the validation figures rank 0's)."""
    out = Path(out)
    world = World.from_env()
    start_step = 0
    if resume:
        ck = read_checkpoint(out, kind="model")
        config = recorded_fit_config(ck.meta.fit_config, out)
        start_step, seed = ck.meta.step, ck.meta.seed
        robot = ck.meta.robot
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
    device = device_for(train.device, world)
    world.rows(train.batch_size)  # refused before any allocation
    torch.manual_seed(seed)
    # refused before any allocation when training it would not fit in memory (a fit only:
    # the check builds the model once more on the meta device, seconds on first use)
    check_fits_in_memory(lambda: build_model(config, data.obs_dim, data.act_dim, data.goal_dim), f"the {config.model} model")
    model = build_model(config, data.obs_dim, data.act_dim, data.goal_dim).to(device)
    meta = model_meta(config, data.robot, model, seed=seed, step=start_step, datasets=[str(p) for p in datasets],
                      train_episodes=len(train_data), val_episodes=len(val_data), split=split_record(train_data, val_data))
    if steps < start_step:
        raise UsageError(f"--steps {steps} is below the checkpoint's step {start_step}")
    if train.relabel_goals > 0 and make_relabeller is None:
        raise UsageError("train.relabel_goals needs a relabeller built from the datasets' env (make_relabeller)")
    if resume:
        load_weights(model, ck.model_state, out)
    with process_group(world, device):
        update = ELBOUpdate(model, train, train_data, val_data, seed, np.random.default_rng(seed), meta, world=world, device=device)
        if resume:
            restore(ck, update.opt, update.rng)
        if train.relabel_goals > 0:
            update.relabeller, update.reward_env = make_relabeller(datasets, data, train.relabel_goals, train.relabel_hindsight)
        model.train()
        model.warm_up()  # a first-use build (the native loops) stays out of the timings
        trainer = Trainer(out, start_step, resume, train.log_every, train.checkpoint_every, {"model": config.model}, tensorboard,
                          on_step if world.main else None, writes=world.main)
        last = trainer.run(update, steps, save_if_idle=not resume)
    val = (ck.meta.val or {}) if resume and steps == start_step else update.val  # nothing trained: as it was
    return FitResult(str(out), config.model, steps, start_step, trainer.seconds, last, val, len(train_data), len(val_data),
                     data.dropped)
