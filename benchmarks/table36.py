"""A reduced thesis Table 3.6 on panda-sim: MBAC + SLDS-DVBF, MBAC with the Monte Carlo
critic, MBAC on the LSTM model, and SAC, at one environment-step budget; average return
over the same evaluation episodes (fixed seeds) and wall time.

Run: python benchmarks/table36.py [--env-steps 60000] [--episodes 100] [--out bench-runs]
     python benchmarks/table36.py --quick        # a few minutes, tiny budget

The thesis (60,000 steps on real arms): -166.5, -168.6, -179.5 (MBAC+RNN), -192.6 (SAC).
Runs are resumable: rerun with the same --out to continue.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from lssm_cli.control.loop import LoopParams, run_loop
from lssm_cli.control.runtime import load_policy, make_collection_policy
from lssm_cli.envs import default_robot_config, make_env
from lssm_cli.evaluate.policy_eval import evaluate_policy

VARIANTS = {
    "MBAC+SLDS-DVBF": dict(model="slds-dvbf", critic="value"),
    "MBAC+SLDS-DVBF, Monte Carlo critic": dict(model="slds-dvbf", critic="mc"),
    "MBAC+LSTM": dict(model="lstm", critic="value"),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env-steps", type=int, default=60000)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--out", default="bench-runs")
    ap.add_argument("--quick", action="store_true", help="2,000 env steps, 20 evaluation episodes")
    ap.add_argument("--skip-sac", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.env_steps, args.episodes = 2000, 20
    torch.set_num_threads(1)
    out = Path(args.out)
    env = make_env("panda-sim")
    rows = []
    for name, v in VARIANTS.items():
        t0 = time.perf_counter()
        run_dir = out / name.replace(" ", "_").replace(",", "").replace("+", "-")
        run_loop("panda-sim", run_dir, LoopParams(env_steps=args.env_steps, eval_every=max(args.env_steps, 1), **v))
        summary, _ = evaluate_policy(load_policy(run_dir / "policy.ckpt"), env, args.episodes, seed=777)
        rows.append((name, summary["return_mean"], time.perf_counter() - t0))
    if not args.skip_sac:
        from lssm_cli.control.sac import train_sac

        t0 = time.perf_counter()
        (out / "SAC").mkdir(parents=True, exist_ok=True)
        train_sac("panda-sim", args.env_steps, out / "SAC" / "policy.ckpt", seed=0)
        summary, _ = evaluate_policy(load_policy(out / "SAC" / "policy.ckpt"), env, args.episodes, seed=777)
        rows.append(("SAC", summary["return_mean"], time.perf_counter() - t0))
    rnd, _ = evaluate_policy(make_collection_policy("random", default_robot_config("panda-sim")), env, args.episodes, seed=777)
    rows.append(("random policy (reference)", rnd["return_mean"], 0.0))
    print(f"panda-sim, {args.env_steps} env steps, {args.episodes} evaluation episodes (seeds from 777)")
    print(f"{'algorithm':<38}{'avg return':>12}{'wall s':>10}")
    for name, ret, wall in rows:
        print(f"{name:<38}{ret:>12.1f}{wall:>10.0f}")
    (out / "table36.json").write_text(json.dumps([dict(algorithm=n, return_mean=r, wall_s=w) for n, r, w in rows], indent=2))


if __name__ == "__main__":
    main()
