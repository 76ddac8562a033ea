"""Hyperparameter sweeps with Optuna (``lssm sweep``): each trial samples ``--set`` values,
runs the stage commands in subprocesses (``fit-model``, optionally ``fit-policy``, then
``evaluate --json``) and scores one figure of the evaluation.

The study lives in the sweep folder as Optuna's journal file (``journal.log``; no server),
so a sweep killed at any moment continues when rerun: trials it left running are marked
failed (``interrupted``) and their parameters queued again, and the rerun takes only the
trials still missing. While ``fit-model`` runs, the ``prune`` metric of its
``metrics.jsonl`` is reported to Optuna as the intermediate value, and a trial the pruner
stops is killed. ``best-model.yaml`` (and ``best-policy.yaml`` with a policy stage) holds
the best trial's resolved settings, ready for ``--config``. On Ray (``ray=ADDRESS``) each stage
command runs as a Ray task of one CPU; the driver alone talks to Optuna and writes the journal.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

from lssm_cli.errors import LssmError, MissingExtraError, UsageError
from lssm_cli.outputs import write_atomic

STUDY = "lssm-sweep"
JOURNAL = "journal.log"
SECTIONS = {"fit-model": ("model", "train"), "fit-policy": ("mbac",), "evaluate": ("planner",)}
"""The ``--set`` sections each stage takes: a trial's value of ``mbac.horizon`` goes to
``fit-policy``, of ``model.z_dim`` to ``fit-model``."""


class Param(BaseModel):
    """One dimension of the search space: a range (``low``, ``high``; integers where both
    are, ``log`` scale, ``step``) or ``choices``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    low: int | float | None = Field(None, description="Lower bound of a range (both bounds written as integers, 0 not 0.0: an int range).")
    high: int | float | None = Field(None, description="Upper bound of a range (inclusive).")
    log: bool = Field(False, description="Sample the range on a log scale.")
    step: int | float | None = Field(None, description="Step of the range (none: continuous for floats, 1 for ints).")
    choices: list[Any] | None = Field(None, description="Values to choose from, instead of a range.")

    @model_validator(mode="after")
    def _range_or_choices(self) -> "Param":
        if (self.choices is None) == (self.low is None or self.high is None):
            raise ValueError("give either low and high or choices")
        if self.choices is None and self.high < self.low:
            raise ValueError(f"high ({self.high}) is below low ({self.low})")
        return self


class Prune(BaseModel):
    """Pruning on ``fit-model``'s intermediate records (Optuna's median pruner)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    metric: str = Field(description="Field of fit-model's metrics.jsonl records reported as the intermediate value (val_recon, val_elbo, ...).")
    negate: bool = Field(False, description="Report minus the metric (for one that improves the other way than the objective, e.g. val_elbo under direction minimize).")
    warmup_steps: int = Field(0, ge=0, description="Training steps before a trial may be pruned.")
    startup_trials: int = Field(2, ge=0, description="Trials finished before any is pruned.")


class SweepConfig(BaseModel):
    """A sweep file (YAML, TOML or JSON). Paths in the stage arguments are relative to the
    file's folder, where the stages run."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    fit_model: list[str] | str = Field(description="fit-model's arguments (the datasets, --steps, --model, --set ...); the sweep adds --out TRIAL/model.ckpt, --quiet and the trial's model.* and train.* values.")
    fit_policy: list[str] | str | None = Field(None, description="fit-policy's arguments (--data, --steps, ...), none: no policy stage; the sweep adds TRIAL/model.ckpt, --out TRIAL/policy.ckpt, --quiet and the trial's mbac.* values.")
    evaluate: list[str] | str = Field(description="evaluate's arguments (--data val.h5, or --env ... --episodes N for a policy); the sweep adds the checkpoint (the policy's where there is a policy stage, else the model's), --json and the trial's planner.* values.")
    space: dict[str, Param] = Field(description="The search space: a --set path (model.z_dim, train.lr, mbac.horizon) per dimension.")
    objective: str = Field(description="The figure of evaluate --json to optimise, as a dotted path (model.mse.10, success_rate).")
    direction: Literal["minimize", "maximize"] = Field("minimize", description="Minimise or maximise the objective.")
    prune: Prune | None = Field(None, description="Pruning on fit-model's metrics (none: no pruning).")
    seed: int = Field(0, ge=0, description="Seed of the sampler (Optuna's TPE).")

    def inputs(self, root: Path) -> list[Path]:
        """The files the stages read: the arguments that name an existing path (from ``root``)."""
        args = _args(self.fit_model) + _args(self.fit_policy) + _args(self.evaluate)
        return [root / a for a in args if not a.startswith("-") and (root / a).exists()]

    @model_validator(mode="after")
    def _known_sections(self) -> "SweepConfig":
        stages = {"fit-model", "evaluate", *(("fit-policy",) if self.fit_policy is not None else ())}
        known = {s for stage in stages for s in SECTIONS[stage]}
        for path in self.space:
            if path.split(".")[0] not in known or "." not in path:
                raise ValueError(f"space: {path!r} is no setting of the stages ({', '.join(sorted(known))}.FIELD)")
        return self


