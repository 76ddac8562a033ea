"""A reduced thesis Table 3.6 on panda-sim: MBAC + SLDS-DVBF, its ablations (the reward
head instead of the decoded reward, the Monte Carlo critic, the LSTM model) and SAC (Table A.5
as the thesis ran it, and ``SAC_TUNED``: SAC+HER with rl-zoo's reach settings), at one
environment-step budget, over several training seeds.

Run: python benchmarks/table36.py [--env-steps 60000] [--episodes 100] [--seeds 3] [--jobs 2] [--out bench-runs]
     python benchmarks/table36.py --quick        # 2,000 env steps, 20 evaluation episodes

Per algorithm and training seed: ``lssm train``'s loop (SAC: ``train_sac``), then the
evaluation on the same 100 fixed episodes (seeds from EVAL_SEED): average return, success
rate (final position within 5 cm and orientation within 15 degrees, the panda-gym
convention as ``lssm evaluate``), median and mean final position errors, median final
orientation error, wall time. The table gives each as mean ± std over the seeds.
The thesis (60,000 steps on real arms): -166.5, -168.6 (Monte Carlo critic), -179.5
(MBAC+RNN), -192.6 (SAC).
Every run is single-threaded; ``--jobs`` runs that many (algorithm, seed) pairs at once as
processes. Runs are resumable: rerun with the same --out; a finished run's ``result.json``
is reused when budget and episodes match.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

SAC_TUNED = {  # rl-zoo's SAC+HER settings for FetchReach (hyperparams/sac.yml) with gamma 0.98, bootstrapped over safety stops (README)
    "her": True, "her_goals": 4, "her_strategy": "future", "gamma": 0.98, "learning_rate": 1e-3,
    "net_arch": [64, 64], "ent_coef": "auto", "batch_size": 256, "train_freq": 1, "gradient_steps": 1,
    "learning_starts": 1000, "buffer_size": 1_000_000, "safety_stop": "truncation",
}
VARIANTS = {  # MBAC settings over the presets (panda-sim's: reward=decoded, horizon 10, discount 0.99)
    "MBAC+SLDS-DVBF": dict(model="slds-dvbf", policy={}),
    "MBAC+SLDS-DVBF, reward head": dict(model="slds-dvbf", policy={"reward": "head"}),
    "MBAC+SLDS-DVBF, Monte Carlo critic": dict(model="slds-dvbf", policy={"critic": "mc"}),
    "MBAC+LSTM": dict(model="lstm", policy={}),
    "SAC": dict(sac={}),  # Table A.5 as the thesis ran it
    "SAC+HER, tuned": dict(sac=SAC_TUNED),
}
EVAL_SEED = 777
METRICS = ("return_mean", "success_rate", "final_position_error_cm_median", "final_position_error_cm_mean",
           "final_orientation_error_deg_median", "wall_s")


def run_dir(out: Path, name: str, seed: int) -> Path:
    return out / name.replace(" ", "_").replace(",", "").replace("+", "-") / f"seed{seed}"


def metrics(summary: dict) -> dict:
    """The table's figures of one evaluation summary (``evaluate_policy``)."""
    pos, ori = summary.get("final_position_error_cm", {}), summary.get("final_orientation_error_deg", {})
    return {"return_mean": summary["return_mean"], "success_rate": summary.get("success", {}).get("rate", float("nan")),
            "final_position_error_cm_median": pos.get("median", float("nan")),
            "final_position_error_cm_mean": pos.get("mean", float("nan")),
            "final_orientation_error_deg_median": ori.get("median", float("nan"))}


