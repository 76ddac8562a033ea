"""The exploration loop (Algorithm 2: one long rollout, no episodes) and its HDF5 record.

Layout of a run file (format ``lssm-explore``, version 1; see docs/explore.md)::

    /  attrs: format, format_version, config (JSON), layout (text), layout_path, env_name,
              action_names (JSON), completed_steps, complete, seconds, created_at,
              updated_at, lssm_version, rng_state (JSON), env_state, plus every config
              field as its own attribute (criterion, horizon, steps, seed, samples, ...)
    states (N,)  next_states (N,)  actions (N,)  resets (N,)     one row per step
    visits (S,)                          state before each step, the start counted
    counts (S, A, S)                     learned transition counts of the forward model
    scores (D, K)  decision_steps (D,)  choices (D,)  candidates (K, L)
    cells (S, 2)  lava (S,)  noise (S, A)  successor (S, A)
    explorer/...                         resumable explorer state (EG: empowerment cache)
    plan (P,)                            actions still to execute of the last decision
    reference_ig/visits (S,)             lava maps: the information-gain run of figure 4.2f

The file is only ever replaced by an atomic rename of a complete file: periodically while
running, at the end, and when the loop is interrupted (KeyboardInterrupt, the CLI's
SIGTERM exception, or any error), so an interrupted run keeps every finished step and can
be resumed exactly (the RNG state, environment state and explorer caches are stored as of
the start of the first unfinished step).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import h5py
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from lssm_cli._version import __version__
from lssm_cli.config.loader import format_validation_error
from lssm_cli.data.store import SEED_MAX
from lssm_cli.errors import DatasetError, UsageError
from lssm_cli.explore.empowerment import BA_MAX_ITER, BA_TOL
from lssm_cli.explore.explorers import CRITERIA, make_explorer
from lssm_cli.explore.grid import GridEnv, GridWorld, parse_grid
from lssm_cli.explore.model import DEFAULT_ALPHA, DirichletModel
from lssm_cli.outputs import output_lock, remove_stale_temps

FORMAT_NAME = "lssm-explore"
FORMAT_VERSION = 1
STOCHASTIC_SAMPLES = 10
"""Outcomes sampled per tried action in stochastic worlds (section 4.3)."""


class ExploreConfig(BaseModel):
    """Settings of one exploration run (the ``explorer`` section of ``lssm explore``)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    criterion: str = Field("eg", description="eg (empowerment gain), ig (information gain), novelty or surprise.")
    horizon: int = Field(1, ge=1, description="Empowerment horizon T (eg only).")
    steps: int = Field(50_000, ge=1, le=10_000_000, description="Steps of the single rollout (thesis: 50,000; chain 10,000).")
    seed: int = Field(0, ge=0, le=SEED_MAX, description="Seed of the one RNG behind every random draw (noise, resets).")
    samples: Optional[int] = Field(None, ge=1, le=10_000, description="Outcomes sampled per tried action. Default: 10 in stochastic layouts, 1 in deterministic ones.")
    sequences: bool = Field(False, description="EG over whole action sequences of length T (appendix A.3.4); costs A^T models per decision.")
    alpha: float = Field(DEFAULT_ALPHA, gt=0, description="Dirichlet prior concentration of the forward model.")
    ba_tol: float = Field(BA_TOL, gt=0, description="Blahut-Arimoto stopping rule: the bound on the capacity's error.")
    ba_max_iter: int = Field(BA_MAX_ITER, ge=1, description="Blahut-Arimoto stopping rule: the most iterations.")
    warm_start: bool = Field(False, description="EG: start Blahut-Arimoto from earlier solutions instead of the uniform input (much faster; values differ within the stopping rule's error).")

    @field_validator("criterion")
    @classmethod
    def _known(cls, v: str) -> str:
        if v not in CRITERIA:
            raise ValueError(f"unknown criterion {v!r} (known: {', '.join(CRITERIA)})")
        return v

    @model_validator(mode="after")
    def _eg_only(self) -> "ExploreConfig":
        for name in ("sequences", "warm_start"):
            if getattr(self, name) and self.criterion != "eg":
                raise ValueError(f"{name} applies to criterion eg only")
        return self

    @classmethod
    def of(cls, **values: Any) -> "ExploreConfig":
        """``ExploreConfig(**values)`` with a usage error naming the first bad setting."""
        try:
            return cls(**values)
        except ValidationError as e:
            raise UsageError(f"explorer: {format_validation_error(e)}") from None

    def resolved_samples(self, world: GridWorld) -> int:
        if self.samples is not None:
            return int(self.samples)
        return 1 if world.deterministic else STOCHASTIC_SAMPLES

    def identity(self) -> dict[str, Any]:
        """The fields a resumed run must share with the file it continues (all but steps)."""
        return self.model_dump(exclude={"steps"})


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


