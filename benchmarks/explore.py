"""Exploration speed: empowerment-gain steps/s, horizon 3, 7x7 empty room (thesis 4.3.1).

Run: python benchmarks/explore.py [--steps 50000] [--baseline-steps N] [--horizon 3]
                                  [--layout examples/grids/empty-room.txt] [--no-warm]

Measured in the same run:
  * baseline: a straightforward per-action, unbatched Algorithm 2 -- recompute the whole
    predictive, compute E^T(s), then for each action copy the counts, update, rebuild the
    T-step channel and run Blahut-Arimoto on it alone (same stopping rule, uniform start);
  * lssm explore's EG (each step's candidate channels built and solved by Blahut-Arimoto in
    one compiled call, exact reuse of solved problems), the thesis's procedure and the default
    (LSSM_NATIVE=0: the numpy code instead);
  * the same with --warm-start (opt-in; not the uniform start of the thesis).
Both run ``--steps`` steps unless ``--baseline-steps`` shortens the baseline, and the rates
are compared over the same (first) steps: later steps are slower, as Blahut-Arimoto needs
more iterations once the model knows more. The actions the baseline chose are checked
against the batched run's (they agree step for step: both build each candidate model
explicitly, both use the tie rule of lssm explore, and the compiled loop's values agree with
numpy's to about 1e-14). Wall-clock and CPU-time rates are both printed, with the load.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from lssm_cli.explore import native
from lssm_cli.explore.explorers import EG_TIE_TOL, equivalent_candidates, first_best
from lssm_cli.explore.grid import GridEnv, load_grid
from lssm_cli.explore.run import ExplorationRun, ExploreConfig

ROOT = Path(__file__).resolve().parents[1]


def ba_single(chan: np.ndarray, tol: float = 1e-6, max_iter: int = 1000) -> float:
    """Textbook Blahut-Arimoto on one channel (N, M), uniform start, nats."""
    n = chan.shape[0]
    neg_h = (chan * np.log(np.where(chan > 0, chan, 1.0))).sum(1)
    q = np.full(n, 1.0 / n)
    prev = None
    for _ in range(max_iter + 1):
        r = q @ chan
        d = neg_h - chan @ np.log(np.maximum(r, 1e-300))
        est = float(q @ d)
        if prev is not None and abs(est - prev) < tol:
            break
        prev = est
        q = q * np.exp(d)
        q /= q.sum()
    return est


def channel(pred: np.ndarray, s: int, horizon: int) -> np.ndarray:
    chan = pred[s]
    for _ in range(1, horizon):
        chan = (chan @ pred.reshape(pred.shape[0], -1)).reshape(-1, pred.shape[2])
    return chan


def _clocks() -> np.ndarray:
    return np.array([time.perf_counter(), time.process_time()])


def baseline(world, horizon: int, steps: int, seed: int, alpha: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Per-action, unbatched Algorithm 2 (deterministic layouts: one sample per action)."""
    s_n, a_n = world.num_states, world.num_actions
    env = GridEnv(world, np.random.default_rng(seed))
    counts = np.zeros((s_n, a_n, s_n))
    actions = np.zeros(steps, dtype=np.int64)
    t0 = _clocks()
    for t in range(steps):
        s = env.state
        pred = (counts + alpha) / (counts.sum(-1, keepdims=True) + s_n * alpha)
        e_old = ba_single(channel(pred, s, horizon))
        outcomes = env.try_actions(1)[:, 0]
        # the same grouping of candidates that are equal by symmetry, so exact ties stay exact
        rep, inv = equivalent_candidates(counts.astype(np.int64), s, np.arange(a_n), outcomes, horizon)
        e_new = np.empty(len(rep))
        for i, a in enumerate(rep):
            c2 = counts.copy()
            c2[s, a, outcomes[a]] += 1
            pred2 = (c2 + alpha) / (c2.sum(-1, keepdims=True) + s_n * alpha)
            e_new[i] = ba_single(channel(pred2, s, horizon))
        gains = e_new[inv] - e_old
        best = first_best(gains, EG_TIE_TOL)  # the same tie rule as lssm explore
        s2, _ = env.step(best)
        counts[s, best, s2] += 1
        actions[t] = best
    return steps / (_clocks() - t0), actions


