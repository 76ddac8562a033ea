"""A reduced thesis Table 3.6 on panda-sim: MBAC + SLDS-DVBF, MBAC with the Monte Carlo
critic, MBAC on the LSTM model, and SAC, at one environment-step budget; average return
over the same evaluation episodes (fixed seeds) and wall time.

Run: python benchmarks/table36.py [--env-steps 60000] [--episodes 100] [--out bench-runs] [--jobs 2]
     python benchmarks/table36.py --quick        # a few minutes, tiny budget

The thesis (60,000 steps on real arms): -166.5, -168.6, -179.5 (MBAC+RNN), -192.6 (SAC).
Each algorithm runs single-threaded; ``--jobs`` runs that many at once (one per core).
Runs are resumable: rerun with the same --out to continue; a finished algorithm's
``result.json`` is reused when budget and episodes match.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

PANDA_POLICY = {"horizon": 10, "gamma": 0.99,  # Table A.4, Panda column (network widths: the small preset)
                "clip_reward": False, "clip_value": False}  # as the README's table was measured, before they became defaults
VARIANTS = {
    "MBAC+SLDS-DVBF": dict(model="slds-dvbf", policy={**PANDA_POLICY, "critic": "value"}),
    "MBAC+SLDS-DVBF, Monte Carlo critic": dict(model="slds-dvbf", policy={**PANDA_POLICY, "critic": "mc"}),
    "MBAC+LSTM": dict(model="lstm", policy={**PANDA_POLICY, "critic": "value"}),
    "SAC": None,
}
EVAL_SEED = 777


def run_dir(out: Path, name: str) -> Path:
    return out / name.replace(" ", "_").replace(",", "").replace("+", "-")


def run_one(name: str, out: str, env_steps: int, episodes: int) -> dict:
    """Train one algorithm (or reuse its finished result) and evaluate it."""
    import torch

    from lssm_cli.control.runtime import load_policy
    from lssm_cli.envs import make_env
    from lssm_cli.run.loop import LoopParams, run_loop
    from lssm_cli.run.policy_eval import evaluate_policy

    torch.set_num_threads(1)
    folder = run_dir(Path(out), name)
    result_file = folder / "result.json"
    if result_file.exists():
        done = json.loads(result_file.read_text())
        if done["env_steps"] == env_steps and done["episodes"] == episodes:
            return done
    t0 = time.perf_counter()
    if VARIANTS[name] is None:
        from lssm_cli.control.sac import train_sac

        folder.mkdir(parents=True, exist_ok=True)
        train_sac("panda-sim", env_steps, folder / "policy.ckpt", seed=0)
    else:
        run_loop("panda-sim", folder, LoopParams(env_steps=env_steps, eval_every=max(env_steps, 1), **VARIANTS[name]))
    wall = time.perf_counter() - t0
    env = make_env("panda-sim")
    summary, _ = evaluate_policy(load_policy(folder / "policy.ckpt"), env, episodes, seed=EVAL_SEED)
    env.close()
    result = dict(algorithm=name, return_mean=summary["return_mean"], wall_s=wall, env_steps=env_steps, episodes=episodes,
                  final_position_error_cm=summary["final_position_error_cm"]["mean"])
    result_file.write_text(json.dumps(result, indent=2))
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env-steps", type=int, default=60000)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--out", default="bench-runs")
    ap.add_argument("--jobs", type=int, default=1, help="algorithms trained at once, one process (and core) each")
    ap.add_argument("--only", action="append", choices=list(VARIANTS), help="run only this algorithm (repeatable)")
    ap.add_argument("--quick", action="store_true", help="2,000 env steps, 20 evaluation episodes")
    ap.add_argument("--skip-sac", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.env_steps, args.episodes = 2000, 20
    names = args.only or [n for n in VARIANTS if not (args.skip_sac and n == "SAC")]
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn")) as pool:
        rows = list(pool.map(run_one, names, *zip(*[(args.out, args.env_steps, args.episodes)] * len(names))))

    import torch

    from lssm_cli.control.runtime import make_collection_policy
    from lssm_cli.envs import default_robot_config, make_env
    from lssm_cli.run.policy_eval import evaluate_policy

    torch.set_num_threads(1)
    rnd, _ = evaluate_policy(make_collection_policy("random", default_robot_config("panda-sim")), make_env("panda-sim"),
                             args.episodes, seed=EVAL_SEED)
    rows.append(dict(algorithm="random policy (reference)", return_mean=rnd["return_mean"], wall_s=0.0,
                     final_position_error_cm=rnd["final_position_error_cm"]["mean"]))
    print(f"panda-sim, {args.env_steps} env steps, {args.episodes} evaluation episodes (seeds from {EVAL_SEED}), "
          f"{args.jobs} job(s) at once")
    print(f"{'algorithm':<38}{'avg return':>12}{'final pos. error cm':>21}{'wall s':>9}")
    for r in rows:
        print(f"{r['algorithm']:<38}{r['return_mean']:>12.1f}{r['final_position_error_cm']:>21.1f}{r['wall_s']:>9.0f}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "table36.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
