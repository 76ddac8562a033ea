"""Collection speed: env steps/s of `lssm collect` with 1 and 2 workers (and on Ray).

Run: python benchmarks/collect.py [--episodes N] [--env panda-sim] [--ray]

Baselines measured in the same run: a bare env loop (random actions, no dataset) and one
worker; prints steps/s and ratios against them. ``--ray`` adds `collect --ray` on a local
Ray instance of 2 CPUs (its start-up, printed apart, is not in the rate).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from lssm_cli.control.scripted import make_policy
from lssm_cli.data.store import DatasetWriter
from lssm_cli.envs import default_robot_config, make_env
from lssm_cli.run.collect import CollectSpec, collect, run_episode, episode_seeds


def bare_loop(env_name: str, episodes: int) -> float:
    robot = default_robot_config(env_name)
    env = make_env(env_name)
    policy = make_policy("random", robot.action_low, robot.action_high)
    steps, t0 = 0, time.perf_counter()
    for i in range(episodes):
        seed, rng = episode_seeds(0, i)
        steps += run_episode(env, policy, seed, rng).num_steps
    env.close()
    return steps / (time.perf_counter() - t0)


def collect_rate(env_name: str, episodes: int, workers: int, d: Path, ray: str | None = None) -> float:
    robot = default_robot_config(env_name)
    spec = CollectSpec(env=env_name, robot_config=robot, policy="random", policy_params={}, seed=0)
    out = d / f"bench-{workers}-{ray}.h5"
    with DatasetWriter(out, robot_config=robot, env_id=env_name, policy="random", seed=0) as w:
        result = collect(w, spec, episodes, workers=workers, ray=ray)
    return result.steps_per_second


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--env", default="panda-sim")
    ap.add_argument("--ray", action="store_true", help="also on a local Ray instance of 2 CPUs (needs lssm[ray])")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        bare = bare_loop(args.env, args.episodes)
        one = collect_rate(args.env, args.episodes, 1, Path(d))
        two = collect_rate(args.env, args.episodes, 2, Path(d))
        if args.ray:
            import ray

            t0 = time.perf_counter()
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
            started = time.perf_counter() - t0
            on_ray = collect_rate(args.env, args.episodes, 2, Path(d), ray="local")
            ray.shutdown()
    print(f"{'case':<28}{'steps/s':>10}{'ratio':>8}")
    print(f"{'bare env loop (baseline)':<28}{bare:>10.0f}{1.0:>8.2f}")
    print(f"{'lssm collect, 1 worker':<28}{one:>10.0f}{one / bare:>8.2f}")
    print(f"{'lssm collect, 2 workers':<28}{two:>10.0f}{two / bare:>8.2f}")
    if args.ray:
        print(f"{'lssm collect --ray, 2 CPUs':<28}{on_ray:>10.0f}{on_ray / bare:>8.2f}")
    print(f"2 workers / 1 worker: {two / one:.2f}x")
    if args.ray:
        print(f"Ray / 2 workers: {on_ray / two:.2f}x (Ray's start-up, not counted: {started:.1f} s)")


if __name__ == "__main__":
    main()
