"""``lssm export``: a policy (or a model: its filter alone) as graphs for deployment.

The output directory holds, per format, ``init`` and ``step`` graphs (``deploy.graph``:
``init.onnx`` / ``step.onnx`` run by onnxruntime, ``init.pt2`` / ``step.pt2`` loaded by
``torch.export.load``), ``manifest.json`` (``manifest``) and ``run_policy.py``, a runtime
needing only numpy and onnxruntime. It is built beside the target and renamed into place;
an existing directory is replaced only with ``overwrite`` and only if it holds an export.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import logging
import shutil
import warnings
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lssm_cli._version import __version__
from lssm_cli.config.robot import RobotConfig
from lssm_cli.control.mbac import build_agent
from lssm_cli.data.minari_export import _install
from lssm_cli.deploy.graph import EXPORTABLE, InitGraph, StepGraph, belief_layout, build_graphs, observation_layout
from lssm_cli.errors import LssmError, MissingExtraError, UsageError
from lssm_cli.models.checkpoint import load_weights, read_checkpoint
from lssm_cli.models.train import load_model
from lssm_cli.outputs import check_output, locks_output

FORMATS = ("onnx", "pt2")
MANIFEST = "manifest.json"
MANIFEST_FORMAT, MANIFEST_VERSION = "lssm-export", 1
RUNTIME = Path(__file__).with_name("run_policy.py")
VERIFY_STEPS, VERIFY_TOL = 20, 1e-4
"""Steps of the check that every written graph reproduces the torch module, and its tolerance."""


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def parse_formats(text: str | Sequence[str]) -> list[str]:
    """``onnx,pt2`` -> ["onnx", "pt2"]; unknown names are a usage error."""
    names = [f.strip() for f in (text.split(",") if isinstance(text, str) else text) if f.strip()]
    bad = [f for f in names if f not in FORMATS]
    if bad or not names:
        raise UsageError(f"--format takes {', '.join(FORMATS)} (comma-separated), got {text!r}")
    return list(dict.fromkeys(names))


def onnx_modules():
    """(onnx exporter deps present, onnxruntime): the ``export`` extra, or one line naming it."""
    try:
        import onnx  # noqa: F401
        import onnxruntime
        import onnxscript  # noqa: F401
    except ImportError as e:
        raise MissingExtraError("lssm export --format onnx", "export", f"{e.name} is missing") from None
    return onnxruntime


def load_exportable(checkpoint: str | Path):
    """(checkpoint, robot config, model, agent or None) of an MBAC policy or a model
    checkpoint; other kinds (SAC) are refused in one line."""
    ck = read_checkpoint(checkpoint, kind=("mbac-policy", "model", "sac-policy"))
    if ck.meta.kind == "sac-policy":
        raise UsageError(f"{ck.path}: lssm export handles MBAC policies and models ({EXPORTABLE}), not a sac-policy")
    if ck.meta.kind == "model":
        model, meta = load_model(ck)
        return ck, meta.robot, model, None
    agent = build_agent(ck.meta, ck.path)
    load_weights(agent, ck.model_state, ck.path)
    agent.eval()
    return ck, ck.meta.robot, agent.model, agent


def example_observation(robot: RobotConfig) -> np.ndarray:
    """A valid raw observation: the middle of every range, identity rotations (what
    ``run_policy.py --demo`` and the export's own check feed the graphs)."""
    parts = []
    for s in robot.streams:
        mid = [(lo + hi) / 2 for lo, hi in s.ranges]
        if s.transform is None:
            one = mid
        elif s.transform == "quat_xyzw_to_rot6d":
            one = [0.0, 0.0, 0.0, 1.0]
        elif s.transform == "quat_wxyz_to_rot6d":
            one = [1.0, 0.0, 0.0, 0.0]
        elif s.transform.startswith("pose_"):
            one = mid[:3] + [0.0, 0.0, 0.0, 1.0]
        else:  # a window transform of s.dim raw values: their features' ranges come first
            one = mid[: s.dim]
        parts.append(np.tile(np.asarray(one, np.float32), robot.per_step(s)))
    return np.concatenate(parts)


def manifest(ck, robot: RobotConfig, model, step: StepGraph, agent, formats: list[str]) -> dict[str, Any]:
    """What a runtime needs besides the graphs (plain JSON)."""
    meta = ck.meta
    prev_actions = agent.prev_actions if agent is not None else 0
    out_name = "action" if agent is not None else "state"
    graphs = {name: {fmt: f"{name}.{fmt}" for fmt in formats} for name in ("init", "step")}
    graphs["init"]["inputs"] = ["observation"]
    graphs["step"]["inputs"] = ["observation", "prev_action", "belief"]
    for g in graphs.values():
        g["outputs"] = [out_name, "new_belief"]
    return {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_VERSION,
        "lssm_version": __version__,
        "torch_version": torch.__version__,
        "created_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "checkpoint": {"path": str(ck.path), "sha256": sha256(ck.path), "kind": meta.kind, "model": model.name,
                       "step": meta.step, "env_id": getattr(meta, "env_id", None)},
        "robot_config": json.loads(robot.to_json()),
        "control_period": robot.control_period,
        "observation": {
            "size": int(sum(p["size"] for p in observation_layout(robot))),
            "streams": [p | {"dim": s.dim, "period": s.period, "unit": s.unit, "transform": s.transform, "clip": s.clip,
                             "ranges": [list(r) for r in s.ranges]} for p, s in zip(observation_layout(robot), robot.streams)],
            "example": example_observation(robot).tolist(),
            "normalisation": "per stream: transform, clip to ranges (if clip), then 2 (f - lo) / (hi - lo) - 1, inside the graphs",
        },
        "actions": {
            "names": [a.name for a in robot.actions], "units": [a.unit for a in robot.actions],
            "low": robot.action_low, "high": robot.action_high,
            "command_range": getattr(meta, "command_range", None), "ramp": agent.ramp if agent is not None else 0,
            "safe_action": np.clip(0.0, robot.action_low, robot.action_high).tolist(),
            "note": "prev_action is clipped to [low, high] inside the graph; safe_action (zero clipped to the limits) is what run_policy.py sends when it stops: set your robot's own",
        },
        "output": {"name": out_name, "size": agent.model.act_dim if agent is not None else model.state_dim,
                   "what": "the policy's mean action, physical units" if agent is not None else "the filtered state [z, s]"},
        "belief": {"size": step.belief_size, "layout": belief_layout(model, prev_actions),
                   "initial": "the belief output of the init graph on the episode's first observation"},
        "init_steps": model.params.init_steps,
        "graphs": graphs,
    }


