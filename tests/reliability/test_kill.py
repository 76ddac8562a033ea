"""Fault injection (issue 13): SIGKILL every writer at seeded random moments and check that
nothing committed before the kill is lost, that the output still reads, that rerunning the
command finishes the job, and that the finished run leaves no stray files and no repeated
metrics records.

One kill per writer runs by default for ``collect`` (fast); the rest are ``slow``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest

from lssm_cli.data import load_episodes, read_header
from lssm_cli.models.checkpoint import read_checkpoint

ROOT = Path(__file__).resolve().parents[2]
GRID = ROOT / "examples" / "grids" / "empty-room.txt"
ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
LSSM = [sys.executable, "-m", "lssm_cli"]


def _run(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run([*LSSM, *args], env=ENV, capture_output=True, text=True, timeout=300)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def _kill_after(args: list[str], delay: float) -> None:
    """Start ``lssm *args``, SIGKILL it after ``delay`` seconds (or let it end first)."""
    p = subprocess.Popen([*LSSM, *args], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        p.wait(delay)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGKILL)
        p.wait(30)


def _steps_unique(metrics: Path, key: str) -> None:
    if not metrics.exists():
        return
    seen = [json.loads(line)[key] for line in metrics.read_text().splitlines() if key in json.loads(line)]
    assert len(seen) == len(set(seen)), f"repeated {key} records in {metrics.name}: {seen}"


def _no_strays(folder: Path, allowed: set[str]) -> None:
    strays = sorted(p.name for p in folder.iterdir() if p.name not in allowed)
    assert not strays, f"left behind: {strays}"


@dataclass
class Writer:
    """A command to kill: ``prepare`` builds its inputs in a folder and returns the args;
    ``check(folder, finished)`` runs after the kill (``finished`` False: what was committed
    is intact and reads) and after ``rerun`` has finished the job (True: complete, clean)."""

    prepare: Callable[[Path], list[str]]
    rerun: Callable[[Path], list[str]]
    check: Callable[[Path, bool], None]


def _dataset(folder: Path, episodes: int = 3) -> Path:
    out = folder / "d.h5"
    _run("collect", "--env", "point-mass", "-n", str(episodes), "--seed", "0", "--out", str(out), "-q")
    return out


# collect --append: the episodes there before the kill stay, bit for bit
def _actions(d: Path, n: int) -> np.ndarray:
    return np.concatenate([e.actions.ravel() for e in load_episodes(d)[:n]])


def _collect_prepare(folder: Path) -> list[str]:
    d = _dataset(folder)
    np.save(folder.parent / f"{folder.name}-before.npy", _actions(d, 3))
    return ["collect", "--env", "point-mass", "-n", "200", "--seed", "1", "--out", str(d), "--append", "-q"]


def _collect_rerun(folder: Path) -> list[str]:
    return ["collect", "--env", "point-mass", "-n", "1", "--seed", "2", "--out", str(folder / "d.h5"), "--append", "-q"]


def _collect_check(folder: Path, finished: bool) -> None:
    d = folder / "d.h5"
    eps = load_episodes(d)
    assert len(eps) >= 3 + finished and read_header(d).total_episodes == len(eps)
    assert np.array_equal(_actions(d, 3), np.load(folder.parent / f"{folder.name}-before.npy"))
    if finished:
        _no_strays(folder, {"d.h5"})


# fit-model: the last checkpoint reads and --resume goes on from it
def _fit_model_prepare(folder: Path) -> list[str]:
    d = _dataset(folder, 6)
    return ["fit-model", str(d), "--out", str(folder / "m.ckpt"), "--steps", "100000",
            "--set", "train.checkpoint_every=3", "--set", "train.log_every=3", "-q"]


def _resume_model(folder: Path) -> list[str]:
    return ["fit-model", str(folder / "d.h5"), "--out", str(folder / "m.ckpt"), "--resume", "--extra-steps", "3", "-q"]


def _fit_model_check(folder: Path, finished: bool) -> None:
    if (folder / "m.ckpt").exists() or finished:
        read_checkpoint(folder / "m.ckpt")
    if finished:
        _steps_unique(folder / "metrics.jsonl", "step")
        _no_strays(folder, {"d.h5", "m.ckpt", "metrics.jsonl"})


# fit-policy: the same for the policy checkpoint
def _fit_policy_prepare(folder: Path) -> list[str]:
    d = _dataset(folder, 6)
    _run("fit-model", str(d), "--out", str(folder / "m.ckpt"), "--steps", "3", "-q")
    (folder / "metrics.jsonl").unlink(missing_ok=True)
    return ["fit-policy", str(folder / "m.ckpt"), "--data", str(d), "--out", str(folder / "p.ckpt"), "--steps", "100000",
            "--set", "mbac.checkpoint_every=3", "--set", "mbac.log_every=3", "-q"]


def _policy_step(folder: Path) -> int:
    return int(read_checkpoint(folder / "p.ckpt").meta.step) if (folder / "p.ckpt").exists() else 0


def _resume_policy(folder: Path) -> list[str]:
    return ["fit-policy", str(folder / "m.ckpt"), "--data", str(folder / "d.h5"), "--out", str(folder / "p.ckpt"),
            "--resume", "--steps", str(_policy_step(folder) + 3), "-q"]  # a resume keeps its own settings


def _fit_policy_check(folder: Path, finished: bool) -> None:
    read_checkpoint(folder / "m.ckpt")
    if (folder / "p.ckpt").exists() or finished:
        read_checkpoint(folder / "p.ckpt")
    if finished:
        _steps_unique(folder / "metrics.jsonl", "step")
        _no_strays(folder, {"d.h5", "m.ckpt", "p.ckpt", "metrics.jsonl"})


# train: the run folder resumes to the budget with one record per cycle
TRAIN = ["--set", "loop.initial_steps=100", "--set", "loop.collect_steps=20", "--set", "loop.iterations=5",
         "--set", "loop.initial_model_steps=10", "--set", "loop.eval_every=40", "--set", "loop.eval_episodes=1"]


def _train_prepare(folder: Path) -> list[str]:
    return ["train", "--env", "point-mass", "--out", str(folder / "run"), "--env-steps", "160", "-q", *TRAIN]


def _train_rerun(folder: Path) -> list[str]:
    saved = (folder / "run" / "loop.json").exists()  # a resumed run keeps its saved settings
    return ["train", "--env", "point-mass", "--out", str(folder / "run"), "--env-steps", "160", "-q", *([] if saved else TRAIN)]


def _train_check(folder: Path, finished: bool) -> None:
    run = folder / "run"
    if not finished:
        for p in run.glob("*.h5") if run.exists() else []:
            read_header(p)
        return
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r["env_steps"] for r in records if "env_steps" in r]
    assert len(steps) == len(set(steps)), f"repeated cycle records: {steps}"
    assert max(steps) == 160
    assert not [p for p in run.rglob("*") if p.name.endswith((".tmp", ".shadow", ".spare", ".lock"))]


# explore: the run file reads and --resume finishes it
def _explore_prepare(folder: Path) -> list[str]:
    return ["explore", "--env", str(GRID), "--criterion", "eg", "--steps", "100000", "--seed", "0",
            "--out", str(folder / "e.h5"), "--checkpoint-every", "1", "-q"]


def _explore_steps(folder: Path) -> int:
    if not (folder / "e.h5").exists():
        return 0
    with h5py.File(folder / "e.h5", "r") as f:
        return int(np.sum(f["visits"][()]))


def _explore_rerun(folder: Path) -> list[str]:
    return ["explore", "--env", str(GRID), "--criterion", "eg", "--steps", str(_explore_steps(folder) + 300), "--seed", "0",
            "--out", str(folder / "e.h5"), "--resume", "-q"]


def _explore_check(folder: Path, finished: bool) -> None:
    if not (folder / "e.h5").exists() and not finished:
        return
    assert _explore_steps(folder) >= (300 if finished else 0)  # the file reads
    if finished:
        _no_strays(folder, {"e.h5"})


WRITERS = {
    "collect": Writer(_collect_prepare, _collect_rerun, _collect_check),
    "fit-model": Writer(_fit_model_prepare, _resume_model, _fit_model_check),
    "fit-policy": Writer(_fit_policy_prepare, _resume_policy, _fit_policy_check),
    "train": Writer(_train_prepare, _train_rerun, _train_check),
    "explore": Writer(_explore_prepare, _explore_rerun, _explore_check),
}
DELAYS = np.random.default_rng(13).uniform(2.0, 12.0, 3).round(2).tolist()
PARAMS = [pytest.param("collect", DELAYS[0], id="collect-0")] + [
    pytest.param(name, delay, id=f"{name}-{i}", marks=pytest.mark.slow)
    for name in WRITERS
    for i, delay in enumerate(DELAYS)
    if (name, i) != ("collect", 0)
]


@pytest.mark.parametrize("name, delay", PARAMS)
def test_sigkill_loses_nothing_committed(name: str, delay: float, tmp_path: Path):
    w = WRITERS[name]
    folder = tmp_path / "out"
    folder.mkdir()
    _kill_after(w.prepare(folder), delay)
    w.check(folder, False)
    _run(*w.rerun(folder))
    w.check(folder, True)
