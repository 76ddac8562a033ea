"""Run a policy exported by ``lssm export``: observations in, actions out, one step per
control period. Needs only numpy and onnxruntime (copy this directory to the robot computer).

    python run_policy.py DIR --demo 100     # 100 steps on the manifest's example observation, timed
    python run_policy.py DIR --jsonl        # one JSON object of raw streams per stdin line -> one action per stdout line

From Python::

    from run_policy import ExportedPolicy, control_loop
    policy = ExportedPolicy("DIR")
    policy.reset()                               # at the start of every episode
    action = policy.act({"joint_angles": [...], ...})   # raw streams, physical units

``act`` runs ``init.onnx`` on the first observation of an episode and ``step.onnx`` after
it; the graph's state (the belief, ``manifest["belief"]``) is held here between steps.
Pass ``prev_action`` when the robot applied something else than the last action returned
(a safety layer clipped it): the filter must see what the robot did. ``control_loop`` paces
read -> act -> send on a monotonic clock, counts overruns and sends ``safe_action`` when it
stops for any reason.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort


class ExportedPolicy:
    """The exported graphs of ``directory`` behind ``reset()`` / ``act(observation)``."""

    def __init__(self, directory: str | Path, threads: int = 1):
        self.dir = Path(directory)
        self.manifest = json.loads((self.dir / "manifest.json").read_text())
        graphs = self.manifest["graphs"]
        if "onnx" not in graphs["step"]:
            raise SystemExit(f"{self.dir}: exported without ONNX graphs (lssm export --format onnx)")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        load = lambda name: ort.InferenceSession(str(self.dir / graphs[name]["onnx"]), opts, providers=["CPUExecutionProvider"])  # noqa: E731
        self.init, self.step = load("init"), load("step")
        self.streams = self.manifest["observation"]["streams"]
        self.output_name = self.manifest["output"]["name"]
        self.x = np.zeros((1, self.manifest["observation"]["size"]), np.float32)
        self.safe_action = np.asarray(self.manifest["actions"]["safe_action"], np.float32)
        self.reset()

    def reset(self) -> None:
        """Forget the episode: the next ``act`` is its first observation."""
        self.belief: np.ndarray | None = None
        self.last: np.ndarray | None = None
        self.history: dict[str, list[np.ndarray]] = {}

    def observation(self, obs) -> np.ndarray:
        """The flat raw observation (1, size) of a dict of raw streams (or a flat array). A
        stream the manifest reads as a window of n per-step values, given one value, is
        stacked here: the last n, oldest first, the first repeated until n arrived."""
        if not isinstance(obs, dict):
            self.x[0] = np.asarray(obs, np.float32).reshape(-1)
            return self.x
        for s in self.streams:
            v = np.asarray(obs[s["name"]], np.float32)
            shape = tuple(s["shape"])
            if v.shape != shape and len(shape) == 2 and v.shape == shape[1:]:
                h = self.history.setdefault(s["name"], [])
                h.append(v)
                del h[: max(0, len(h) - shape[0])]
                v = np.stack([h[0]] * (shape[0] - len(h)) + h)
            self.x[0, s["offset"] : s["offset"] + s["size"]] = v.reshape(-1)
        return self.x

    def act(self, obs, prev_action=None) -> np.ndarray:
        """The action (the policy's mean, physical units) after observation ``obs``; for an
        exported model, the filtered state instead. ``prev_action``: what the robot applied
        after the previous observation (default: what this returned then)."""
        x = self.observation(obs)
        if self.belief is None:
            out, self.belief = self.init.run(None, {"observation": x})
        else:
            if prev_action is None and self.last is None:
                raise ValueError("an exported filter needs prev_action (the action applied after the previous observation)")
            u = self.last if prev_action is None else np.asarray(prev_action, np.float32).reshape(1, -1)
            out, self.belief = self.step.run(None, {"observation": x, "prev_action": u, "belief": self.belief})
        if self.output_name == "action":
            self.last = out
        return out[0]


def control_loop(policy: ExportedPolicy, read_observation, send_action, period: float | None = None,
                 steps: int | None = None) -> dict:
    """Every ``period`` seconds (default: the manifest's control period): ``read_observation()``
    (None ends the loop), ``policy.act``, ``send_action(action)``. A step that ends after its
    deadline is an overrun (the clock restarts from now, no catch-up burst). Whatever ends the
    loop (None, ``steps``, Ctrl-C, an exception) sends ``policy.safe_action`` last. Returns
    timing statistics of ``act`` in microseconds and the overrun count."""
    period = policy.manifest["control_period"] if period is None else period
    latencies, overruns, i = [], 0, 0
    deadline = time.monotonic()
    try:
        while steps is None or i < steps:
            obs = read_observation()
            if obs is None:
                break
            t0 = time.perf_counter()
            action = policy.act(obs)
            latencies.append(time.perf_counter() - t0)
            send_action(action)
            i += 1
            deadline += period
            wait = deadline - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            else:
                overruns += 1
                deadline = time.monotonic()
    finally:
        send_action(policy.safe_action)
    us = np.asarray(latencies) * 1e6 if latencies else np.zeros(1)
    return {"steps": i, "overruns": overruns, "act_us_mean": float(us.mean()), "act_us_p50": float(np.percentile(us, 50)),
            "act_us_p99": float(np.percentile(us, 99)), "act_us_max": float(us.max()), "period_s": period}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dir", help="the directory lssm export wrote")
    p.add_argument("--demo", type=int, metavar="N", help="run N steps on the manifest's example observation, paced, and print timing")
    p.add_argument("--jsonl", action="store_true", help="read one JSON object of raw streams per stdin line, write the action as a JSON list per stdout line (unpaced; a line {\"reset\": true} starts an episode)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")
    args = p.parse_args(argv)
    policy = ExportedPolicy(args.dir, args.threads)
    if args.jsonl:
        for line in sys.stdin:
            msg = json.loads(line)
            if msg.get("reset"):
                policy.reset()
                continue
            print(json.dumps(policy.act(msg).tolist()), flush=True)
        return 0
    example = np.asarray(policy.manifest["observation"]["example"], np.float32)
    stats = control_loop(policy, lambda: example, lambda a: None, steps=args.demo or 100)
    print(json.dumps(stats), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