@dataclass
class _Snapshot:
    """Everything outside the step records, as of the start of the next step to run."""

    rng_state: dict
    env_state: int
    explorer: dict[str, np.ndarray]
    plan: list[int]


class ExplorationRun:
    """The state of one exploration run; ``advance`` runs steps, ``save`` writes the file.

    Args:
        world: the layout.
        config: the settings.
        layout_path: where the layout was read from (recorded only).
    """

    def __init__(self, world: GridWorld, config: ExploreConfig, layout_path: str = ""):
        self.world, self.config, self.layout_path = world, config, str(layout_path)
        s_n, a_n = world.num_states, world.num_actions
        self.samples = config.resolved_samples(world)
        self.rng = np.random.default_rng(config.seed)
        self.env = GridEnv(world, self.rng)
        self.model = DirichletModel(s_n, a_n, config.alpha)
        self.visits = np.zeros(s_n, dtype=np.int64)
        self.explorer = make_explorer(
            config.criterion, world, self.env, self.model, self.visits, self.samples,
            horizon=config.horizon, sequences=config.sequences, tol=config.ba_tol, max_iter=config.ba_max_iter,
            warm_start=config.warm_start,
        )
        n, k = config.steps, len(self.explorer.candidates)
        self.states = np.zeros(n, dtype=np.int32)
        self.next_states = np.zeros(n, dtype=np.int32)
        self.actions = np.zeros(n, dtype=np.int16)
        self.resets = np.zeros(n, dtype=bool)
        self.scores = np.zeros((n, k))
        self.decision_steps = np.zeros(n, dtype=np.int64)
        self.choices = np.zeros(n, dtype=np.int64)
        self.decisions = 0
        self.t = 0
        self.plan: list[int] = []
        self.seconds = 0.0
        self.created_at = _now()
        self.reference_ig_visits: Optional[np.ndarray] = None
        self._snap = self._snapshot()

    @property
    def complete(self) -> bool:
        return self.t >= self.config.steps

    def _snapshot(self) -> _Snapshot:
        return _Snapshot(self.rng.bit_generator.state, self.env.state, self.explorer.state_arrays(), list(self.plan))

    def extend(self, steps: int) -> None:
        """Raise the step budget to ``steps`` (a resumed run asked to go further)."""
        if steps < self.t:
            raise UsageError(f"--steps {steps} is below the {self.t} steps the file already holds")
        grow = steps - len(self.states)
        if grow > 0:
            pad = lambda a: np.concatenate([a, np.zeros((grow,) + a.shape[1:], dtype=a.dtype)])  # noqa: E731
            for name in ("states", "next_states", "actions", "resets", "scores", "decision_steps", "choices"):
                setattr(self, name, pad(getattr(self, name)))
        if steps != self.config.steps:
            self.reference_ig_visits = None  # the reference must match the step count
        self.config = self.config.model_copy(update={"steps": int(steps)})

    def advance(
        self,
        on_progress: Callable[[int, int, float], None] | None = None,
        checkpoint: Callable[[], None] | None = None,
        checkpoint_every: float = 300.0,
        progress_every: float = 0.2,
    ) -> None:
        """Run the remaining steps. ``on_progress(done, total, steps_per_s)`` is called every
        ``progress_every`` seconds and at the end; ``checkpoint()`` every
        ``checkpoint_every`` seconds (it should call ``save``)."""
        env, model, ex = self.env, self.model, self.explorer
        total = self.config.steps
        start_t, t0 = self.t, time.perf_counter()
        last_progress = last_ckpt = t0
        seconds0 = self.seconds
        try:
            while self.t < total:
                t = self.t
                s = env.state
                self.visits[s] += 1  # a visit is the state before a step, counted before deciding
                decided = not self.plan
                if decided:
                    dec = ex.decide(s)
                    d = self.decisions
                    self.scores[d], self.decision_steps[d], self.choices[d] = dec.scores, t, dec.choice
                    plan = list(dec.plan)
                else:
                    plan = list(self.plan)
                a = plan.pop(0)
                s2, reset = env.step(a)
                # commit: from here on the step is only recorded
                model.update(s, a, s2)
                ex.observed(s, a, s2)
                self.states[t], self.actions[t], self.next_states[t], self.resets[t] = s, a, s2, reset
                self.decisions += decided
                self.plan = [] if reset else plan
                self.t = t + 1
                self._snap = self._snapshot()
                now = time.perf_counter()
                self.seconds = seconds0 + (now - t0)
                if on_progress is not None and now - last_progress >= progress_every:
                    last_progress = now
                    on_progress(self.t, total, (self.t - start_t) / max(now - t0, 1e-9))
                if checkpoint is not None and now - last_ckpt >= checkpoint_every:
                    checkpoint()
                    last_ckpt = time.perf_counter()
        except BaseException:
            self._resync()  # drop the half-done step, so the object stays consistent
            raise
        finally:
            self.seconds = seconds0 + (time.perf_counter() - t0)
        if on_progress is not None:
            on_progress(self.t, total, (self.t - start_t) / max(self.seconds - seconds0, 1e-9))

    def _resync(self) -> None:
        """Rebuild model, visits, RNG, env and explorer state from the finished steps."""
        self.model.set_counts(self.counts())
        self.visits[:] = self.visit_counts()
        snap = self._snap
        self.rng.bit_generator.state = snap.rng_state
        self.env.state = snap.env_state
        self.explorer.load_state_arrays(snap.explorer)
        self.plan = list(snap.plan)

    # -- results ---------------------------------------------------------------------
    def counts(self) -> np.ndarray:
        """Learned transition counts of the finished steps, (S, A, S)."""
        s_n, a_n = self.world.num_states, self.world.num_actions
        c = np.zeros(s_n * a_n * s_n, dtype=np.int64)
        t = self.t
        np.add.at(c, (self.states[:t].astype(np.int64) * a_n + self.actions[:t]) * s_n + self.next_states[:t], 1)
        return c.reshape(s_n, a_n, s_n)

    def visit_counts(self) -> np.ndarray:
        return np.bincount(self.states[: self.t], minlength=self.world.num_states).astype(np.int64)

    def action_counts(self) -> np.ndarray:
        return np.bincount(self.actions[: self.t], minlength=self.world.num_actions).astype(np.int64)

    def steps_per_second(self) -> float:
        return self.t / self.seconds if self.seconds > 0 else 0.0

    # -- file ------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write the run atomically (temporary file in the same directory, then rename)."""
        path = Path(path)
        remove_stale_temps(path)  # of a run killed mid-save
        tmp = path.parent / f".{path.name}.{os.getpid()}.tmp"
        snap = self._snap
        d = self.decisions
        try:
            with h5py.File(tmp, "w") as f:
                a = f.attrs
                a["format"] = FORMAT_NAME
                a["format_version"] = FORMAT_VERSION
                a["config"] = json.dumps(self.config.model_dump(), sort_keys=True)
                for k, v in self.config.model_dump().items():
                    a[k] = -1 if v is None else v
                a["samples_used"] = self.samples
                a["log_base"] = "e"
                a["layout"] = self.world.source
                a["layout_path"] = self.layout_path
                a["env_name"] = self.world.name
                a["action_names"] = json.dumps(list(self.world.actions))
                a["completed_steps"] = self.t
                a["complete"] = self.complete
                a["seconds"] = self.seconds
                a["steps_per_s"] = self.steps_per_second()
                a["created_at"] = self.created_at
                a["updated_at"] = _now()
                a["lssm_version"] = __version__
                a["rng_state"] = json.dumps(snap.rng_state)
                a["env_state"] = snap.env_state
                t = self.t
                f["states"] = self.states[:t]
                f["next_states"] = self.next_states[:t]
                f["actions"] = self.actions[:t]
                f["resets"] = self.resets[:t]
                f["visits"] = self.visit_counts()
                f["counts"] = self.counts()
                f["scores"] = self.scores[:d]
                f["decision_steps"] = self.decision_steps[:d]
                f["choices"] = self.choices[:d]
                f["candidates"] = self.explorer.candidates.astype(np.int16)
                f["plan"] = np.asarray(snap.plan, dtype=np.int16)
                f["cells"] = self.world.cells
                f["lava"] = self.world.lava
                f["noise"] = self.world.noise
                f["successor"] = self.world.successor
                g = f.create_group("explorer")
                for k, v in snap.explorer.items():
                    g[k] = v
                if self.reference_ig_visits is not None:
                    r = f.create_group("reference_ig")
                    r["visits"] = self.reference_ig_visits
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path) -> "ExplorationRun":
        """Rebuild a run from its file, ready to ``advance`` where it stopped."""
        path = Path(path)
        f = _open(path)
        with f:
            a = f.attrs
            try:
                cfg = json.loads(a["config"])
                world = parse_grid(str(a["layout"]), name=str(a["env_name"]), where=f"{path} (stored layout)")
                run = cls(world, ExploreConfig(**cfg), layout_path=str(a["layout_path"]))
                t = int(a["completed_steps"])
                d = len(f["decision_steps"])
                for name in ("states", "next_states", "actions", "resets"):
                    getattr(run, name)[:t] = f[name][()]
                run.scores[:d], run.decision_steps[:d], run.choices[:d] = f["scores"][()], f["decision_steps"][()], f["choices"][()]
                run.t, run.decisions = t, d
                run.seconds = float(a["seconds"])
                run.created_at = str(a["created_at"])
                run.rng.bit_generator.state = json.loads(a["rng_state"])
                run.env.state = int(a["env_state"])
                run.plan = [int(x) for x in f["plan"][()]]
                run.explorer.load_state_arrays({k: f["explorer"][k][()] for k in f["explorer"]})
                if "reference_ig" in f:
                    run.reference_ig_visits = f["reference_ig/visits"][()]
            except (KeyError, ValueError, TypeError) as e:
                raise DatasetError(f"{path}: damaged exploration run: {e}") from None
        run._snap = run._snapshot()
        run._resync()
        return run

    def reference_information_gain(
        self, on_progress: Callable[[int, int, float], None] | None = None
    ) -> np.ndarray:
        """Visits of an information-gain run with the same seed and steps (figure 4.2f's
        reference); kept in ``reference_ig_visits``."""
        if self.config.criterion == "ig" and not self.config.sequences:
            self.reference_ig_visits = self.visit_counts()
        else:
            cfg = self.config.model_copy(update={"criterion": "ig", "horizon": 1, "sequences": False, "warm_start": False})
            ref = ExplorationRun(self.world, cfg, self.layout_path)
            ref.advance(on_progress=on_progress)
            self.reference_ig_visits = ref.visit_counts()
        return self.reference_ig_visits


