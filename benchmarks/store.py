"""Dataset store speed: append throughput, and the cost of reading with validation.

Run: python benchmarks/store.py [--episodes 1000] [--durable]

Append: episodes/s that ``DatasetWriter(mode="append")`` commits to a dataset that already
holds ``--episodes`` synthetic panda-sim episodes of 50 steps (three batches of 100, each a
new writer, as ``lssm collect --append`` runs). Read: ms to load a 100-episode dataset
(``load_episodes``, which validates every episode: layout, dtypes, shapes, finite values),
with the share the validation takes, measured against reading the arrays alone.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from lssm_cli.config import builtin_robot_config
from lssm_cli.data import DatasetWriter, Episode, load_episodes


def episode(robot, steps: int, rng: np.random.Generator) -> Episode:
    done = np.zeros(steps, bool)
    done[-1] = True
    return Episode(
        observations={s.name: rng.standard_normal((steps + 1, s.dim)) for s in robot.streams},
        actions=rng.uniform(-0.6, 0.6, (steps, robot.action_dim)).astype(np.float32),
        rewards=-rng.random(steps), terminations=np.zeros(steps, bool), truncations=done,
        infos={"position_error": rng.random(steps + 1)}, seed=int(rng.integers(2**31)),
    )


def read_raw(path: Path) -> None:
    """Every array of every episode, no checks: the floor of reading."""
    with h5py.File(path, "r") as f:
        for name in f:
            g = f[name]
            for k in g["observations"]:
                g["observations"][k][()]
            for k in ("actions", "rewards", "terminations", "truncations"):
                g[k][()]
            for k in g["infos"]:
                g["infos"][k][()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--durable", action="store_true", help="fsync every commit (the CLI's default)")
    args = ap.parse_args()
    robot = builtin_robot_config("panda-sim")
    rng = np.random.default_rng(0)
    eps = [episode(robot, 50, rng) for _ in range(50)]
    kw = dict(robot_config=robot, env_id="lssm/PandaReach-v0", policy="random", durable=args.durable)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "d.h5"
        with DatasetWriter(p, **kw) as w:
            for i in range(args.episodes):
                w.add(eps[i % 50])
        print(f"dataset: {args.episodes} episodes, {p.stat().st_size / 1e6:.1f} MB")
        for rep in range(3):
            t0 = time.perf_counter()
            with DatasetWriter(p, mode="append", **kw) as w:
                for i in range(100):
                    w.add(eps[i % 50])
            print(f"append 100 episodes to {args.episodes + 100 * rep}: {100 / (time.perf_counter() - t0):.0f} episodes/s")
        q = Path(d) / "r.h5"
        with DatasetWriter(q, **kw) as w:
            for i in range(100):
                w.add(eps[i % 50])
        load, raw = [], []
        for _ in range(5):
            t0 = time.perf_counter()
            load_episodes(q)
            load.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            read_raw(q)
            raw.append(time.perf_counter() - t0)
        print(f"load 100 episodes: {1e3 * min(load):.0f} ms (arrays alone: {1e3 * min(raw):.0f} ms)")


if __name__ == "__main__":
    main()