def _example_rollout(init: InitGraph, step: StepGraph, robot: RobotConfig, n: int):
    """Inputs and eager outputs of ``n`` steps on jittered example observations (the graphs
    fed their own outputs)."""
    rng = np.random.default_rng(0)
    base = example_observation(robot)
    obs = [torch.from_numpy((base + 0.05 * rng.standard_normal(base.shape)).astype(np.float32))[None] for _ in range(n)]
    with torch.no_grad():
        out, belief = init(obs[0])
        calls = [((obs[0],), (out, belief))]
        prev = out if out.shape[-1] == robot.action_dim else torch.zeros(1, robot.action_dim)
        for x in obs[1:]:
            args = (x, prev, belief)
            out, belief = step(*args)
            calls.append((args, (out, belief)))
            prev = out if out.shape[-1] == robot.action_dim else torch.from_numpy(rng.uniform(robot.action_low, robot.action_high).astype(np.float32))[None]
    return calls


def _check(name: str, fmt: str, got: Sequence[np.ndarray], want: Sequence[torch.Tensor]) -> None:
    err = max(float(np.abs(np.asarray(g) - w.numpy()).max()) for g, w in zip(got, want))
    if not err <= VERIFY_TOL:
        raise LssmError(f"the exported {name}.{fmt} differs from the torch graph by {err:.3g} (> {VERIFY_TOL}); please report this")


def _write_onnx(program: torch.export.ExportedProgram, args: tuple, names: list[str], outputs: list[str], path: Path) -> None:
    quiet = logging.getLogger("torch.onnx._internal.exporter._registration")  # "torchvision is not installed"
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            onnx_program = torch.onnx.export(program, args, dynamo=True, input_names=names, output_names=outputs,
                                             external_data=False, verbose=False)
    finally:
        quiet.setLevel(level)
    onnx_program.save(str(path), external_data=False)


@locks_output("out_dir")
def export_checkpoint(checkpoint: str | Path, out_dir: str | Path, formats: Sequence[str] = FORMATS,
                      overwrite: bool = False) -> dict[str, Any]:
    """Export ``checkpoint`` (an MBAC policy, or a model: the filter alone) to ``out_dir``;
    every graph written is checked against the torch module on ``VERIFY_STEPS`` steps.
    Returns a summary (directory, files, kind, belief size)."""
    formats = parse_formats(formats)
    out = Path(out_dir).absolute()
    source = Path(checkpoint)
    replace = _check_export_dir(out, source, overwrite)
    ort = onnx_modules() if "onnx" in formats else None
    ck, robot, model, agent = load_exportable(source)
    init, step = build_graphs(robot, model, agent)
    info = manifest(ck, robot, model, step, agent, formats)
    calls = _example_rollout(init, step, robot, VERIFY_STEPS)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        for name, graph, args in (("init", init, calls[0][0]), ("step", step, calls[1][0])):
            inputs, outputs = info["graphs"][name]["inputs"], info["graphs"][name]["outputs"]
            todo = [c for c in calls if len(c[0]) == len(inputs)]
            program = torch.export.export(graph, args)  # the ONNX exporter starts from it too
            if "pt2" in formats:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # "No complete tensor found in the group" (weights on the CPU)
                    torch.export.save(program, str(tmp / f"{name}.pt2"))
                loaded = torch.export.load(str(tmp / f"{name}.pt2")).module()
                with torch.no_grad():
                    for a, want in todo:
                        _check(name, "pt2", [t.numpy() for t in loaded(*a)], want)
            if "onnx" in formats:
                _write_onnx(program, args, inputs, outputs, tmp / f"{name}.onnx")
                session = ort.InferenceSession(str(tmp / f"{name}.onnx"), providers=["CPUExecutionProvider"])
                for a, want in todo:
                    _check(name, "onnx", session.run(None, {k: t.numpy() for k, t in zip(inputs, a)}), want)
        (tmp / MANIFEST).write_text(json.dumps(info, indent=2) + "\n")
        shutil.copyfile(RUNTIME, tmp / RUNTIME.name)
        _install(tmp, out, replace)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"dir": str(out), "kind": ck.meta.kind, "output": info["output"]["name"], "formats": formats,
            "files": sorted(p.name for p in out.iterdir()), "belief_size": step.belief_size,
            "checkpoint_sha256": info["checkpoint"]["sha256"]}


def _check_export_dir(out: Path, source: Path, overwrite: bool) -> bool:
    """Refuse unusable targets; True when an existing directory is to be replaced."""
    check_output(out, [source], "overwrite", directory=True)
    if not out.exists() or not any(out.iterdir()):
        return out.exists()
    if not overwrite:
        raise UsageError(f"{out}: directory exists and is not empty; pass --overwrite")
    if not (out / MANIFEST).is_file():
        raise UsageError(f"{out}: not an lssm export directory (no {MANIFEST}); refusing to overwrite it")
    return True