def _args(value: list[str] | str | None) -> list[str]:
    return shlex.split(value) if isinstance(value, str) else list(value or [])


def _text(value: Any) -> str:
    """A value as ``--set`` reads it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return json.dumps(value) if isinstance(value, (list, dict)) else str(value)


def stages(config: SweepConfig, trial_dir: Path, values: dict[str, Any]) -> list[tuple[str, list[str]]]:
    """The trial's commands (name, ``lssm`` arguments) with its values as ``--set``."""
    def sets(stage: str) -> list[str]:
        return [x for path, v in values.items() if path.split(".")[0] in SECTIONS[stage]
                for x in ("--set", f"{path}={_text(v)}")]

    model, policy = trial_dir / "model.ckpt", trial_dir / "policy.ckpt"
    out = [("fit-model", [*_args(config.fit_model), "--out", str(model), "--quiet", *sets("fit-model")])]
    if config.fit_policy is not None:
        out.append(("fit-policy", [str(model), *_args(config.fit_policy), "--out", str(policy), "--quiet", *sets("fit-policy")]))
    target = policy if config.fit_policy is not None else model
    out.append(("evaluate", [str(target), *_args(config.evaluate), "--json", *sets("evaluate")]))
    return out


def figure(doc: Any, path: str) -> float:
    """The number at the dotted ``path`` of a JSON document (list items by index)."""
    node = doc
    for key in path.split("."):
        if isinstance(node, list) and key.lstrip("-").isdigit() and -len(node) <= int(key) < len(node):
            node = node[int(key)]
        elif isinstance(node, dict) and key in node:
            node = node[key]
        else:
            raise LssmError(f"objective {path!r}: evaluate --json has no {key!r} there")
    if node is None:  # a NaN or infinite figure (written as null): the trial fails
        return math.nan
    if isinstance(node, bool) or not isinstance(node, (int, float)):
        raise LssmError(f"objective {path!r}: evaluate --json holds {node!r} there, not a number")
    return float(node)


class StageFailed(Exception):
    """A stage command exited with an error (the trial fails, the sweep goes on)."""


LAUNCH = """import ctypes, os, runpy, signal, sys
try:  # Linux: SIGKILL when the driver dies (PR_SET_PDEATHSIG); then make sure it has not yet
    ctypes.CDLL(None).prctl(1, signal.SIGKILL)
except (OSError, AttributeError):
    pass
if os.getppid() != int(sys.argv[1]):
    sys.exit(137)
kind, program, sys.argv = sys.argv[2], sys.argv[3], ["lssm", *sys.argv[4:]]
runpy.run_module(program, run_name="__main__") if kind == "-m" else runpy.run_path(program, run_name="__main__")
"""
PROGRAM = ("-m", "lssm_cli")
"""What a stage runs: ``("-m", MODULE)`` or ``("-", SCRIPT)`` (the tests' stand-in for lssm)."""


def lssm_command(*args: str, program: tuple[str, str] | None = None) -> list[str]:
    """The command line of ``lssm ARGS`` as a stage runs it: ``python -c LAUNCH PID PROGRAM
    ARGS``, so that no stage outlives a killed driver (or Ray worker: the process it runs in)."""
    return [sys.executable, "-c", LAUNCH, str(os.getpid()), *(program or PROGRAM), *args]


def _last_line(path: Path) -> str:
    lines = path.read_text().strip().splitlines() if path.exists() else []
    return lines[-1] if lines else ""