def _open(path: Path) -> h5py.File:
    if not path.exists():
        raise DatasetError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file: {e}") from None
    if f.attrs.get("format") != FORMAT_NAME:
        f.close()
        raise DatasetError(f"{path}: not an lssm exploration run (no '{FORMAT_NAME}' format attribute)")
    if int(f.attrs.get("format_version", -1)) > FORMAT_VERSION:
        f.close()
        raise DatasetError(f"{path}: exploration format version is newer than this lssm reads; upgrade lssm")
    return f


def is_run_file(path: str | Path) -> bool:
    """Whether ``path`` is an exploration run file (HDF5 with this format's attribute)."""
    path = Path(path)
    if not path.is_file() or not h5py.is_hdf5(path):
        return False
    with h5py.File(path, "r") as f:
        return f.attrs.get("format") == FORMAT_NAME


def describe_run(path: str | Path) -> dict[str, Any]:
    """``lssm info`` of a run file: layout, progress, versions and the resolved settings
    (``config``, the ``explorer`` section as ``lssm explore --set`` names it)."""
    path = Path(path)
    with _open(path) as f:
        a = f.attrs
        try:
            return {
                "kind": "explore-run", "file": str(path), "format_version": int(a["format_version"]),
                "env": str(a["env_name"]), "layout": str(a["layout_path"]), "completed_steps": int(a["completed_steps"]),
                "complete": bool(a["complete"]), "seconds": float(a["seconds"]), "created_at": str(a["created_at"]),
                "updated_at": str(a["updated_at"]), "lssm_version": str(a["lssm_version"]),
                "config": {"explorer": json.loads(a["config"])},
            }
        except (KeyError, ValueError, TypeError) as e:
            raise DatasetError(f"{path}: damaged exploration run: {e}") from None


