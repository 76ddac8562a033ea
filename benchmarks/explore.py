"""Exploration speed: empowerment-gain steps/s, horizon 3, 7x7 empty room (thesis 4.3.1).

Run: python benchmarks/explore.py [--steps 50000] [--baseline-steps N] [--horizon 3]
                                  [--layout examples/grids/empty-room.txt] [--no-warm]

Measured in the same run:
  * baseline: a straightforward per-action, unbatched Algorithm 2 -- recompute the whole
    predictive, compute E^T(s), then for each action copy the counts, update, rebuild the
    T-step channel and run Blahut-Arimoto on it alone (same stopping rule, uniform start);
  * lssm explore's EG (batched Blahut-Arimoto over all candidates, exact reuse of solved
    problems), the thesis's procedure and the default;
  * the same with --warm-start (opt-in; not the uniform start of the thesis).
Both run ``--steps`` steps unless ``--baseline-steps`` shortens the baseline, and the rates
are compared over the same (first) steps: later steps are slower, as Blahut-Arimoto needs
more iterations once the model knows more. The actions the baseline chose are checked
against the batched run's (they agree step for step: both build each candidate model
explicitly, and batched Blahut-Arimoto gives the same bits as one problem at a time).
The full benchmark takes about 40 minutes on one core.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from lssm_cli.explore.explorers import equivalent_candidates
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


def baseline(world, horizon: int, steps: int, seed: int, alpha: float = 0.01) -> tuple[float, np.ndarray]:
    """Per-action, unbatched Algorithm 2 (deterministic layouts: one sample per action)."""
    s_n, a_n = world.num_states, world.num_actions
    env = GridEnv(world, np.random.default_rng(seed))
    counts = np.zeros((s_n, a_n, s_n))
    actions = np.zeros(steps, dtype=np.int64)
    t0 = time.perf_counter()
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
        best = int(np.argmax(gains))
        s2, _ = env.step(best)
        counts[s, best, s2] += 1
        actions[t] = best
    return steps / (time.perf_counter() - t0), actions


def lssm_run(world, horizon: int, steps: int, seed: int, warm: bool, prefix: int):
    """steps/s over all steps and over the first ``prefix`` steps, actions, visits."""
    run = ExplorationRun(world, ExploreConfig(criterion="eg", horizon=horizon, steps=steps, seed=seed, warm_start=warm))
    at_prefix = []

    def mark(done, total, rate):
        if done == prefix and not at_prefix:
            at_prefix.append(time.perf_counter())

    t0 = time.perf_counter()
    run.advance(on_progress=mark, progress_every=0.0)
    t1 = time.perf_counter()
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
    print(f"{'case':<42}{'steps':>8}{'steps/s':>10}{'ratio':>8}")
    print(f"{'per-action unbatched baseline':<42}{nb:>8}{base_rate:>10.1f}{1.0:>8.2f}")
    print(f"{'lssm explore (batched, uniform start)':<42}{nb:>8}{rate_nb:>10.1f}{rate_nb / base_rate:>8.2f}")
    if nb != args.steps:
        print(f"{'lssm explore (batched, uniform start)':<42}{args.steps:>8}{rate:>10.1f}{'':>8}")
    if not args.no_warm:
        wrate, wrate_nb, _, wvisits = lssm_run(world, args.horizon, args.steps, args.seed, warm=True, prefix=nb)
        print(f"{'lssm explore --warm-start':<42}{nb:>8}{wrate_nb:>10.1f}{wrate_nb / base_rate:>8.2f}")
        if nb != args.steps:
            print(f"{'lssm explore --warm-start':<42}{args.steps:>8}{wrate:>10.1f}{'':>8}")
    print(f"the batched run chose the baseline's action in the first {agree} of {nb} steps" + (" (all)" if agree == nb else ""))
    print(f"cells visited in {args.steps} steps: {int((visits > 0).sum())} of {world.num_states}"
          + (f"; with --warm-start {int((wvisits > 0).sum())}" if not args.no_warm else ""))
    print(f"speed-up over the baseline on the same {nb} steps: {rate_nb / base_rate:.2f}x"
          + (f" (--warm-start: {wrate_nb / base_rate:.2f}x)" if not args.no_warm else ""))


if __name__ == "__main__":
    main()