def run_stage(program: tuple[str, str], name: str, args: list[str], cwd: str, trial_dir: str) -> tuple[int, str, str]:
    """One stage command on a Ray worker (the body of the sweep's Ray task): its exit code,
    stdout and the last line of its stderr, which go to ``TRIAL/NAME.out`` and ``NAME.log``
    as locally. A killed task takes its stage with it."""
    log, out_path = Path(trial_dir) / f"{name}.log", Path(trial_dir) / f"{name}.out"
    with open(log, "w") as err, open(out_path, "w+") as out:
        code = subprocess.run(lssm_command(name, *args, program=program), cwd=cwd, stdout=out, stderr=err,
                              stdin=subprocess.DEVNULL).returncode
        out.seek(0)
        stdout = out.read()
    return code, stdout, _last_line(log)


def _optuna():
    try:
        import optuna
    except ImportError:
        raise MissingExtraError("lssm sweep", "sweep") from None
    return optuna


class Sweep:
    """The sweep ``config`` (read from the folder ``root``) in the folder ``out``; ``on_trial``
    hears of each finished trial (its number, state name, value and a failed stage's error)."""

    def __init__(self, config: SweepConfig, root: Path, out: Path, on_trial: Callable[[int, str, float | None, str | None], None] | None = None):
        self.config, self.root, self.out, self.on_trial = config, root, out, on_trial
        self._ray: Any = None  # (ray, the stage task) while run(ray=...) runs
        optuna = _optuna()
        from optuna.storages import JournalStorage
        from optuna.storages.journal import JournalFileBackend

        optuna.logging.set_verbosity(optuna.logging.ERROR)  # a failed trial is one line of ours
        out.mkdir(parents=True, exist_ok=True)
        storage = JournalStorage(JournalFileBackend(str(out / JOURNAL)))
        prune = config.prune
        pruner = (optuna.pruners.MedianPruner(n_startup_trials=prune.startup_trials, n_warmup_steps=prune.warmup_steps)
                  if prune else optuna.pruners.NopPruner())
        self.study = optuna.create_study(study_name=STUDY, storage=storage, direction=config.direction,
                                         pruner=pruner, load_if_exists=True)
        self.optuna = optuna
        recorded = out / "sweep.json"
        if not recorded.exists():
            write_atomic(recorded, json.dumps(config.model_dump(mode="json"), indent=2) + "\n")

    def recover(self) -> int:
        """Trials an interrupted driver left (running when it was killed, or stopped by
        Ctrl-C or SIGTERM): marked failed (``interrupted``) and queued again with the same
        values, once. Returns how many."""
        states, storage = self.optuna.trial.TrialState, self.study._storage
        requeued = list(self.study.user_attrs.get("requeued", []))
        left = [t for t in self.study.get_trials(deepcopy=False)
                if (t.state == states.RUNNING or (t.state == states.FAIL and t.user_attrs.get("interrupted")))
                and t.number not in requeued]
        for t in left:
            if t.state == states.RUNNING:
                storage.set_trial_user_attr(t._trial_id, "interrupted", True)
                storage.set_trial_state_values(t._trial_id, states.FAIL)
            if t.params:
                self.study.enqueue_trial(t.params, skip_if_exists=False)
            requeued.append(t.number)
        if left:
            self.study.set_user_attr("requeued", requeued)
        return len(left)

    def finished(self) -> list[Any]:
        """The trials that count: completed, pruned, or failed by a stage (not interrupted)."""
        states = self.optuna.trial.TrialState
        return [t for t in self.study.get_trials(deepcopy=False)
                if t.state in (states.COMPLETE, states.PRUNED)
                or (t.state == states.FAIL and not t.user_attrs.get("interrupted"))]

    def run(self, trials: int, parallel: int | None = None, ray: str | None = None) -> int:
        """Run trials until ``trials`` have finished (resumed ones included), ``parallel`` at
        once (default 1; on Ray the CPUs it offers); returns how many ran now. ``ray``: run
        the stages as Ray tasks on the instance at that address (``local``, ``auto``,
        ``HOST:PORT``; see ``ray_connect``), or on one already initialised; on a cluster the
        sweep folder and the stages' files must be at the same paths on every node (a shared
        file system). Needs the ``ray`` extra."""
        if ray is None:
            return self._run(trials, parallel or 1)
        from lssm_cli.run.collect import ray_session

        with ray_session(ray):
            import ray as ray_module

            # no retries: a stage that lost its worker fails its trial, it does not start over
            self._ray = ray_module, ray_module.remote(num_cpus=1, max_retries=0)(run_stage)
            try:
                return self._run(trials, parallel or max(int(ray_module.available_resources().get("CPU", 1)), 1))
            finally:
                self._ray = None

    def _run(self, trials: int, parallel: int) -> int:
        self.recover()
        todo = max(trials - len(self.finished()), 0)
        if todo:
            # a resumed sweep draws on from another seed: its sampler does not repeat the first run's draws
            self.study.sampler = self.optuna.samplers.TPESampler(seed=self.config.seed + len(self.study.trials))
            self.study.optimize(self._trial, n_trials=todo, n_jobs=parallel, catch=(StageFailed,), gc_after_trial=False)
        self.write_best()
        return todo

    def _suggest(self, trial: Any) -> dict[str, Any]:
        values = {}
        for path, p in self.config.space.items():
            if p.choices is not None:
                values[path] = trial.suggest_categorical(path, p.choices)
            elif isinstance(p.low, int) and isinstance(p.high, int) and (p.step is None or isinstance(p.step, int)):
                values[path] = trial.suggest_int(path, int(p.low), int(p.high), step=int(p.step or 1), log=p.log)
            else:
                values[path] = trial.suggest_float(path, p.low, p.high, step=p.step, log=p.log)
        return values

    def _trial(self, trial: Any) -> float:
        trial_dir = self.out / f"trial-{trial.number:04d}"
        state, value, error = "fail", None, None
        try:
            values = self._suggest(trial)
            if trial_dir.exists():
                shutil.rmtree(trial_dir)
            trial_dir.mkdir()
            for name, args in stages(self.config, trial_dir, values):
                stdout = self._stage(trial, trial_dir, name, args)
            value = figure(json.loads(stdout), self.config.objective)
            state = "complete"
            return value
        except self.optuna.TrialPruned:
            state = "pruned"
            raise
        except StageFailed as e:
            error = str(e)
            trial.set_user_attr("error", error)
            raise
        except BaseException:  # a kill of the driver: the rerun repeats this trial
            trial.set_user_attr("interrupted", True)
            state = "interrupted"
            raise
        finally:
            if self.on_trial is not None and state != "interrupted":
                self.on_trial(trial.number, state, value, error)

    def _stage(self, trial: Any, trial_dir: Path, name: str, args: list[str]) -> str:
        """Run one stage (here, or as a Ray task); its stdout. Reports the fit's metrics and
        kills it when pruned."""
        if self._ray is not None:
            return self._ray_stage(trial, trial_dir, name, args)
        log = trial_dir / f"{name}.log"
        with open(log, "w") as err, open(trial_dir / f"{name}.out", "w+") as out:
            proc = subprocess.Popen(lssm_command(name, *args), cwd=self.root, stdout=out, stderr=err,
                                    stdin=subprocess.DEVNULL)
            try:
                reported = 0
                while proc.poll() is None:
                    time.sleep(0.2)
                    reported = self._check_pruning(trial, trial_dir, name, reported)
                self._check_pruning(trial, trial_dir, name, reported)  # records the polls did not see
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            out.seek(0)
            stdout = out.read()
        if proc.returncode != 0:
            raise StageFailed(f"{name} exited {proc.returncode}: {_last_line(log)}")
        return stdout

    def _ray_stage(self, trial: Any, trial_dir: Path, name: str, args: list[str]) -> str:
        ray, task = self._ray
        ref = task.remote(PROGRAM, name, args, str(self.root), str(trial_dir))
        done = False
        try:
            reported = 0
            while not ray.wait([ref], timeout=0.2)[0]:
                reported = self._check_pruning(trial, trial_dir, name, reported)
            done = True
            try:
                code, stdout, last = ray.get(ref)
            except ray.exceptions.RayError as e:  # the worker died, or the task could not run
                raise StageFailed(f"{name}: the Ray task failed: {' '.join(str(e).split())[:200]}") from None
            self._check_pruning(trial, trial_dir, name, reported)
        finally:
            if not done:
                ray.cancel(ref, force=True)  # kills the worker and with it the stage
        if code != 0:
            raise StageFailed(f"{name} exited {code}: {last}")
        return stdout

    def _check_pruning(self, trial: Any, trial_dir: Path, name: str, reported: int) -> int:
        """While fit-model runs: report its new metrics; TrialPruned where Optuna says so."""
        if name != "fit-model" or self.config.prune is None:
            return reported
        reported = self._report(trial, trial_dir / "metrics.jsonl", reported)
        if trial.should_prune():
            raise self.optuna.TrialPruned()
        return reported

    def _report(self, trial: Any, metrics: Path, seen: int) -> int:
        """Report the records of ``metrics`` after the first ``seen`` lines; the lines read."""
        if not metrics.exists():
            return seen
        text = metrics.read_text()
        lines = text.splitlines()
        complete = lines if text.endswith("\n") else lines[:-1]  # the last may be half-written
        prune = self.config.prune
        for line in complete[seen:]:
            record = json.loads(line)
            if isinstance(record.get(prune.metric), (int, float)):
                trial.report(-record[prune.metric] if prune.negate else record[prune.metric], int(record["step"]))
        return max(seen, len(complete))

    def best(self) -> Any | None:
        done = [t for t in self.study.get_trials(deepcopy=False, states=(self.optuna.trial.TrialState.COMPLETE,))]
        return self.study.best_trial if done else None

    def write_best(self) -> dict[str, Any] | None:
        """``best.json`` (trial, value, values) and the best trial's resolved settings as
        ``best-model.yaml`` (and ``best-policy.yaml``), each ready for ``--config``."""
        best = self.best()
        if best is None:
            return None
        trial_dir = self.out / f"trial-{best.number:04d}"
        written = {}
        for name, args in stages(self.config, trial_dir, best.params)[:-1]:
            resolved = self._resolved(name, args)
            if name == "fit-model":
                config = {"model": resolved["kind"], "preset": resolved["preset"], "params": resolved["model"],
                          "train": resolved["train"]}
            else:
                config = resolved["mbac"]
            path = self.out / ("best-model.yaml" if name == "fit-model" else "best-policy.yaml")
            write_atomic(path, yaml.safe_dump(config, sort_keys=False))
            written[name] = str(path)
        summary = {"trial": best.number, "value": best.value, "params": best.params, "configs": written}
        write_atomic(self.out / "best.json", json.dumps(summary, indent=2) + "\n")
        return summary

    def _resolved(self, name: str, args: list[str]) -> dict[str, Any]:
        """The settings the stage ran with (its ``--print-config --json``)."""
        args = [a for a in args if a != "--quiet"]
        res = subprocess.run(lssm_command(name, *args, "--print-config", "--json"), cwd=self.root,
                             capture_output=True, text=True, stdin=subprocess.DEVNULL)
        if res.returncode != 0:
            lines = res.stderr.strip().splitlines()
            raise LssmError(f"{name} --print-config failed: {lines[-1] if lines else res.returncode}")
        return json.loads(res.stdout)