def lava_visit_ratio(world: GridWorld, visits: np.ndarray) -> float:
    """Visits of lava cells over visits of all other cells (figure 4.2f before normalising)."""
    lava = int(visits[world.lava].sum())
    other = int(visits[~world.lava].sum())
    return lava / other if other else float("nan")


def summarise(run: ExplorationRun, path: str | Path | None = None) -> dict[str, Any]:
    """The ``--json`` summary of a run."""
    w, cfg = run.world, run.config
    visits = run.visit_counts()
    out: dict[str, Any] = {
        "file": None if path is None else str(path),
        "env": w.name,
        "layout": run.layout_path,
        "criterion": cfg.criterion,
        "horizon": cfg.horizon,
        "sequences": cfg.sequences,
        "seed": cfg.seed,
        "samples": run.samples,
        "steps": cfg.steps,
        "completed_steps": run.t,
        "complete": run.complete,
        "seconds": round(run.seconds, 3),
        "steps_per_s": round(run.steps_per_second(), 1),
        "visits": visits.tolist(),
        "cells": w.cells.tolist(),
        "actions": list(w.actions),
        "action_counts": run.action_counts().tolist(),
        "lava": None,
    }
    if w.has_lava:
        ratio = lava_visit_ratio(w, visits)
        lava: dict[str, Any] = {
            "cells": int(w.lava.sum()),
            "visits": int(visits[w.lava].sum()),
            "visit_ratio": ratio,
            "ig_visit_ratio": None,
            "ratio_vs_ig": None,
        }
        if run.reference_ig_visits is not None:
            ig = lava_visit_ratio(w, run.reference_ig_visits)
            lava["ig_visits"] = run.reference_ig_visits.tolist()
            lava["ig_visit_ratio"] = ig
            lava["ratio_vs_ig"] = ratio / ig if ig else None
        out["lava"] = lava
    return out