def lssm_run(world, horizon: int, steps: int, seed: int, warm: bool, prefix: int):
    """(wall, CPU) steps/s over all steps and over the first ``prefix`` steps, actions, visits."""
    run = ExplorationRun(world, ExploreConfig(criterion="eg", horizon=horizon, steps=steps, seed=seed, warm_start=warm))
    at_prefix = []

    def mark(done, total, rate):
        if done == prefix and not at_prefix:
            at_prefix.append(_clocks())

    t0 = _clocks()
    run.advance(on_progress=mark, progress_every=0.0)
    t1 = _clocks()
    return steps / (t1 - t0), prefix / (at_prefix[0] - t0), run.actions.astype(np.int64), run.visit_counts()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=50_000, help="EG steps of lssm explore (thesis: 50,000)")
    ap.add_argument("--baseline-steps", type=int, default=0, help="steps of the slow baseline (default: --steps); both are then compared on these first steps")
    ap.add_argument("--horizon", type=int, default=3)
    ap.add_argument("--layout", default=str(ROOT / "examples/grids/empty-room.txt"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-warm", action="store_true", help="skip the --warm-start measurement")
    args = ap.parse_args()
    world = load_grid(args.layout)
    nb = min(args.baseline_steps or args.steps, args.steps)
    base_rate, base_actions = baseline(world, args.horizon, nb, args.seed)
    rate, rate_nb, actions, visits = lssm_run(world, args.horizon, args.steps, args.seed, warm=False, prefix=nb)
    agree = int(np.argmax(np.r_[base_actions != actions[:nb], True]))
    print(f"EG, horizon {args.horizon}, {world.name} ({world.num_states} states), seed {args.seed}")
    print(f"Blahut-Arimoto loop: {'compiled' if native.kernel() is not None else 'numpy (no compiled loop)'};"
          f" load before: {os.getloadavg()[0]:.2f}")
    print("steps/s by the wall clock and per CPU-second of this process (the CPU figure is the")
    print("steadier one on a shared machine); ratios against the baseline of this run")
    print(f"{'case':<42}{'steps':>8}{'steps/s':>10}{'ratio':>8}{'CPU':>10}{'ratio':>8}")

    def row(name, n, r, ratio=True):
        tail = f"{r[0] / base_rate[0]:>8.2f}{r[1]:>10.1f}{r[1] / base_rate[1]:>8.2f}" if ratio else f"{'':>8}{r[1]:>10.1f}"
        print(f"{name:<42}{n:>8}{r[0]:>10.1f}" + tail)

    row("per-action unbatched baseline", nb, base_rate)
    row("lssm explore (batched, uniform start)", nb, rate_nb)
    if nb != args.steps:
        row("lssm explore (batched, uniform start)", args.steps, rate, ratio=False)
    if not args.no_warm:
        wrate, wrate_nb, _, wvisits = lssm_run(world, args.horizon, args.steps, args.seed, warm=True, prefix=nb)
        row("lssm explore --warm-start", nb, wrate_nb)
        if nb != args.steps:
            row("lssm explore --warm-start", args.steps, wrate, ratio=False)
    print(f"the batched run chose the baseline's action in the first {agree} of {nb} steps" + (" (all)" if agree == nb else ""))
    print(f"cells visited in {args.steps} steps: {int((visits > 0).sum())} of {world.num_states}"
          + (f"; with --warm-start {int((wvisits > 0).sum())}" if not args.no_warm else ""))
    print(f"speed-up over the baseline on the same {nb} steps: {rate_nb[0] / base_rate[0]:.2f}x"
          f" (CPU time: {rate_nb[1] / base_rate[1]:.2f}x)"
          + (f"; --warm-start: {wrate_nb[0] / base_rate[0]:.2f}x" if not args.no_warm else "")
          + f"; load after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
