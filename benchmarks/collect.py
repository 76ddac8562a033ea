"""Collection speed: env steps/s of `lssm collect` with 1 and 2 workers (and on Ray).

Run: python benchmarks/collect.py [--episodes N] [--env panda-sim] [--ray]

Baselines measured in the same run: for panda-sim, raw pybullet stepping the same Panda
(24 physics steps at 240 Hz under velocity control per control step, joint states and the
end-effector pose read back, a reset of the joints every 50 steps: the physics alone);
a bare env loop (random actions, no dataset) and one worker. Prints steps/s and ratios,
with the load (raw pybullet against the bare loop also per CPU-second, the steadier figure
on a shared machine).
``--ray`` adds `collect --ray` on a local Ray instance of 2 CPUs (its start-up, printed
apart, is not in the rate).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from lssm_cli.control.scripted import make_policy
from lssm_cli.data.store import DatasetWriter
from lssm_cli.envs import default_robot_config, make_env
from lssm_cli.run.collect import CollectSpec, collect, run_episode, episode_seeds


def _clocks() -> np.ndarray:
    return np.array([time.perf_counter(), time.process_time()])


def raw_pybullet(steps: int, episode_steps: int = 50) -> np.ndarray:
    """(wall, CPU) control steps/s of pybullet alone on the panda-sim Panda."""
    import pybullet_data

    from lssm_cli.envs.panda import ARM_JOINTS, EE_LINK, NEUTRAL, PHYSICS_HZ, p

    cid = p.connect(p.DIRECT)
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
    p.setGravity(0.0, 0.0, -9.81, physicsClientId=cid)
    p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=cid)
    p.loadURDF("plane.urdf", physicsClientId=cid)
    robot = p.loadURDF("franka_panda/panda.urdf", [0.0, 0.0, 0.0], useFixedBase=True, physicsClientId=cid)
    joints = list(ARM_JOINTS)
    forces = [float(p.getJointInfo(robot, j, physicsClientId=cid)[10]) for j in joints]
    rng = np.random.default_rng(0)
    t0 = _clocks()
    for t in range(steps):
        if t % episode_steps == 0:
            for j, q in zip(joints, NEUTRAL + rng.uniform(-0.2, 0.2, size=7)):
                p.resetJointState(robot, j, float(q), 0.0, physicsClientId=cid)
        u = rng.uniform(-1.0, 1.0, size=7)
        p.setJointMotorControlArray(robot, joints, p.VELOCITY_CONTROL, targetVelocities=u.tolist(),
                                    forces=forces, physicsClientId=cid)
        for _ in range(24):
            p.stepSimulation(physicsClientId=cid)
        p.getJointStates(robot, joints, physicsClientId=cid)
        p.getLinkState(robot, EE_LINK, computeForwardKinematics=True, physicsClientId=cid)
    rate = steps / (_clocks() - t0)
    p.disconnect(physicsClientId=cid)
    return rate


def bare_loop(env_name: str, episodes: int) -> np.ndarray:
    """(wall, CPU) steps/s of the registered env under random actions, no dataset."""
    robot = default_robot_config(env_name)
    env = make_env(env_name)
    policy = make_policy("random", robot.action_low, robot.action_high)
    steps, t0 = 0, _clocks()
    for i in range(episodes):
        seed, rng = episode_seeds(0, i)
        steps += run_episode(env, policy, seed, rng).num_steps
    env.close()
    return steps / (_clocks() - t0)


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
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as d:
        raw = raw_pybullet(50 * args.episodes) if args.env == "panda-sim" else None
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
    print(f"load {load:.2f} before, {os.getloadavg()[0]:.2f} after")
    if raw is not None:
        print(f"{'case':<30}{'steps/s':>10}{'ratio':>8}{'CPU':>10}{'ratio':>8}")
        print(f"{'raw pybullet (baseline)':<30}{raw[0]:>10.0f}{1.0:>8.2f}{raw[1]:>10.0f}{1.0:>8.2f}")
        print(f"{'bare env loop':<30}{bare[0]:>10.0f}{bare[0] / raw[0]:>8.2f}{bare[1]:>10.0f}{bare[1] / raw[1]:>8.2f}")
    print(f"{'case':<30}{'steps/s':>10}{'ratio':>8}")
    print(f"{'bare env loop (baseline)':<30}{bare[0]:>10.0f}{1.0:>8.2f}")
    print(f"{'lssm collect, 1 worker':<30}{one:>10.0f}{one / bare[0]:>8.2f}")
    print(f"{'lssm collect, 2 workers':<30}{two:>10.0f}{two / bare[0]:>8.2f}")
    if args.ray:
        print(f"{'lssm collect --ray, 2 CPUs':<30}{on_ray:>10.0f}{on_ray / bare[0]:>8.2f}")
    print(f"2 workers / 1 worker: {two / one:.2f}x")
    if args.ray:
        print(f"Ray / 2 workers: {on_ray / two:.2f}x (Ray's start-up, not counted: {started:.1f} s)")


if __name__ == "__main__":
    main()
