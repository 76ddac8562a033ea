"""The learn-to-control loop's speed: where `lssm train` (``run_loop``) spends its time, and
the loop as it is against the plain path (``--baseline``: Adam's per-parameter loop instead
of its multi-tensor step; the other changes of issue 16 stay in) in one process, alternating, with the results compared bit for bit.

Run: nice -n 10 python benchmarks/loop.py [--env-steps 2000] [--from RUN --more 600] [--repeats 2] [--baseline]

A fresh run (default: 1,000 random-policy steps, 100 model updates first, then the thesis's
cycle: 100 model and 100 policy updates and a 200-step collection, 10 evaluation episodes
every 1,000 env steps), or ``--from RUN``: a copy of a run folder resumed for ``--more`` env
steps (cycles at that run's data size: late cycles of a 60,000-step run). Prints wall and
CPU seconds per part: model updates, policy updates, start-state filtering, collection,
evaluation, checkpoint writes and reads, other (building, datasets, logs). A short run
first takes the process's first uses (imports, native loops, the meta device) out of the
timings. Best of ``--repeats`` by CPU seconds. ``--keep DIR`` keeps the run folders;
``--compare A B`` compares two (e.g. runs of two checkouts) bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import tempfile
import time
from collections import defaultdict
from contextlib import ExitStack, contextmanager
from pathlib import Path
from unittest import mock

import numpy as np
import torch

from lssm_cli.control import mbac
from lssm_cli.data.store import load_episodes
from lssm_cli.models import train, trainer
from lssm_cli.models.checkpoint import read_checkpoint
from lssm_cli.run import loop
from lssm_cli.run.settings import LoopParams

PARTS = {  # what each share times: (module, attribute) where it is called, the outermost call only
    "model updates": [(train.ELBOUpdate, "step")],
    "policy updates": [(mbac.MBACUpdate, "step")],
    "start-state filtering": [(mbac, "filtered_start_states")],
    "collection": [(loop, "collect")],
    "evaluation": [(loop, "evaluate_policy")],
    "checkpoint writes": [(trainer, "save_checkpoint")],
    "checkpoint reads": [(m, "read_checkpoint") for m in (loop, train, mbac)],
}


def _clocks() -> np.ndarray:
    return np.array([time.perf_counter(), time.process_time()])


@contextmanager
def timed(seconds: dict[str, np.ndarray]):
    """Every ``PARTS`` function wrapped to add its (wall, CPU) seconds to ``seconds``."""
    active: set[str] = set()
    with ExitStack() as stack:
        for name, owner, attr in [(name, o, a) for name, places in PARTS.items() for o, a in places]:
            fn = getattr(owner, attr)

            def wrapper(*args, _fn=fn, _name=name, **kwargs):
                if _name in active:  # the outermost call only
                    return _fn(*args, **kwargs)
                active.add(_name)
                t0 = _clocks()
                try:
                    return _fn(*args, **kwargs)
                finally:
                    seconds[_name] = seconds[_name] + _clocks() - t0
                    active.discard(_name)

            stack.enter_context(mock.patch.object(owner, attr, wrapper))
        yield


def _per_parameter_adam(params, lr):
    return torch.optim.Adam(params, lr=lr, foreach=False)


def plain() -> ExitStack:
    """``--baseline``: Adam's per-parameter loop (torch's CPU default) instead of
    ``models.nn.adam``'s multi-tensor step."""
    stack = ExitStack()
    for owner in (train, mbac):
        stack.enter_context(mock.patch.object(owner, "adam", _per_parameter_adam))
    return stack


def run(env: str, out: Path, params: LoopParams | None, env_steps: int | None, baseline: bool) -> tuple[dict[str, np.ndarray], int]:
    """(wall, CPU) seconds of the run and of each part, and the cycles it ran."""
    seconds: dict[str, np.ndarray] = defaultdict(lambda: np.zeros(2))
    threads = torch.get_num_threads()
    first = json.loads((out / "loop.json").read_text())["cycle"] if (out / "loop.json").exists() else -1
    with timed(seconds), (plain() if baseline else ExitStack()):
        t0 = _clocks()
        summary = loop.run_loop(env, out, params or LoopParams(), seed=0, env_steps=env_steps)
        seconds["total"] = _clocks() - t0
    torch.set_num_threads(threads)
    seconds["other"] = seconds["total"] - sum(seconds[k] for k in PARTS)
    return seconds, summary["cycle"] - first


