"""Cost of planning at run time: milliseconds per control step of the MPPI and gradient
planners (``lssm_cli/control/planner.py``) against the control periods (panda-sim 100 ms,
drone 72 ms).

Run: python benchmarks/planner.py [--threads 1] [--samples 64,128,256,512] [--grad 10x10,20x10] [--repeats 20]

An MBAC agent with random weights at panda-sim's sizes (observations 16, actions 7, goal 9):
the quick start's (SLDS-DVBF ``small`` preset, MBAC ``small``: 64 units) and Table A.4's
(SLDS-DVBF ``thesis``, MBAC ``thesis``: 256 units). One ``plan`` call per control step with
MPPI's defaults but ``samples`` (horizon 5, 4 iterations, 24 policy rollouts), and the
gradient planner at each ``--grad`` HORIZONxITERATIONS; the median over ``--repeats`` calls after one warm-up call. The online filter step (about 0.3 ms)
is not included.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from lssm_cli.config.presets import MBAC_PRESETS
from lssm_cli.control.mbac import MBACAgent, MBACParams
from lssm_cli.control.planner import GradientPlanner, MPPIPlanner, Planner, PlannerParams
from lssm_cli.models.slds import SLDSDVBF, SLDSParams

OBS, ACT, GOAL = 16, 7, 9
PERIODS_MS = {"panda-sim": 100.0, "drone-sim": 72.0}


def agent(preset: str) -> MBACAgent:
    torch.manual_seed(0)
    model = SLDSDVBF(SLDSParams(**SLDSDVBF.presets[preset]), OBS, ACT, GOAL).eval()
    return MBACAgent(model, MBACParams(**MBAC_PRESETS[preset])).eval()


def ms_per_step(a: MBACAgent, planner: Planner, repeats: int) -> float:
    planner.reset(torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    x = torch.rand(1, 3, OBS, generator=g) * 2 - 1
    u = torch.rand(1, 3, ACT, generator=g) * 2 - 1
    with torch.inference_mode():
        state = a.model.filter(x, u)[:, -1]
        goal, prev, last = torch.rand(1, GOAL, generator=g) * 2 - 1, torch.zeros(1, 0), u[:, -1]
        planner.plan(state, goal, prev, last)  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            planner.plan(state, goal, prev, last)
            times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--samples", default="64,128,256,512")
    ap.add_argument("--grad", default="10x10,20x10", help="gradient planner settings, HORIZONxITERATIONS, comma-separated")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for preset in ("small", "thesis"):
        a = agent(preset)
        planners = [(f"mppi, {n} samples", MPPIPlanner(a, PlannerParams(samples=n), gamma=a.gamma))
                    for n in (int(s) for s in args.samples.split(",") if s)]
        for hi in (s for s in args.grad.split(",") if s):
            h, i = (int(v) for v in hi.split("x"))
            planners.append((f"grad, H {h}, {i} steps", GradientPlanner(a, PlannerParams(horizon=h, iterations=i), gamma=a.gamma)))
        for name, planner in planners:
            ms = ms_per_step(a, planner, args.repeats)
            rows.append({"sizes": preset, "planner": name, "threads": args.threads, "ms_per_step": round(ms, 2),
                         **{f"fits_{k}": ms < v for k, v in PERIODS_MS.items()}})
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'sizes':8} {'planner':22} {'ms/step':>8}  within 100 ms (panda) / 72 ms (drone)   [{args.threads} thread(s)]")
    for r in rows:
        print(f"{r['sizes']:8} {r['planner']:22} {r['ms_per_step']:8.1f}  {'yes' if r['fits_panda-sim'] else 'no':>5} / "
              f"{'yes' if r['fits_drone-sim'] else 'no'}")


if __name__ == "__main__":
    main()