def start_or_resume(
    world: GridWorld, config: ExploreConfig, out: Path, resume: bool, layout_path: str = ""
) -> ExplorationRun:
    """A fresh run, or (``resume`` and ``out`` exists) the run stored in ``out``, checked to
    have the same layout and settings and extended to ``config.steps``."""
    if not (resume and out.exists()):
        return ExplorationRun(world, config, layout_path)
    run = ExplorationRun.load(out)
    if run.world.source != world.source:
        raise UsageError(f"{out}: cannot resume: it was run on another layout ({run.layout_path or run.world.name})")
    mine, theirs = config.identity(), run.config.identity()
    if config.samples is None:
        mine["samples"] = theirs["samples"]
    diff = [k for k in mine if mine[k] != theirs[k]]
    if diff:
        what = ", ".join(f"{k}={theirs[k]!r}" for k in diff)
        raise UsageError(f"{out}: cannot resume: the file was run with {what}")
    run.extend(config.steps)
    return run


def read_config(path: str | Path) -> ExploreConfig:
    """The settings stored in a run file."""
    path = Path(path)
    with _open(path) as f:
        try:
            return ExploreConfig(**json.loads(f.attrs["config"]))
        except (KeyError, ValueError, TypeError) as e:
            raise DatasetError(f"{path}: damaged exploration run: {e}") from None


def run_to_file(
    run: ExplorationRun,
    out: str | Path,
    on_progress: Callable[[int, int, float], None] | None = None,
    on_reference_progress: Callable[[int, int, float], None] | None = None,
    checkpoint_every: float = 300.0,
) -> None:
    """Advance ``run`` to its step budget, saving it to ``out`` every ``checkpoint_every``
    seconds, at the end, and when interrupted (then re-raising); lava maps then get the
    information-gain reference of figure 4.2f, saved too."""
    out = Path(out)
    with output_lock(out):
        try:
            run.advance(on_progress=on_progress, checkpoint=lambda: run.save(out), checkpoint_every=checkpoint_every)
        except BaseException:
            run.save(out)
            raise
        run.save(out)
        if run.world.has_lava and run.reference_ig_visits is None:
            run.reference_information_gain(on_reference_progress)
            run.save(out)