def summary(sweep: Sweep) -> dict[str, Any]:
    """The sweep's figures for ``--json``."""
    counts: dict[str, int] = {}
    for t in sweep.study.get_trials(deepcopy=False):
        key = "interrupted" if t.user_attrs.get("interrupted") else t.state.name.lower()
        counts[key] = counts.get(key, 0) + 1
    best = sweep.best()
    return {"out": str(sweep.out), "trials": len(sweep.finished()), "states": counts,
            "best": None if best is None else {"trial": best.number, "value": best.value, "params": best.params}}


def check_sweep_folder(out: Path) -> None:
    """``--overwrite`` removes only a sweep folder (one with ``sweep.json`` or the journal) or an empty one."""
    if out.is_dir() and any(out.iterdir()) and not ((out / "sweep.json").exists() or (out / JOURNAL).exists()):
        raise UsageError(f"{out}: not a sweep folder (no sweep.json); --overwrite removes only a sweep's folder")


def check_resumable(config: SweepConfig, out: Path) -> None:
    """A sweep folder continues only the sweep it was started with (``sweep.json``)."""
    recorded = out / "sweep.json"
    if recorded.exists() and json.loads(recorded.read_text()) != config.model_dump(mode="json"):
        raise UsageError(f"{out}: holds a sweep of another config ({recorded}); pass a new --out or --overwrite")