def run_one(name: str, seed: int, out: str, env_steps: int, episodes: int) -> dict:
    """Train one algorithm with one seed (or reuse its finished result) and evaluate it."""
    import torch

    from lssm_cli.control.runtime import load_policy
    from lssm_cli.envs import make_env
    from lssm_cli.run.loop import LoopParams, run_loop
    from lssm_cli.run.policy_eval import evaluate_policy

    torch.set_num_threads(1)
    folder = run_dir(Path(out), name, seed)
    result_file = folder / "result.json"
    if result_file.exists():
        done = json.loads(result_file.read_text())
        if done["env_steps"] == env_steps and done["episodes"] == episodes:
            return done
    t0 = time.perf_counter()
    if "sac" in VARIANTS[name]:
        from lssm_cli.control.sac import train_sac

        folder.mkdir(parents=True, exist_ok=True)
        train_sac("panda-sim", env_steps, folder / "policy.ckpt", seed=seed, params=VARIANTS[name]["sac"])
    else:
        run_loop("panda-sim", folder, LoopParams(env_steps=env_steps, eval_every=max(env_steps, 1), **VARIANTS[name]), seed=seed)
    wall = time.perf_counter() - t0
    env = make_env("panda-sim")
    summary, _ = evaluate_policy(load_policy(folder / "policy.ckpt"), env, episodes, seed=EVAL_SEED)
    env.close()
    result = dict(algorithm=name, seed=seed, env_steps=env_steps, episodes=episodes, **metrics(summary), wall_s=wall)
    result_file.write_text(json.dumps(result, indent=2))
    return result


def aggregate(rows: list[dict]) -> list[dict]:
    """Mean and std over seeds of each algorithm's ``METRICS`` (in first-seen order)."""
    out = []
    for name in dict.fromkeys(r["algorithm"] for r in rows):
        mine = [r for r in rows if r["algorithm"] == name]
        agg = {"algorithm": name, "seeds": [r.get("seed") for r in mine]}
        for m in METRICS:
            v = np.array([r[m] for r in mine], dtype=float)
            agg[m] = {"mean": float(v.mean()), "std": float(v.std())}
        out.append(agg)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env-steps", type=int, default=60000)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seeds", type=int, default=3, help="training seeds 0 .. N-1 per algorithm")
    ap.add_argument("--out", default="bench-runs")
    ap.add_argument("--jobs", type=int, default=1, help="(algorithm, seed) runs at once, one process (and core) each")
    ap.add_argument("--only", action="append", choices=list(VARIANTS), help="run only this algorithm (repeatable)")
    ap.add_argument("--quick", action="store_true", help="2,000 env steps, 20 evaluation episodes")
    ap.add_argument("--skip-sac", action="store_true", help="leave out both SAC rows")
    args = ap.parse_args()
    if args.quick:
        args.env_steps, args.episodes = 2000, 20
    names = args.only or [n for n in VARIANTS if not (args.skip_sac and "sac" in VARIANTS[n])]
    tasks = [(n, s) for n in names for s in range(args.seeds)]
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn")) as pool:
        rows = list(pool.map(run_one, *zip(*[(n, s, args.out, args.env_steps, args.episodes) for n, s in tasks])))

    import torch

    from lssm_cli.control.runtime import make_collection_policy
    from lssm_cli.envs import default_robot_config, make_env
    from lssm_cli.run.policy_eval import evaluate_policy

    torch.set_num_threads(1)
    rnd, _ = evaluate_policy(make_collection_policy("random", default_robot_config("panda-sim")), make_env("panda-sim"),
                             args.episodes, seed=EVAL_SEED)
    table = aggregate(rows) + aggregate([dict(algorithm="random policy (reference)", **metrics(rnd), wall_s=0.0)])
    print(f"panda-sim, {args.env_steps} env steps, {args.episodes} evaluation episodes (seeds from {EVAL_SEED}), "
          f"{args.seeds} training seed(s), {args.jobs} job(s) at once; mean ± std over seeds")
    heads = ("avg return", "success %", "median pos cm", "mean pos cm", "median orient deg", "wall s")
    print("| algorithm | " + " | ".join(heads) + " |\n|---|" + "---|" * len(heads))
    for r in table:
        cell = lambda m, k=1.0: f"{r[m]['mean'] * k:.1f} ± {r[m]['std'] * k:.1f}"  # noqa: E731
        print(f"| {r['algorithm']} | {cell('return_mean')} | {cell('success_rate', 100)} | {cell('final_position_error_cm_median')} | "
              f"{cell('final_position_error_cm_mean')} | {cell('final_orientation_error_deg_median')} | {r['wall_s']['mean']:.0f} |")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "table36.json").write_text(json.dumps({"runs": rows, "table": table}, indent=2))


if __name__ == "__main__":
    main()
