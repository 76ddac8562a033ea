"""Latency of one control step (filter + policy) at batch 1 on one thread: eager torch, the
numpy ``FastFilter`` with a numpy policy, and the ``lssm export`` graph in onnxruntime.

Run: python benchmarks/deploy.py [--presets small,thesis] [--n 2000] [--json]

An MBAC agent with random weights at panda-sim's sizes (observations 16, actions 7, goal 9,
the built-in panda-sim robot config): SLDS-DVBF and MBAC ``small`` (the quick start's) and
``thesis`` (Table A.4). Per path, the best of 5 runs of ``--n`` steps (``filter_latency``):
* eager: ``SLDSDVBF.filter_step(sample=False)`` + ``MBACAgent.act(sample=False)``;
* numpy: ``FastFilter.step`` + the policy's mean action in numpy (float64);
* onnxruntime: ``step.onnx`` through ``run_policy.ExportedPolicy.act``, which also normalises
  the raw observation and scales the action (the other two start from normalised inputs).
The step after the initial window (t >= 2) is timed. Needs ``pip install 'lssm[export]'``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import tempfile
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one thread for numpy's BLAS too (set before numpy loads)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from lssm_cli.config import builtin_robot_config  # noqa: E402
from lssm_cli.config.presets import MBAC_PRESETS  # noqa: E402
from lssm_cli.control.mbac import MBACAgent, MBACParams  # noqa: E402
from lssm_cli.deploy import export as E  # noqa: E402
from lssm_cli.models.checkpoint import MBACPolicyMeta, ModelDims, save_checkpoint  # noqa: E402
from lssm_cli.models.deploy import FastFilter, ReferenceFilter, filter_latency  # noqa: E402
from lssm_cli.models.slds import SLDSDVBF, SLDSParams  # noqa: E402
from lssm_cli.models.train import FitConfig  # noqa: E402

OBS, ACT, GOAL = 16, 7, 9
PERIOD_US = 100_000.0  # panda-sim's control period


def agent(preset: str) -> MBACAgent:
    torch.manual_seed(0)
    model = SLDSDVBF(SLDSParams(**SLDSDVBF.presets[preset]), OBS, ACT, GOAL).eval()
    return MBACAgent(model, MBACParams(**MBAC_PRESETS[preset])).eval()


class NumpyPolicy:
    """The MBAC policy's mean action tanh(mean) (``Policy.forward(sample=False)``) in numpy."""

    def __init__(self, a: MBACAgent, goal: np.ndarray):
        layers = [m for m in a.policy.net if isinstance(m, torch.nn.Linear)]
        self.w = [m.weight.detach().double().numpy().T.copy() for m in layers]
        self.b = [m.bias.detach().double().numpy().copy() for m in layers]
        self.inp = np.zeros(a.model.state_dim + GOAL)
        self.inp[a.model.state_dim :] = goal
        self.state = self.inp[: a.model.state_dim]
        self.act_dim = a.command_dim

    def __call__(self, state: np.ndarray) -> np.ndarray:
        self.state[:] = state
        h = self.inp
        for w, b in zip(self.w[:-1], self.b[:-1]):
            h = np.tanh(h @ w + b)
        return np.tanh((h @ self.w[-1] + self.b[-1])[: self.act_dim])


def save_policy(a: MBACAgent, preset: str, path: Path) -> Path:
    """``a`` as an MBAC policy checkpoint for panda-sim (what ``lssm export`` reads)."""
    robot = builtin_robot_config("panda-sim")
    m = a.model
    meta = MBACPolicyMeta(env_id="lssm/PandaReach-v0", step=0, seed=0, params=MBACParams(**MBAC_PRESETS[preset]).model_dump(),
                          model_checkpoint="-", model_kind=m.name, model_step=0,
                          model_fit_config=FitConfig(model=m.name, preset=preset).model_dump(),
                          model_dims=ModelDims(obs=OBS, act=ACT, goal=GOAL, state=m.state_dim), robot_config=json.loads(robot.to_json()))
    save_checkpoint(path, meta, a)
    return path


def load_runtime(path: Path):
    spec = importlib.util.spec_from_file_location("run_policy", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def measure(preset: str, n: int) -> dict[str, float]:
    a = agent(preset)
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.5, 0.5, OBS).astype(np.float32)
    goal = rng.uniform(-0.5, 0.5, GOAL).astype(np.float32)
    u = np.zeros(ACT, np.float32)

    ref = ReferenceFilter(a.model)
    for _ in range(3):
        ref.step(u, x)
    g_t, cond_prev = torch.from_numpy(goal)[None], torch.zeros(1, ACT)

    def eager():
        with torch.inference_mode():
            s = torch.from_numpy(ref.step(u, x))[None]
            ref._belief.t = 2  # stay in the steady state
            return a.act(s, g_t, cond_prev, sample=False)

    fast = FastFilter(a.model)
    for _ in range(3):
        fast.step(u, x)
    pol = NumpyPolicy(a, goal)

    def numpy_path():
        s = fast.step(u, x)
        fast.t = 2
        return pol(s)

    with tempfile.TemporaryDirectory() as tmp:
        ckpt = save_policy(a, preset, Path(tmp) / "policy.ckpt")
        E.export_checkpoint(ckpt, Path(tmp) / "export", formats=["onnx"])
        runtime = load_runtime(E.RUNTIME).ExportedPolicy(Path(tmp) / "export", threads=1)
        flat = np.asarray(runtime.manifest["observation"]["example"], np.float32)
        for _ in range(3):
            runtime.act(flat)
        ort_us = 1e6 * filter_latency(lambda: runtime.act(flat), n)
    return {"eager_us": 1e6 * filter_latency(eager, n), "numpy_us": 1e6 * filter_latency(numpy_path, n), "onnxruntime_us": ort_us}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="small,thesis")
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = {p: measure(p, args.n) for p in args.presets.split(",")}
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'preset':8} {'eager us':>10} {'numpy us':>10} {'ort us':>10} {'eager/numpy':>12} {'eager/ort':>10} {'period/ort':>11}")
    for p, r in rows.items():
        print(f"{p:8} {r['eager_us']:10.1f} {r['numpy_us']:10.1f} {r['onnxruntime_us']:10.1f} "
              f"{r['eager_us'] / r['numpy_us']:12.1f} {r['eager_us'] / r['onnxruntime_us']:10.1f} {PERIOD_US / r['onnxruntime_us']:11.0f}")


if __name__ == "__main__":
    main()