def same_results(a: Path, b: Path) -> dict[str, bool]:
    """Whether two run folders hold the same data, metrics and checkpoints (weights,
    optimizer moments, random streams)."""
    ea, eb = load_episodes(a / "data.h5"), load_episodes(b / "data.h5")
    data = len(ea) == len(eb) and all(
        all(np.array_equal(x.observations[k], y.observations[k]) for k in x.observations)
        and np.array_equal(x.actions, y.actions) and np.array_equal(x.rewards, y.rewards) for x, y in zip(ea, eb))
    clock = {"time", "seconds", "steps_per_s"}

    def records(d: Path):
        return [{k: v for k, v in json.loads(line).items() if k not in clock} for line in (d / "metrics.jsonl").read_text().splitlines()]

    def meta(c, d: Path) -> str:  # the folder's name and the dataset's creation time aside
        return re.sub(r"\|[-0-9T:+]+\|", "|", c.meta.model_dump_json(exclude={"saved_at"}).replace(str(d), ""))

    def tensors(state) -> list[torch.Tensor]:
        if isinstance(state, torch.Tensor):
            return [state]
        if isinstance(state, dict):
            return [t for k in sorted(state, key=str) for t in tensors(state[k])]
        if isinstance(state, (list, tuple)):
            return [t for s in state for t in tensors(s)]
        return []

    checkpoints = True
    for name in ("model.ckpt", "policy.ckpt"):
        ca, cb = read_checkpoint(a / name), read_checkpoint(b / name)
        ta, tb = tensors([ca.model_state, ca.optimizer_state, ca.rng_state]), tensors([cb.model_state, cb.optimizer_state, cb.rng_state])
        checkpoints &= meta(ca, a) == meta(cb, b) and len(ta) == len(tb) and all(torch.equal(x, y) for x, y in zip(ta, tb))
    return {"data": data, "metrics": records(a) == records(b), "checkpoints": checkpoints}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="panda-sim")
    ap.add_argument("--env-steps", type=int, default=2000)
    ap.add_argument("--from", dest="source", type=Path, help="resume a copy of this run folder")
    ap.add_argument("--more", type=int, default=600, help="with --from: env steps past the run's")
    ap.add_argument("--eval-every", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--baseline", action="store_true", help="also run the plain path and compare")
    ap.add_argument("--keep", type=Path, help="keep the run folders in this folder (new)")
    ap.add_argument("--compare", type=Path, nargs=2, metavar="RUN", help="only compare two run folders bit for bit")
    args = ap.parse_args()
    if args.compare:
        print(f"same results: {same_results(*args.compare)}")
        return
    params = LoopParams(env_steps=args.env_steps, initial_model_steps=100, eval_every=args.eval_every)
    env_steps = None
    if args.source is not None:
        state = json.loads((args.source / "loop.json").read_text())
        params, env_steps = None, int(state["logged"]["env_steps"]) + args.more
    paths = {"plain (baseline)": True, "as is": False} if args.baseline else {"as is": False}
    best: dict[str, dict[str, np.ndarray]] = {}
    with ExitStack() as keep:
        if args.keep and args.keep.exists() and any(args.keep.iterdir()):
            raise SystemExit(f"--keep {args.keep}: not empty (its runs would resume and skew the timings)")
        d = str(args.keep) if args.keep else keep.enter_context(tempfile.TemporaryDirectory())
        Path(d).mkdir(parents=True, exist_ok=True)
        warm = LoopParams(env_steps=100, initial_steps=50, collect_steps=50, iterations=2, initial_model_steps=2, eval_every=50, eval_episodes=1)
        run(args.env, Path(d) / "warm", warm, None, False)  # first uses out of the timings
        load = [os.getloadavg()[0]]
        for r in range(args.repeats):
            for name, baseline in list(paths.items())[:: 1 if r % 2 == 0 else -1]:  # each path first in turn
                out = Path(d) / f"{r}-{baseline}"
                if args.source is not None:
                    shutil.copytree(args.source, out, ignore=shutil.ignore_patterns("*.lock", "*.tmp"))
                s, cycles = run(args.env, out, params, env_steps, baseline)
                if name not in best or s["total"][1] < best[name]["total"][1]:  # by CPU: steadier on a shared machine
                    best[name] = s
                load.append(os.getloadavg()[0])
        same = same_results(Path(d) / "0-True", Path(d) / "0-False") if args.baseline else None
    print(f"lssm train --env {args.env}: " + (f"{args.source} resumed for {args.more} env steps" if args.source else f"{args.env_steps} env steps")
          + f", {cycles} cycles; best of {args.repeats}")
    print(f"{'':<22}" + "".join(f"{n:>28}" for n in paths))
    print(f"{'':<22}" + f"{'wall s':>14}{'share':>7}{'CPU s':>7}" * len(paths))
    for part in ["total", *PARTS, "other"]:
        row = "".join(f"{best[n][part][0]:>14.2f}{100 * best[n][part][0] / best[n]['total'][0]:>6.0f}%{best[n][part][1]:>7.2f}"
                      for n in paths)
        print(f"{part:<22}{row}")
    print(f"{'per cycle':<22}" + "".join(f"{best[n]['total'][0] / cycles:>14.2f}{'':>7}{best[n]['total'][1] / cycles:>7.2f}"
                                         for n in paths))
    if args.baseline:
        base, new = (best[n]["total"] for n in paths)
        print(f"speed-up: {base[0] / new[0]:.2f}x wall, {base[1] / new[1]:.2f}x CPU; same results: {same}")
    print("load average (1 min) before and after each run: " + ", ".join(f"{x:.2f}" for x in load))


if __name__ == "__main__":
    main()
