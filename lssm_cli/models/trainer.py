"""The training skeleton every fit shares: the step loop, resume, progress, logging, checkpoints.

An algorithm supplies its update rule and what it saves (``Algorithm``); ``Trainer`` runs it
from a start step to a total the same way for all (model fitting, MBAC; the SAC wrapper uses
``TrainingLog``):

- Resume: a fit starts at its checkpoint's step; ``restore`` puts back the optimizer and the
  RNG streams the checkpoint saved, so the resumed steps are the ones an uninterrupted fit
  would take.
- Progress: ``on_step(done, metrics)`` after every step.
- Logging: every ``log_every`` steps and at the last, one record in ``metrics.jsonl`` beside
  the checkpoint (``TrainingLog``), and TensorBoard scalars when asked for. A fit starting at
  step s first drops the records of its checkpoint after s: it logs those steps again, so the
  file keeps one record per step whatever was resumed.
- Checkpoints: every ``checkpoint_every`` steps and at the last, written atomically
  (``save_checkpoint``).
- Interrupts (Ctrl-C, the CLI's SIGTERM exception, any error): the fit stops where it is,
  the checkpoint left is the last one written (a kill at any moment leaves it whole), the
  log and the algorithm's resources are closed.
- Non-finite objectives: ``Algorithm.step`` raises ``Diverged`` before updating; the fit stops
  with one line saying whether the data or the optimisation caused it and which checkpoint
  is left.
- Data parallelism: a trainer that does not ``write`` (ranks other than 0 under torchrun)
  takes the same steps and writes no checkpoint and no log (nor takes their records).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from lssm_cli.errors import LssmError, MissingExtraError
from lssm_cli.models.checkpoint import Checkpoint, save_checkpoint
from lssm_cli.outputs import MetricsLog

OnStep = Callable[[int, dict[str, float]], None]
"""``on_step(done, metrics)``: steps done so far (the total, resumed ones included) and the
metrics of the last."""


class Diverged(Exception):
    """Raised by ``Algorithm.step`` when its objective ``what`` came out ``value`` (not
    finite), before any update: ``data_finite`` says whether the step's inputs were finite
    (then the optimisation diverged), ``hint`` what to try then."""

    def __init__(self, what: str, value: float, data_finite: bool = True, hint: str = ""):
        super().__init__(what, value)
        self.what, self.value, self.data_finite, self.hint = what, value, data_finite, hint

    def message(self, step: int, kept: str) -> str:
        cause = ("the optimisation diverged (the data is finite)" if self.data_finite
                 else "the training batch holds non-finite values (the data as normalised)")
        return f"{self.what} became {self.value} at step {step}: {cause}; {kept}" + (f"; {self.hint}" if self.hint else "")


class Algorithm(Protocol):
    """What a training algorithm supplies to ``Trainer``."""

    def step(self, step: int) -> dict[str, float]:
        """One update at ``step`` (0-based); its metrics. Raises ``Diverged`` instead of
        updating on a non-finite objective."""

    def record(self, done: int, metrics: dict[str, float], steps_per_s: float) -> dict[str, Any]:
        """The fields of the metrics record after ``done`` steps (``metrics``: the last
        step's; ``steps_per_s``: since the last record)."""

    def state(self, done: int) -> tuple[dict[str, Any], torch.nn.Module, Any]:
        """What the checkpoint after ``done`` steps holds: (metadata, module, optimizer or
        None)."""

    def close(self) -> None:
        """Release what the algorithm opened (called however the run ends)."""


class Optimizers:
    """Several optimizers saved and restored as one (``state_dict`` keyed by name)."""

    def __init__(self, **optimizers: torch.optim.Optimizer):
        self.optimizers = optimizers

    def __getitem__(self, name: str) -> torch.optim.Optimizer:
        return self.optimizers[name]

    def state_dict(self) -> dict[str, Any]:
        return {name: opt.state_dict() for name, opt in self.optimizers.items()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for name, opt in self.optimizers.items():
            load_optimizer_state(opt, state[name])


def load_optimizer_state(optimizer: torch.optim.Optimizer, state: Mapping[str, Any]) -> None:
    """``optimizer.load_state_dict(state)`` keeping the optimizer's own ``foreach`` choice
    (torch takes every group setting from ``state``, so a checkpoint saved with the
    per-parameter step would switch ``models.nn.adam`` back to it; the same arithmetic)."""
    foreach = [g.get("foreach") for g in optimizer.param_groups]
    optimizer.load_state_dict(state)
    for group, flag in zip(optimizer.param_groups, foreach):
        group["foreach"] = flag


def restore(ck: Checkpoint, optimizer: Any, rng: np.random.Generator | None = None, rng_streams: bool = True) -> None:
    """Put back what a fit resumed from ``ck`` continues with: the optimizer state and, with
    ``rng_streams``, torch's global RNG and ``rng`` as saved (``numpy_rng`` in the metadata;
    left as they are where the checkpoint has none)."""
    if isinstance(optimizer, torch.optim.Optimizer):
        load_optimizer_state(optimizer, ck.optimizer_state)
    else:
        optimizer.load_state_dict(ck.optimizer_state)
    if not rng_streams:
        return
    if ck.rng_state is not None:
        torch.set_rng_state(ck.rng_state)
    numpy_rng = getattr(ck.meta, "numpy_rng", None)
    if rng is not None and numpy_rng is not None:
        rng.bit_generator.state = numpy_rng


def open_tensorboard(logdir: str | Path | None):
    """A TensorBoard ``SummaryWriter`` on ``logdir`` (None: none); needs the extra."""
    if logdir is None:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise MissingExtraError("--tensorboard", "tensorboard") from None
    return SummaryWriter(str(logdir))


class TrainingLog:
    """The records of the checkpoint ``out`` in ``metrics.jsonl`` beside it: ``{time,
    checkpoint, **tag, step, **fields}``, and their float values as TensorBoard scalars in
    ``tensorboard``. Opening it drops the records of ``out`` after ``start_step``."""

    def __init__(self, out: Path, start_step: int, tag: Mapping[str, Any], tensorboard: str | Path | None = None):
        self.checkpoint, self.tag = out.name, dict(tag)
        self.writer = open_tensorboard(tensorboard)
        self.metrics = MetricsLog(out.parent / "metrics.jsonl")
        self.metrics.drop_steps_after(out.name, start_step)

    def write(self, step: int, fields: Mapping[str, Any]) -> None:
        line = {"time": time.time(), "checkpoint": self.checkpoint, **self.tag, "step": step, **fields}
        self.metrics.append(line)
        if self.writer is not None:
            for k, v in line.items():
                if isinstance(v, float) and k != "time":
                    self.writer.add_scalar(k, v, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


@dataclass
class Trainer:
    """Runs an ``Algorithm`` on the checkpoint ``out`` from ``start_step`` (the step of the
    checkpoint it ``resumed``, else 0); see the module docstring. ``tag``: the fields that
    name the algorithm in every record (``{"model": "rssm"}``, ``{"algo": "mbac"}``)."""

    out: Path
    start_step: int
    resumed: bool
    log_every: int
    checkpoint_every: int
    tag: Mapping[str, Any]
    tensorboard: str | Path | None = None
    on_step: OnStep | None = None
    seconds: float = 0.0
    writes: bool = True

    def __post_init__(self) -> None:
        self.saved: int | None = self.start_step if self.resumed else None  # the step ``out`` holds of this fit

    def kept(self) -> str:
        """Which checkpoint of this fit is left, for messages."""
        return f"the checkpoint at {self.out} keeps step {self.saved}" if self.saved is not None else "no checkpoint was written"

    def save(self, algo: Algorithm, done: int) -> None:
        save_checkpoint(self.out, *algo.state(done))
        self.saved = done

    def run(self, algo: Algorithm, steps: int, save_if_idle: bool) -> dict[str, float]:
        """Train to ``steps`` in total; the last step's metrics ({} when no step was left to
        take). With no step left the checkpoint is written only where ``save_if_idle`` (a
        fresh fit, or state that changed on resume). Closes the log and ``algo`` however it
        ends; ``seconds`` is the time it took."""
        last: dict[str, float] = {}
        log = TrainingLog(self.out, self.start_step, self.tag, self.tensorboard) if self.writes else None
        t0 = window_t0 = time.perf_counter()
        window_start = self.start_step
        try:
            for step in range(self.start_step, steps):
                try:
                    last = algo.step(step)
                except Diverged as e:
                    raise LssmError(e.message(step, self.kept())) from None
                done = step + 1
                if self.on_step is not None:
                    self.on_step(done, last)
                if log is not None and (done % self.log_every == 0 or done == steps):
                    now = time.perf_counter()
                    rate = (done - window_start) / max(now - window_t0, 1e-9)
                    log.write(done, algo.record(done, last, rate))
                    window_t0, window_start = time.perf_counter(), done
                if self.writes and (done % self.checkpoint_every == 0 or done == steps):
                    self.save(algo, done)
            if steps <= self.start_step and save_if_idle and self.writes:
                self.save(algo, self.start_step)
        finally:
            self.seconds = time.perf_counter() - t0
            if log is not None:
                log.close()
            algo.close()
        return last
