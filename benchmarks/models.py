"""Model speed: training throughput of SLDS-DVBF vs RSSM, and online filter latency.

Run: python benchmarks/models.py [--threads 2] [--quick]

Training: sequence steps per second (batch x window / seconds per Adam step, loss, backward,
gradient clipping and update as in ``lssm fit-model``) on random data (obs 16, act 7, goal
9), best of a few repeats with the models alternating, ``--threads`` torch threads. Two
pairings of "equal latent size" (the flat state: SLDS [z, s], RSSM [h, z]):
  (a) small widths: SLDS z 32, s 16, 16 systems, hidden 64, LSTM 64 (state 48) vs RSSM
      z 16, h 32, hidden 64 (state 48), both one residual block;
  (b) thesis sizes: the SLDS ``thesis`` preset (state 128) vs the RSSM ``thesis`` preset
      (state 320) and vs the RSSM thesis preset with z 64, h 64 (state 128).
The SLDS-DVBF trains with its default ``fused=true`` (the filter recursion as one autograd node
with a hand-written backward, ``lssm_cli/models/slds_fused.py``, its time loops in C++ where
they build; ``LSSM_NATIVE=0`` measures the Python loops); pairing (a) also shows it with
``fused=false`` (plain autograd) for reference.
The baseline of each ratio is the RSSM measured in the same run; the target is SLDS/RSSM
>= 1.5.

Arithmetic: the dense matmul peak of the machine (float32 ``torch.mm``, 1024 x 1024, the same
threads, best of a few) and each model's achieved GFLOP/s per training step (matmul FLOPs of
one forward + backward counted by ``torch.utils.flop_counter.FlopCounterMode``, times the
measured steps/s), side by side. The fused SLDS-DVBF node runs its loops in C++ custom ops,
which the counter cannot see: its FLOPs are counted on the same step with the node's
Python reference loops (``slds_fused._forward_loop`` / ``_backward_loop``, the same
``addmm`` / ``mm`` / ``bmm`` calls the C++ loops make), the timing is the C++ one. Torch's
fused LSTM kernel (q_meas of the SLDS-DVBF) has no formula in the counter: LSTM layers are
counted analytically, 8 H (I + H) per step and sample forward and twice that backward. Only
matmul-like work is counted (the counter's convention); elementwise work is not.

Latency: one online filter step at batch 1 of the default (small) SLDS-DVBF on one thread,
steady state (t >= init_steps): eager ``filter_step`` under ``torch.inference_mode``, the
same step traced with TorchScript (frozen, and optimised for inference), and ``FastFilter``
(numpy, float64 and float32); microseconds per step and ratios against eager; target <= 50 us.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch

from lssm_cli.models.base import Batch, LatentModel
from lssm_cli.models.deploy import FastFilter
from lssm_cli.models.native import fused_ops
from lssm_cli.models.rssm import RSSM, RSSMParams
from lssm_cli.models.slds import SLDSDVBF, SLDSParams

OBS, ACT, GOAL = 16, 7, 9
TRAIN_TARGET = 1.5
LATENCY_TARGET_US = 50.0


# -- training throughput ------------------------------------------------------------------
def slds(preset: str, **over) -> SLDSDVBF:
    return SLDSDVBF(SLDSParams(**{**SLDSDVBF.presets[preset], **over}), OBS, ACT, GOAL)


def rssm(preset: str, **over) -> RSSM:
    return RSSM(RSSMParams(**{**RSSM.presets[preset], **over}), OBS, ACT, GOAL)


def random_batch(batch: int, steps: int, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.rand(batch, steps, OBS, generator=g) * 2 - 1, torch.rand(batch, steps, ACT, generator=g) * 2 - 1,
                 -torch.rand(batch, steps, generator=g), torch.rand(batch, steps, GOAL, generator=g) * 2 - 1)


class Trainer:
    """A model with its Adam optimiser; ``rate(n)`` times n training steps."""

    def __init__(self, model: LatentModel, batch: Batch):
        self.model, self.batch = model.train(), batch
        self.opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        self.step_count = 0

    def step(self) -> None:
        loss, _ = self.model.loss(self.batch, self.step_count)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 100.0)
        self.opt.step()
        self.step_count += 1

    def rate(self, n: int) -> float:
        """Sequence steps per second over n training steps."""
        t0 = time.perf_counter()
        for _ in range(n):
            self.step()
        b, t = self.batch.x.shape[:2]
        return n * b * t / (time.perf_counter() - t0)


def matmul_peak(threads: int, n: int = 1024, repeats: int = 5) -> float:
    """GFLOP/s of a float32 (n, n) @ (n, n) torch.mm on ``threads`` threads, best of ``repeats``."""
    torch.set_num_threads(threads)
    a, b = torch.rand(n, n), torch.rand(n, n)
    a @ b  # warm-up
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(4):
            a @ b
        best = max(best, 4 * 2 * n**3 / (time.perf_counter() - t0) / 1e9)
    return best


def step_flops(model: LatentModel, batch: Batch) -> int:
    """Matmul FLOPs of one training step's forward + backward (the fused SLDS-DVBF node counted
    on its Python reference loops, which make the same matmul calls as the C++ ones)."""
    from unittest import mock

    from torch.utils.flop_counter import FlopCounterMode

    from lssm_cli.models import slds_fused

    lstm_flops = []

    def count_lstm(module, args, out):  # the counter has no formula for torch's fused LSTM kernel
        x = args[0]
        steps = x.shape[0] * x.shape[1] if x.dim() == 3 else x.shape[0]
        h, size = module.hidden_size, module.input_size
        per_step = sum(8 * h * ((size if layer == 0 else h * (1 + module.bidirectional)) + h)
                       for layer in range(module.num_layers)) * (1 + module.bidirectional)
        lstm_flops.append(3 * per_step * steps)  # forward, and backward twice that

    hooks = [m.register_forward_hook(count_lstm) for m in model.modules() if isinstance(m, torch.nn.LSTM)]
    model.zero_grad(set_to_none=True)
    try:
        with mock.patch.object(slds_fused, "fused_ops", lambda: None), FlopCounterMode(display=False) as counter:
            loss, _ = model.loss(batch, 0)
            loss.backward()
    finally:
        for hook in hooks:
            hook.remove()
    model.zero_grad(set_to_none=True)
    return counter.get_total_flops() + sum(lstm_flops)


def best_rates(models: dict[str, LatentModel], batch: Batch, steps: int, repeats: int) -> dict[str, float]:
    """Best rate of each model over ``repeats`` rounds, the models alternating in each."""
    torch.manual_seed(0)
    trainers = {name: Trainer(m, batch) for name, m in models.items()}
    for tr in trainers.values():  # warm-up: allocator, autograd graph caches
        tr.step()
    best = dict.fromkeys(trainers, 0.0)
    for r in range(repeats):
        names = list(trainers) if r % 2 == 0 else list(reversed(trainers))
        for name in names:
            best[name] = max(best[name], trainers[name].rate(steps))
    return best


def training(args) -> None:
    torch.set_num_threads(args.threads)
    batch = random_batch(args.batch, args.window)
    pairings = {
        "(a) small widths, state 48": {
            "SLDS z32 s16 M16 h64 L64": slds("small", z_dim=32, s_dim=16, num_systems=16, hidden=64, lstm_hidden=64),
            "RSSM z16 h32 hidden64": rssm("small", z_dim=16, h_dim=32, hidden=64),
            "SLDS as above, fused=false": slds("small", z_dim=32, s_dim=16, num_systems=16, hidden=64, lstm_hidden=64,
                                               fused=False),
        },
        "(b) thesis sizes": {
            "SLDS thesis (state 128)": slds("thesis"),
            "RSSM thesis (state 320)": rssm("thesis"),
            "RSSM thesis z64 h64 (state 128)": rssm("thesis", z_dim=64, h_dim=64),
        },
    }
    loops = "C++ (slds_fused.cpp)" if fused_ops() is not None else "Python (C++ loops off or not built)"
    peak = matmul_peak(args.threads)
    print(f"training throughput: batch {args.batch} x {args.window} steps, {args.threads} torch threads, "
          f"best of {args.repeats} x {args.train_steps} Adam steps; fused recursion loops: {loops}")
    print(f"dense matmul peak (float32 1024 x 1024 torch.mm, {args.threads} threads): {peak:.1f} GFLOP/s")
    print(f"{'model':<34}{'state':>6}{'params':>10}{'seq steps/s':>13}{'SLDS/this':>11}"
          f"{'GFLOP/step':>12}{'GFLOP/s':>9}{'of peak':>9}")
    for title, models in pairings.items():
        rates = best_rates(models, batch, args.train_steps, args.repeats)
        (slds_name, slds_rate), *others = rates.items()
        print(title)
        for name, rate in rates.items():
            m = models[name]
            n_params = sum(p.numel() for p in m.parameters())
            ratio = "" if name == slds_name else f"{slds_rate / rate:>11.2f}"
            gflop = step_flops(m, batch) / 1e9
            achieved = gflop * rate / (args.batch * args.window)
            print(f"  {name:<32}{m.state_dim:>6}{n_params:>10}{rate:>13.0f}{ratio:>11}"
                  f"{gflop:>12.3f}{achieved:>9.1f}{achieved / peak:>9.0%}")
        for name, rate in others:
            if name.startswith("SLDS"):
                continue
            met = "met" if slds_rate / rate >= TRAIN_TARGET else "NOT met"
            print(f"  SLDS / {name}: {slds_rate / rate:.2f}x (target >= {TRAIN_TARGET}x: {met})")


# -- filter latency -----------------------------------------------------------------------
class SteadyStep(torch.nn.Module):
    """``SLDSDVBF.filter_step`` for t >= max(init_steps, 2), sample=False, as a pure tensor
    function (state, h, c, u_prev, x) -> (state, h, c) that TorchScript can trace."""

    def __init__(self, model: SLDSDVBF):
        super().__init__()
        self.m = model

    def forward(self, state, h, c, u_prev, x):
        m = self.m
        z, s = m.split(state)
        z_meas, s_meas, (h, c) = m._measure(x.unsqueeze(1), u_prev.unsqueeze(1), lstm_state=(h, c))
        consts = m.window_constants()
        g_u = m.action_term(u_prev, consts)
        z, s, _ = m.fuse_step(z, s, u_prev, (z_meas[0][:, 0], z_meas[1][:, 0]), (s_meas[0][:, 0], s_meas[1][:, 0]),
                              g_u, consts, first=False)
        return torch.cat([z, s], -1), h, c


def latency(args) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = slds("small").eval()
    k, n = max(model.params.init_steps, 2), args.latency_steps  # steady state from t = 2
    g = torch.Generator().manual_seed(1)
    xs = torch.rand(k + n, 1, OBS, generator=g) * 2 - 1
    us = torch.rand(k + n, 1, ACT, generator=g) * 2 - 1
    xs_np, us_np = [x[0].numpy() for x in xs], [u[0].numpy() for u in us]

    with torch.inference_mode():
        start = model.initial_belief(1)
        for t in range(k):
            start = model.filter_step(start, us[t - 1] if t else torch.zeros(1, ACT), xs[t])
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TracerWarnings: the temperature and shapes become constants
        example = (start.state, *start.memory, us[k - 1], xs[k])
        frozen = torch.jit.freeze(torch.jit.trace(SteadyStep(model), example).eval())
        optimised = torch.jit.optimize_for_inference(torch.jit.trace(SteadyStep(model), example).eval())

    def eager():
        belief = start
        t0 = time.perf_counter()
        with torch.inference_mode():
            for t in range(k, k + n):
                belief = model.filter_step(belief, us[t - 1], xs[t])
        return time.perf_counter() - t0, belief.state[0].numpy()

    def traced(fn):
        def run():
            state, (h, c) = start.state, start.memory
            t0 = time.perf_counter()
            with torch.inference_mode():
                for t in range(k, k + n):
                    state, h, c = fn(state, h, c, us[t - 1], xs[t])
            return time.perf_counter() - t0, state[0].numpy()
        return run

    def fast(dtype):
        f = FastFilter.from_model(model, dtype=dtype)

        def run():
            f.reset()
            for t in range(k):
                f.step(us_np[t - 1] if t else None, xs_np[t])
            t0 = time.perf_counter()
            for t in range(k, k + n):
                state = f.step(us_np[t - 1], xs_np[t])
            return time.perf_counter() - t0, state
        return run

    variants = {
        "eager filter_step (inference_mode)": eager,
        "TorchScript trace + freeze": traced(frozen),
        "TorchScript optimize_for_inference": traced(optimised),
        "FastFilter numpy float64": fast(np.float64),
        "FastFilter numpy float32": fast(np.float32),
    }
    best = dict.fromkeys(variants, float("inf"))
    final = {}
    for r in range(args.latency_repeats):
        for name in (list(variants) if r % 2 == 0 else reversed(list(variants))):
            sec, final[name] = variants[name]()
            best[name] = min(best[name], sec / n)
    ref_us, ref_state = best["eager filter_step (inference_mode)"] * 1e6, final["eager filter_step (inference_mode)"]
    print(f"\nfilter latency, batch 1, small SLDS-DVBF (state {model.state_dim}), 1 thread, best of "
          f"{args.latency_repeats} x {n} steady-state steps")
    print(f"{'variant':<38}{'us/step':>9}{'vs eager':>10}{'speed-up':>10}{'max |diff|':>12}")
    for name, sec in best.items():
        us = sec * 1e6
        diff = float(np.abs(final[name] - ref_state).max())
        print(f"{name:<38}{us:>9.1f}{us / ref_us:>10.3f}{ref_us / us:>9.1f}x{diff:>12.1e}")
    fastest = min(best["FastFilter numpy float64"], best["FastFilter numpy float32"]) * 1e6
    met = "met" if fastest <= LATENCY_TARGET_US else "NOT met"
    print(f"FastFilter: {fastest:.1f} us/step (target <= {LATENCY_TARGET_US:.0f} us: {met})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="torch threads for training (latency always uses 1)")
    ap.add_argument("--batch", type=int, default=64, help="training windows per batch")
    ap.add_argument("--window", type=int, default=64, help="training window length (steps)")
    ap.add_argument("--quick", action="store_true", help="smoke run: one short repeat of everything")
    ap.add_argument("--skip-training", action="store_true", help="latency only")
    args = ap.parse_args()
    args.train_steps, args.repeats = (1, 1) if args.quick else (3, 3)
    args.latency_steps, args.latency_repeats = (50, 2) if args.quick else (200, 7)
    if args.quick:
        args.batch, args.window = min(args.batch, 8), min(args.window, 16)
    if not args.skip_training:
        training(args)
    latency(args)


if __name__ == "__main__":
    main()
