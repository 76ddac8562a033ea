"""Thesis Table 3.3 on drone-sim: learn fly-to-marker controllers for the MocapVel, Mocap
and LiDARVel configurations (yaw disabled) from PID exploration flights, against the
goal-seeking PID.

Run: python benchmarks/drone.py [--flights 30] [--out bench-drone] [--workers 2] [--only MocapVel] [--yaw]
     python benchmarks/drone.py --quick        # a few minutes, tiny budget

1. ``lssm collect --env drone-sim --policy pid``: ``--flights`` flights of 60 s (30 flights
   = 30 minutes, about 25,000 model steps as the thesis's data set), with the PID's default
   landings and climbs into the height limit (``land_prob`` 0.2, ``ceiling_prob`` 0.1).
2. Per configuration (``examples/robots/drone-{mocapvel,mocap,lidarvel}.yaml``, read from the same
   data as the thesis does): an SLDS-DVBF (``MODEL_SETTINGS``, ``TRAIN_SETTINGS``: goal
   relabelling, thesis 3.5.1, half of it hindsight), then an MBAC policy (the small preset,
   discount 0.95 as Table A.4's drone column, with the env's defaults,
   ``DroneSimEnv.POLICY_DEFAULTS``: previous actions, eq. 3.14; one command per step ramped
   over the 8 sub-commands; commands within the data's range; hindsight goals for half the
   rollouts; batch 128 and horizon 10).
3. The fly-to-marker protocol (nine fixed start and goal pairs): success rate, time to
   success, final position error, closest approach; and wall time per configuration.
The data set and finished configurations (checkpoints with their training time) are reused
when the run folder is given again; ``--only`` trains a subset, so two processes can train
different configurations into one folder (collect first, with one of them).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {name: ROOT / f"examples/robots/drone-{name.lower()}.yaml" for name in ("MocapVel", "Mocap", "LiDARVel")}
YAW_CONFIGS = {name: ROOT / f"examples/robots/drone-{name.lower()}-yaw.yaml" for name in ("MocapVel", "Mocap")}
MODEL_SETTINGS = {"z_dim": 32, "s_dim": 16, "num_systems": 16, "hidden": 128, "lstm_hidden": 64, "reward_actions": False}
"""The small preset widened (Table A.4's drone column has z 32, s 32, 32 systems): with z 8
the reward head explained 56% of the reward variance of the flights, with these 94%. The
reward head does not see the actions (eq. 3.15's action term is 0.001 u^2): with them, the
policy found actions for which the head predicted rewards near 0 wherever the drone was,
and flew away from the goal."""


TRAIN_SETTINGS = {"relabel_goals": 0.5, "relabel_hindsight": 0.5}
"""Goal relabelling of half the windows (thesis 3.5.1), half of those with a goal the window
itself reaches (hindsight), so the reward head also sees steps at and near the goal."""
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=30, help="PID flights of 60 s")
    ap.add_argument("--model-steps", type=int, default=8000)
    ap.add_argument("--policy-steps", type=int, default=8000)
    ap.add_argument("--only", default="", help="comma-separated configurations to train (e.g. MocapVel); the "
                    "table shows every finished one, so runs with different --only can share a folder")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="bench-drone")
    ap.add_argument("--quick", action="store_true", help="4 flights, 200 model and 100 policy steps")
    ap.add_argument("--yaw", action="store_true", help="yaw enabled (Table 3.4): PID flights with yaw, MocapVel and Mocap")
    ap.add_argument("--policy-set", action="append", default=[], metavar="KEY=VALUE",
                    help="an MBAC setting over the drone preset (mbac.KEY, value as JSON where it parses), e.g. "
                    "reward=decoded; repeatable. Give each variant its own --out (finished checkpoints are reused)")
    args = ap.parse_args()
    if args.quick:
        args.flights, args.model_steps, args.policy_steps = 4, 200, 100
    configs = YAW_CONFIGS if args.yaw else CONFIGS
    policy_set = {}
    for item in args.policy_set:
        key, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--policy-set: {item!r} is not KEY=VALUE")
        try:
            policy_set[key] = json.loads(value)
        except ValueError:
            policy_set[key] = value
    only = {n.strip() for n in args.only.split(",") if n.strip()}
    if only - set(configs):
        ap.error(f"--only: unknown configuration(s) {', '.join(sorted(only - set(configs)))}; known: {', '.join(configs)}")
    torch.set_num_threads(1)

    from lssm_cli.config import load_robot_config
    from lssm_cli.control.mbac import fit_policy
    from lssm_cli.control.runtime import load_policy, make_collection_policy
    from lssm_cli.data.store import DatasetWriter, read_header
    from lssm_cli.envs import make_env
    from lssm_cli.envs.drone import drone_robot_config
    from lssm_cli.evaluate.protocols import format_stat as fmt
    from lssm_cli.models.train import FitConfig, fit
    from lssm_cli.run.collect import CollectSpec, collect
    from lssm_cli.run.fly_to_marker import evaluate_fly_to_marker
    from lssm_cli.run.relabel import env_relabeller

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = "-yaw" if args.yaw else ""
    data = out / f"drone{tag}.h5"
    robot = drone_robot_config(yaw=args.yaw)  # every stream, read through each configuration
    t0 = time.perf_counter()
    have = read_header(data).total_episodes if data.exists() else 0
    if have < args.flights:
        with DatasetWriter(data, robot_config=robot, env_id="lssm/DroneSim-v0", policy="pid", seed=0,
                           mode="append" if data.exists() else "create") as w:
            collect(w, CollectSpec(env="drone-sim", robot_config=robot, policy="pid", policy_params={}, seed=0),
                    args.flights - have, workers=args.workers)
    collected = f"collected in {time.perf_counter() - t0:.0f} s" if have < args.flights else "reused"
    header = read_header(data)

    def fly_to_marker(policy, config) -> dict:
        env = make_env("drone-sim", robot_config=config)
        try:
            return evaluate_fly_to_marker(policy, env)[0]
        finally:
            env.close()

    rows = [dict(config="PID to the marker (reference)", **fly_to_marker(make_collection_policy("pid-goal", robot), robot), wall_s=0.0)]
    for name, path in configs.items():
        config = load_robot_config(path)
        model, policy = out / f"{name}{tag}.model.ckpt", out / f"{name}{tag}.policy.ckpt"
        wall_file = out / f"{name}{tag}.wall.json"  # training wall time, kept for reruns that reuse the checkpoints
        if not (model.exists() and policy.exists() and wall_file.exists()):
            if only and name not in only:
                continue
            t0 = time.perf_counter()
            fit_config = FitConfig(params=MODEL_SETTINGS, train=TRAIN_SETTINGS)
            fit([data], model, fit_config, args.model_steps, robot=config, make_relabeller=env_relabeller)
            fit_policy(model, [data], policy, args.policy_steps, overrides=policy_set)  # over the drone preset (the data's env id)
            wall_file.write_text(json.dumps({"train_s": time.perf_counter() - t0}))
        t0 = time.perf_counter()
        result = fly_to_marker(load_policy(policy), config)
        wall = json.loads(wall_file.read_text())["train_s"] + time.perf_counter() - t0
        rows.append(dict(config=name, **result, wall_s=wall))

    print(f"drone-sim fly to marker, yaw {'enabled' if args.yaw else 'disabled'}, 9 flights each; data: "
          f"{header.total_episodes} PID flights, {header.total_steps} model steps ({header.total_steps * 0.072 / 60:.0f} min), {collected}")
    yaw_col = f"{'final yaw [deg]':>17}" if args.yaw else ""
    print(f"{'configuration':<32}{'success':>9}{'time [s]':>13}{'final pos. [cm]':>17}{yaw_col}{'closest [cm]':>15}{'wall s':>8}")
    for r in rows:
        yaw = f"{fmt(r['final_yaw_error_deg']):>17}" if args.yaw else ""
        print(f"{r['config']:<32}{100 * r['success_rate']:>8.0f}%{fmt(r['time_to_success_s']):>13}"
              f"{fmt(r['final_position_error_cm']):>17}{yaw}{fmt(r['closest_approach_cm']):>15}{r['wall_s']:>8.0f}")
    (out / ("table34.json" if args.yaw else "table33.json")).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
