"""Policy evaluation speed: an MBAC policy acting through FastFilter against filter_step.

Run: python benchmarks/policy_eval.py [--episodes 20] [--repeats 3] [--threads N] [--preset small] [--policy p.ckpt]

Without ``--policy`` it first trains one on panda-sim (seeded; a small one, since speed does
not depend on how well it acts): 20 random-policy episodes, ``--model-steps`` of model
fitting, ``--policy-steps`` of MBAC. Then ``evaluate_policy`` (`lssm evaluate` and
`lssm collect --policy` step the same runtime) over ``--episodes`` fixed-seed episodes with
the model's own ``filter_step`` (the path before FastFilter, the baseline) and with
``FastFilter``, alternating, best of ``--repeats``; and a random policy (the env's share).
Also the policy's own time per step (``act`` on one episode's observations, no env).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from lssm_cli.control.mbac import MBACRuntime, fit_policy
from lssm_cli.control.scripted import make_policy
from lssm_cli.data.store import DatasetWriter
from lssm_cli.envs import default_robot_config, make_env
from lssm_cli.models.train import FitConfig, fit
from lssm_cli.run.collect import CollectSpec, collect
from lssm_cli.run.policy_eval import evaluate_policy


def train_policy(d: Path, preset: str, model_steps: int, policy_steps: int) -> Path:
    robot = default_robot_config("panda-sim")
    with DatasetWriter(d / "d.h5", robot_config=robot, env_id="lssm/PandaReach-v0", policy="random", seed=0, durable=False) as w:
        collect(w, CollectSpec("panda-sim", robot, "random", {}, 0), 20)
    fit([d / "d.h5"], d / "m.ckpt", FitConfig(preset=preset, train={"threads": 1}), steps=model_steps, seed=0)
    fit_policy(d / "m.ckpt", [d / "d.h5"], d / "p.ckpt", steps=policy_steps, preset=preset, overrides={"threads": 1}, seed=0)
    return d / "p.ckpt"


def seconds(policy, episodes: int) -> tuple[float, list[float]]:
    env = make_env("panda-sim")
    t0 = time.perf_counter()
    summary, _ = evaluate_policy(policy, env, episodes=episodes, seed=0)
    wall = time.perf_counter() - t0
    env.close()
    return wall, summary["returns"]


def act_seconds(policy, repeats: int) -> float:
    """Seconds per ``act`` over one episode's recorded observations, best of ``repeats``."""
    env = make_env("panda-sim")
    obs, _ = env.reset(seed=0)
    observations = [obs]
    policy.reset(np.random.default_rng(0), obs)
    for _ in range(49):
        obs, *_ = env.step(np.asarray(policy.act(obs), np.float32))
        observations.append(obs)
    env.close()
    best = float("inf")
    for _ in range(repeats):
        policy.reset(np.random.default_rng(0), observations[0])
        t0 = time.perf_counter()
        for o in observations:
            policy.act(o)
        best = min(best, (time.perf_counter() - t0) / len(observations))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--preset", default="small", help="Model and MBAC preset of the policy trained (small or thesis).")
    ap.add_argument("--model-steps", type=int, default=100)
    ap.add_argument("--policy-steps", type=int, default=50)
    ap.add_argument("--policy", type=Path, help="Time this MBAC policy checkpoint (panda-sim) instead of training one.")
    ap.add_argument("--threads", type=int, default=0, help="torch threads while timing (0: torch's default, as the commands run).")
    args = ap.parse_args()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        path = args.policy or train_policy(Path(d), args.preset, args.model_steps, args.policy_steps)
        torch.set_num_threads(args.threads or threads)
        runtimes = {"filter_step (baseline)": MBACRuntime.from_checkpoint(path, fast_filter=False),
                    "FastFilter": MBACRuntime.from_checkpoint(path)}
        robot = default_robot_config("panda-sim")
        runtimes["random policy (the env alone)"] = make_policy("random", robot.action_low, robot.action_high)
        best = {name: float("inf") for name in runtimes}
        returns = {}
        for _ in range(args.repeats):
            for name, policy in runtimes.items():
                wall, returns[name] = seconds(policy, args.episodes)
                best[name] = min(best[name], wall)
        per_act = {name: act_seconds(runtimes[name], 5 * args.repeats) for name in ("filter_step (baseline)", "FastFilter")}
    base, fast = best["filter_step (baseline)"], best["FastFilter"]
    same = np.allclose(returns["filter_step (baseline)"], returns["FastFilter"], rtol=1e-4, atol=1e-4)
    steps = args.episodes * 50
    print(f"MBAC policy ({args.preset} presets), {args.episodes} panda-sim episodes, best of {args.repeats}, {torch.get_num_threads()} torch threads")
    print(f"{'filter':<32}{'seconds':>9}{'ms/step':>9}{'ratio':>7}")
    for name, wall in best.items():
        print(f"{name:<32}{wall:>9.2f}{1e3 * wall / steps:>9.2f}{base / wall:>7.2f}")
    print(f"FastFilter speedup of the evaluation: {base / fast:.2f}x; same returns: {same}")
    a, b = (1e6 * per_act[k] for k in ("filter_step (baseline)", "FastFilter"))
    print(f"policy act (filter + policy network + normalising), no env: {a:.0f} us -> {b:.0f} us ({a / b:.2f}x)")


if __name__ == "__main__":
    main()
