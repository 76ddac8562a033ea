"""A table-driven corpus of bad inputs (issue 13): CLI arguments, config files, HDF5
datasets, checkpoints and grid files that every command must refuse cleanly.

Each case runs one command in a fresh directory holding valid assets (a dataset, a model
and a policy checkpoint, a robot config, a grid) plus the case's own bad file, and checks:
the exit code (2 for bad input, 1 for a failure of the environment), exactly one line on
stderr starting ``error:`` that contains the case's words, no traceback and no
``internal error``, every file in the directory unchanged, and no file left behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import signal
import stat
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from lssm_cli.cli.main import app

ROOT = Path(__file__).resolve().parents[2]
GRID = ROOT / "examples" / "grids" / "chain.txt"
ROBOT = ROOT / "examples" / "robots" / "panda-sim.yaml"
runner = CliRunner()


# -- assets -----------------------------------------------------------------------------
def _write_valid_dataset(path: Path) -> None:
    from lssm_cli.config import builtin_robot_config
    from lssm_cli.data import DatasetWriter, Episode

    robot = builtin_robot_config("panda-sim")
    rng = np.random.default_rng(0)
    with DatasetWriter(path, robot_config=robot, env_id="lssm/PandaReach-v0", policy="random", seed=0) as w:
        for i in range(5):
            steps = 20
            obs = {s.name: rng.uniform(-0.5, 0.5, (steps + 1, *robot.obs_shape(s))) for s in robot.streams}
            trunc = np.zeros(steps, bool)
            trunc[-1] = True
            w.add(
                Episode(
                    observations=obs,
                    actions=rng.uniform(-0.6, 0.6, (steps, robot.action_dim)).astype(np.float32),
                    rewards=-rng.random(steps),
                    terminations=np.zeros(steps, bool),
                    truncations=trunc,
                    seed=i,
                )
            )


@pytest.fixture(scope="session")
def asset_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("assets")
    _write_valid_dataset(d / "d.h5")
    r = runner.invoke(app, ["fit-model", str(d / "d.h5"), "--out", str(d / "m.ckpt"), "--steps", "2", "-q"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(
        app, ["fit-policy", str(d / "m.ckpt"), "--data", str(d / "d.h5"), "--out", str(d / "p.ckpt"), "--steps", "2", "-q"]
    )
    assert r.exit_code == 0, r.output
    for p in d.glob("metrics.jsonl"):
        p.unlink()
    shutil.copy(ROBOT, d / "robot.yaml")
    shutil.copy(GRID, d / "grid.txt")
    return d


# -- makers of bad files -------------------------------------------------------------------
def _copy_h5(edit: Callable[[h5py.File], None]) -> Callable[[Path, Path], None]:
    """A maker that copies the valid dataset to the target and edits it in place with h5py."""

    def make(target: Path, assets: Path) -> None:
        shutil.copy(assets / "d.h5", target)
        with h5py.File(target, "a") as f:
            edit(f)

    return make


def _replace(path: str, data) -> Callable[[h5py.File], None]:
    def edit(f: h5py.File) -> None:
        del f[path]
        f.create_dataset(path, data=data)

    return edit


def _set_value(path: str, index, value) -> Callable[[h5py.File], None]:
    def edit(f: h5py.File) -> None:
        a = f[path][()]
        a[index] = value
        del f[path]
        f.create_dataset(path, data=a)

    return edit


def _set_attr(name: str, value, group: str = "/") -> Callable[[h5py.File], None]:
    def edit(f: h5py.File) -> None:
        f[group].attrs[name] = value

    return edit


def _delete(path: str) -> Callable[[h5py.File], None]:
    def edit(f: h5py.File) -> None:
        del f[path]

    return edit


def _zero_steps(f: h5py.File) -> None:
    g = f["episode_0"]
    for k in list(g["observations"]):
        a = g["observations"][k][()][:1]
        del g["observations"][k]
        g["observations"].create_dataset(k, data=a)
    for k, dim in (("actions", 7), ("rewards", None), ("terminations", None), ("truncations", None)):
        a = g[k][()][:0]
        del g[k]
        g.create_dataset(k, data=a)
    g.attrs["total_steps"] = 0


def _text(content: str | bytes) -> Callable[[Path, Path], None]:
    def make(target: Path, assets: Path) -> None:  # noqa: ARG001
        (target.write_bytes if isinstance(content, bytes) else target.write_text)(content)

    return make


def _fifo(target: Path, assets: Path) -> None:  # noqa: ARG001
    os.mkfifo(target)


def _directory(target: Path, assets: Path) -> None:  # noqa: ARG001
    target.mkdir()


def _hdf5_not_lssm(target: Path, assets: Path) -> None:  # noqa: ARG001
    with h5py.File(target, "w") as f:
        f.create_dataset("x", data=np.zeros(3))


def _pickle_ckpt(target: Path, assets: Path) -> None:  # noqa: ARG001
    class _Evil:
        def __reduce__(self):
            return (os.system, ("touch PWNED",))

    target.write_bytes(pickle.dumps(_Evil()))


def _torch_dict(payload: dict) -> Callable[[Path, Path], None]:
    def make(target: Path, assets: Path) -> None:  # noqa: ARG001
        torch.save(payload, target)

    return make


def _edit_ckpt(edit: Callable[[dict], None], source: str = "m.ckpt") -> Callable[[Path, Path], None]:
    def make(target: Path, assets: Path) -> None:
        blob = torch.load(assets / source, weights_only=True)
        edit(blob)
        torch.save(blob, target)

    return make


def _meta_of(blob: dict) -> dict:
    """The checkpoint's metadata dict, whatever key holds it."""
    for key in ("meta", "metadata"):
        if key in blob:
            m = blob[key]
            return json.loads(m) if isinstance(m, str) else m
    raise KeyError("no metadata in checkpoint")


def _set_meta(blob: dict, meta: dict) -> None:
    key = "meta" if "meta" in blob else "metadata"
    blob[key] = json.dumps(meta) if isinstance(blob[key], str) else meta


def _drop_meta_key(name: str) -> Callable[[dict], None]:
    def edit(blob: dict) -> None:
        meta = _meta_of(blob)
        meta.pop(name, None)
        _set_meta(blob, meta)

    return edit


def _shrink_first_weight(blob: dict) -> None:
    for key in ("state_dict", "weights", "model"):
        if key in blob and isinstance(blob[key], dict):
            sd = blob[key]
            name = next(k for k, v in sd.items() if torch.is_tensor(v) and v.ndim == 2)
            sd[name] = sd[name][:, :1].clone()
            return
    raise KeyError("no weights in checkpoint")


def _truncate(source: str, keep: float) -> Callable[[Path, Path], None]:
    def make(target: Path, assets: Path) -> None:
        data = (assets / source).read_bytes()
        target.write_bytes(data[: int(len(data) * keep)])

    return make


def _symlink_to(name: str) -> Callable[[Path, Path], None]:
    def make(target: Path, assets: Path) -> None:  # noqa: ARG001
        target.symlink_to(name)

    return make


def _hardlink_to(name: str) -> Callable[[Path, Path], None]:
    def make(target: Path, assets: Path) -> None:  # noqa: ARG001
        os.link(target.parent / name, target)

    return make


def _robot_yaml(edit: Callable[[str], str]) -> Callable[[Path, Path], None]:
    def make(target: Path, assets: Path) -> None:  # noqa: ARG001
        target.write_text(edit(ROBOT.read_text()))

    return make


def _grid(text: str) -> Callable[[Path, Path], None]:
    return _text(text)


# -- the corpus -------------------------------------------------------------------------
@dataclass
class Case:
    id: str
    argv: list[str]
    code: int
    match: str
    files: dict[str, Callable[[Path, Path], None]] = field(default_factory=dict)


EP = "episode_2"
CASES: list[Case] = []


def case(id, argv, code, match, **files):
    CASES.append(Case(id, argv.split() if isinstance(argv, str) else argv, code, match, files))


# CLI arguments (usage errors, exit 2)
case("collect-unknown-env", "collect --env mars-rover -n 1 --out o.h5", 2, "mars-rover")
case("collect-unknown-policy", "collect --policy teleport -n 1 --out o.h5", 2, "teleport")
case("collect-bad-policy-param", "collect --policy ou --set policy.damping -n 1 --out o.h5", 2, "section.field=value")
case("collect-unknown-policy-param", "collect --policy ou --set policy.warp=9 -n 1 --out o.h5", 2, "warp")
case("collect-zero-episodes", "collect -n 0 --out o.h5", 2, "episodes")
case("collect-negative-seed", "collect -n 1 --seed -1 --out o.h5", 2, "seed")
case("collect-huge-seed", "collect -n 1 --seed 123456789012345678901234567890 --out o.h5", 2, "seed")
case("collect-append-and-overwrite", "collect -n 1 --out d.h5 --append --overwrite", 2, "")
case("collect-exists", "collect -n 1 --out d.h5", 2, "already exists")
case("collect-out-is-dir", "collect -n 1 --out sub", 2, "directory", sub=_directory)
case("collect-out-missing-dir", "collect -n 1 --out nowhere/o.h5", 2, "does not exist")
case("collect-append-to-non-dataset", "collect -n 1 --out notes.txt --append", 1, "notes.txt", **{"notes.txt": _text("hello\n")})
case("collect-append-other-robot", "collect --env point-mass -n 1 --out d.h5 --append", 2, "cannot append")
case("collect-zero-workers", "collect -n 1 --workers 0 --out o.h5", 2, "workers")
case("collect-policy-is-dataset", "collect --policy d.h5 -n 1 --out o.h5", None, "d.h5")
case("fit-model-unknown-model", "fit-model d.h5 --out o.ckpt --model transformer", 2, "transformer")
case("fit-model-unknown-preset", "fit-model d.h5 --out o.ckpt --preset huge", 2, "huge")
case("fit-model-set-malformed", "fit-model d.h5 --out o.ckpt --set nonsense", 2, "section.field=value")
case("fit-model-set-unknown", "fit-model d.h5 --out o.ckpt --set model.warp=9", 2, "warp")
case("fit-model-set-zero-zdim", "fit-model d.h5 --out o.ckpt --set model.z_dim=0", 2, "z_dim")
case("fit-model-set-huge-zdim", "fit-model d.h5 --out o.ckpt --set model.z_dim=10000000", 2, "would need")
case("fit-model-set-wrong-type", "fit-model d.h5 --out o.ckpt --set model.z_dim=many", 2, "z_dim")
case("fit-model-set-inf-lr", "fit-model d.h5 --out o.ckpt --set train.lr=Infinity", 2, "lr")
case("fit-model-set-nan-lr", "fit-model d.h5 --out o.ckpt --set train.lr=NaN", 2, "lr")
case("fit-model-set-negative-lr", "fit-model d.h5 --out o.ckpt --set train.lr=-1", 2, "lr")
case("fit-model-windows-crossed", "fit-model d.h5 --out o.ckpt --set train.min_window=30 --set train.max_window=5", 2, "window")
case("fit-model-unknown-switching", "fit-model d.h5 --out o.ckpt --set model.switching=magic", 2, "switching")
case("fit-model-missing-data", "fit-model nothere.h5 --out o.ckpt", 2, "nothere.h5")
case("fit-model-out-exists", "fit-model d.h5 --out m.ckpt", 2, "m.ckpt")
case("fit-model-out-is-input", "fit-model d.h5 --out d.h5 --overwrite", 2, "d.h5")
case("fit-model-out-is-hardlinked-input", "fit-model d.h5 --out twin.h5 --overwrite", 2, "twin.h5", **{"twin.h5": _hardlink_to("d.h5")})
case("fit-model-out-is-symlinked-input", "fit-model d.h5 --out alias.h5 --overwrite", 2, "alias.h5", **{"alias.h5": _symlink_to("d.h5")})
case("report-out-is-hardlinked-input", "report d.h5 m.ckpt --out twin.html --overwrite", 2, "twin.html", **{"twin.html": _hardlink_to("m.ckpt")})
case("report-out-is-symlinked-input", "report d.h5 --out alias.html --overwrite", 2, "alias.html", **{"alias.html": _symlink_to("d.h5")})
case("report-no-path", "report --out r.html", 2, "at least one PATH")
case("fit-model-out-missing-dir", "fit-model d.h5 --out nowhere/o.ckpt", 2, "nowhere")
case("fit-model-resume-and-overwrite", "fit-model d.h5 --out m.ckpt --resume --overwrite", 2, "")
case("fit-model-extra-without-resume", "fit-model d.h5 --out o.ckpt --extra-steps 5", 2, "resume")
case("fit-policy-unknown-algo", "fit-policy m.ckpt --data d.h5 --out o.ckpt --algo ppo", 2, "ppo")
case("fit-policy-unknown-critic", "fit-policy m.ckpt --data d.h5 --out o.ckpt --critic q", 2, "critic")
case("fit-policy-set-unknown", "fit-policy m.ckpt --data d.h5 --out o.ckpt --set mbac.warp=9", 2, "warp")
case("fit-policy-set-bad-horizon", "fit-policy m.ckpt --data d.h5 --out o.ckpt --set mbac.horizon=0", 2, "horizon")
case("fit-policy-set-inf-gamma", "fit-policy m.ckpt --data d.h5 --out o.ckpt --set mbac.gamma=Infinity", 2, "gamma")
case("fit-policy-no-data", "fit-policy m.ckpt --out o.ckpt", 2, "data")
case("fit-policy-out-is-data", "fit-policy m.ckpt --data d.h5 --out d.h5 --overwrite", 2, "d.h5")
case("fit-policy-out-is-model", "fit-policy m.ckpt --data d.h5 --out m.ckpt --overwrite", 2, "m.ckpt")
case("fit-policy-model-is-dataset", "fit-policy d.h5 --data d.h5 --out o.ckpt", 1, "d.h5")
case("fit-policy-model-is-policy", "fit-policy p.ckpt --data d.h5 --out o.ckpt", 2, "p.ckpt")
case("evaluate-missing-checkpoint", "evaluate nothere.ckpt --data d.h5", 1, "nothere.ckpt")
case("evaluate-bad-horizons", "evaluate m.ckpt --data d.h5 --horizons 1,x", 2, "horizons")
case("evaluate-zero-horizon", "evaluate m.ckpt --data d.h5 --horizons 0", 2, "horizon")
case("evaluate-unknown-protocol", "evaluate p.ckpt --protocol marathon", 2, "marathon")
case("evaluate-plots-is-file", "evaluate m.ckpt --data d.h5 --plots d.h5", 2, "d.h5")
case("evaluate-unknown-baseline", "evaluate chaos --env panda-sim --episodes 1", 1, "chaos")
case("evaluate-random-unknown-env", "evaluate random --env mars-rover --episodes 1", 2, "mars-rover")
case("evaluate-negative-success", "evaluate p.ckpt --success-cm -1", 2, "success")
case("train-unknown-env", "train --env mars-rover --env-steps 10 --out run", 2, "mars-rover")
case("train-set-malformed", "train --env-steps 10 --out run --set loop.collect_steps", 2, "section.field=value")
case("train-set-unknown", "train --env-steps 10 --out run --set loop.warp=1", 2, "warp")
case("train-zero-steps", "train --env-steps 0 --out run", 2, "env-steps")
case("train-out-is-file", "train --env-steps 10 --out d.h5", 2, "d.h5")
case("explore-unknown-criterion", "explore --env grid.txt --criterion curiosity --steps 5 --out o.h5", 2, "curiosity")
case("explore-missing-grid", "explore --env nothere.txt --steps 5 --out o.h5", 2, "nothere.txt")
case("explore-out-is-grid", "explore --env grid.txt --steps 5 --out grid.txt --overwrite", 2, "grid.txt")
case("explore-resume-and-overwrite", "explore --env grid.txt --steps 5 --out o.h5 --resume --overwrite", 2, "exclude")
case("explore-zero-horizon", "explore --env grid.txt --horizon 0 --steps 5 --out o.h5", 2, "horizon")
case("explore-plots-is-file", "explore --env grid.txt --steps 5 --out o.h5 --plots grid.txt", 2, "grid.txt")
case("info-missing", "info nothere.h5", 1, "nothere.h5")
case("info-directory", "info sub", 2, "directory", sub=_directory)
case("export-into-input", "export-minari d.h5 d.h5", 2, "d.h5")
case("export-bad-id", "export-minari d.h5 out --id 'not an id!'", 2, "id")
case("export-policy-into-input", "export p.ckpt --out p.ckpt", 2, "p.ckpt")
case("export-policy-of-dataset", "export d.h5 --out o", 1, "d.h5")
case("export-policy-bad-format", "export p.ckpt --out o --format onnx,tflite", 2, "tflite")

# Robot and model config files (exit 2, the file named)
for name, text in {
    "yaml-syntax": "name: [unclosed\n",
    "not-mapping": "- a\n- b\n",
    "empty": "",
    "binary": b"\x00\xff\xfe\x89PNG\r\n\x1a\n" * 64,
    "latin1": "name: r\xe9bot\n".encode("latin-1"),
}.items():
    case(f"collect-robot-config-{name}", "collect -n 1 --out o.h5 --config bad.yaml", 2, "bad.yaml", **{"bad.yaml": _text(text)})
    case(f"fit-model-model-config-{name}", "fit-model d.h5 --out o.ckpt --config bad.yaml", 2, "bad.yaml", **{"bad.yaml": _text(text)})
    case(f"fit-policy-config-{name}", "fit-policy m.ckpt --data d.h5 --out o.ckpt --config bad.yaml", 2, "bad.yaml", **{"bad.yaml": _text(text)})
case("collect-robot-config-fifo", "collect -n 1 --out o.h5 --config pipe.yaml", 2, "pipe.yaml", **{"pipe.yaml": _fifo})
case("collect-robot-config-dir", "collect -n 1 --out o.h5 --config cfg", 2, "cfg", cfg=_directory)
case("collect-robot-config-missing", "collect -n 1 --out o.h5 --config none.yaml", 2, "none.yaml")
case("collect-robot-config-huge", "collect -n 1 --out o.h5 --config huge.yaml", 2, "huge.yaml",
     **{"huge.yaml": _text("# " + "x" * (64 << 20) + "\n")})
case("collect-robot-config-unknown-key", "collect -n 1 --out o.h5 --config bad.yaml", 2, "bad.yaml",
     **{"bad.yaml": _robot_yaml(lambda t: t + "\nwarp_drive: true\n")})
case("collect-robot-config-range-inverted", "collect -n 1 --out o.h5 --config bad.yaml", 2, "bad.yaml",
     **{"bad.yaml": _robot_yaml(lambda t: t.replace("[-2.8973, 2.8973]", "[2.8973, -2.8973]", 1))})
case("collect-robot-config-bad-period", "collect -n 1 --out o.h5 --config bad.yaml", 2, "bad.yaml",
     **{"bad.yaml": _robot_yaml(lambda t: t.replace("control_period: 0.1", "control_period: -0.1"))})
case("collect-robot-config-unknown-transform", "collect -n 1 --out o.h5 --config bad.yaml", 2, "bad.yaml",
     **{"bad.yaml": _robot_yaml(lambda t: t.replace("quat_xyzw_to_rot6d", "quat_to_banana"))})
case("fit-model-robot-config-other-streams", "fit-model d.h5 --out o.ckpt --robot bad.yaml", None, "joint_torques",
     **{"bad.yaml": _robot_yaml(lambda t: t.replace("name: joint_angles", "name: joint_torques"))})
case("fit-model-model-config-unknown-key", "fit-model d.h5 --out o.ckpt --config bad.yaml", 2, "bad.yaml",
     **{"bad.yaml": _text("model: slds-dvbf\nwarp: 9\n")})
case("fit-model-model-config-bad-value", "fit-model d.h5 --out o.ckpt --config bad.yaml", 2, "bad.yaml",
     **{"bad.yaml": _text("model: slds-dvbf\nparams:\n  z_dim: -3\n")})
case("fit-model-model-config-inf", "fit-model d.h5 --out o.ckpt --config bad.yaml", 2, "bad.yaml",
     **{"bad.yaml": _text("model: slds-dvbf\ntrain:\n  lr: .inf\n")})

# Datasets: files that are not lssm datasets, and damaged or invalid ones
BAD_DATASETS = {
    "text": _text("episode,step\n1,2\n"),
    "empty-file": _text(b""),
    "pickle": _pickle_ckpt,
    "hdf5-not-lssm": _hdf5_not_lssm,
    "fifo": _fifo,
    "newer-format": _copy_h5(_set_attr("format_version", 99)),
    "no-robot-config": _copy_h5(lambda f: f.attrs.__delitem__("robot_config")),
    "robot-config-not-json": _copy_h5(_set_attr("robot_config", "{oops")),
    "negative-total-episodes": _copy_h5(_set_attr("total_episodes", -3)),
    "more-episodes-claimed": _copy_h5(_set_attr("total_episodes", 9)),
    "missing-actions": _copy_h5(_delete(f"{EP}/actions")),
    "missing-observations": _copy_h5(_delete(f"{EP}/observations")),
    "missing-stream": _copy_h5(_delete(f"{EP}/observations/joint_angles")),
    "missing-rewards": _copy_h5(_delete(f"{EP}/rewards")),
    "short-actions": _copy_h5(lambda f: _replace(f"{EP}/actions", f[f"{EP}/actions"][()][:12])(f)),
    "short-rewards": _copy_h5(lambda f: _replace(f"{EP}/rewards", f[f"{EP}/rewards"][()][:5])(f)),
    "wide-actions": _copy_h5(lambda f: _replace(f"{EP}/actions", np.zeros((20, 9), np.float32))(f)),
    "stream-wrong-dim": _copy_h5(lambda f: _replace(f"{EP}/observations/joint_angles", np.zeros((21, 3)))(f)),
    "string-actions": _copy_h5(_replace(f"{EP}/actions", np.array([b"fast"] * 20))),
    "compound-rewards": _copy_h5(_replace(f"{EP}/rewards", np.zeros(20, dtype=[("a", "f8"), ("b", "i4")]))),
    "zero-step-episode": _copy_h5(lambda f: _zero_steps(f)),
    "nan-observation": _copy_h5(_set_value(f"{EP}/observations/joint_angles", (7, 2), np.nan)),
    "inf-action": _copy_h5(_set_value(f"{EP}/actions", (3, 0), np.inf)),
    "nan-reward": _copy_h5(_set_value(f"{EP}/rewards", 11, np.nan)),
}
for name, maker in BAD_DATASETS.items():
    word = "bad.h5"
    case(f"fit-model-dataset-{name}", "fit-model bad.h5 --out o.ckpt", None, word, **{"bad.h5": maker})
    case(f"evaluate-dataset-{name}", "evaluate m.ckpt --data bad.h5", None, word, **{"bad.h5": maker})
    if not name.startswith(("nan-", "inf-")):  # an append checks structure only, reading no values
        case(f"collect-append-dataset-{name}", "collect -n 1 --out bad.h5 --append", None, word, **{"bad.h5": maker})
for name in ("nan-observation", "missing-actions", "short-actions", "zero-step-episode", "string-actions"):
    case(f"fit-policy-dataset-{name}", "fit-policy m.ckpt --data bad.h5 --out o.ckpt", None, "bad.h5", **{"bad.h5": BAD_DATASETS[name]})
    case(f"info-dataset-{name}", "info bad.h5", None, "bad.h5", **{"bad.h5": BAD_DATASETS[name]})
    case(f"report-dataset-{name}", "report bad.h5 --out r.html", None, "bad.h5", **{"bad.h5": BAD_DATASETS[name]})

# Checkpoints: not checkpoints, damaged ones, the wrong kind
BAD_CHECKPOINTS = {
    "text": _text("not a checkpoint\n"),
    "empty-file": _text(b""),
    "pickle": _pickle_ckpt,
    "dataset": lambda t, a: shutil.copy(a / "d.h5", t),
    "fifo": _fifo,
    "truncated": _truncate("m.ckpt", 0.5),
    "plain-dict": _torch_dict({"hello": torch.zeros(2)}),
    "no-step": _edit_ckpt(_drop_meta_key("step")),
    "no-fit-config": _edit_ckpt(_drop_meta_key("fit_config")),
    "no-kind": _edit_ckpt(_drop_meta_key("kind")),
    "newer-format": _edit_ckpt(lambda b: _set_meta(b, {**_meta_of(b), "format_version": 99})),
    "mismatched-weights": _edit_ckpt(_shrink_first_weight),
}
for name, maker in BAD_CHECKPOINTS.items():
    case(f"evaluate-checkpoint-{name}", "evaluate bad.ckpt --data d.h5", None, "bad.ckpt", **{"bad.ckpt": maker})
    case(f"fit-policy-checkpoint-{name}", "fit-policy bad.ckpt --data d.h5 --out o.ckpt", None, "bad.ckpt", **{"bad.ckpt": maker})
    if name not in ("dataset", "mismatched-weights"):  # info describes any dataset; it reads metadata, not weights
        case(f"info-checkpoint-{name}", "info bad.ckpt", None, "bad.ckpt", **{"bad.ckpt": maker})
        case(f"report-checkpoint-{name}", "report bad.ckpt --out r.html", None, "bad.ckpt", **{"bad.ckpt": maker})
for name in ("text", "pickle", "mismatched-weights", "no-step"):
    case(f"collect-policy-checkpoint-{name}", "collect --policy bad.ckpt -n 1 --out o.h5", None, "bad.ckpt", **{"bad.ckpt": BAD_CHECKPOINTS[name]})
case("fit-model-resume-not-a-checkpoint", "fit-model d.h5 --out bad.ckpt --resume --extra-steps 1", None, "bad.ckpt", **{"bad.ckpt": _text("nope")})
case("fit-model-resume-policy", "fit-model d.h5 --out p.ckpt --resume --extra-steps 1", 2, "p.ckpt")
case("evaluate-policy-ckpt-tampered-kind", "evaluate bad.ckpt --episodes 1", None, "bad.ckpt",
     **{"bad.ckpt": _edit_ckpt(lambda b: _set_meta(b, {**_meta_of(b), "kind": "teleporter"}), source="p.ckpt")})

# Grid files
for name, text in {
    "empty": "",
    "no-start": "name: g\n#####\n#...#\n#####\n",
    "two-starts": "name: g\n#####\n#S.S#\n#####\n",
    "unknown-cell": "name: g\n#####\n#S?.#\n#####\n",
    "binary": b"\x00\x01\x02\xff" * 100,
    "bad-probability": "name: g\nnoise: 1.5\n#####\n#S..#\n#####\n",
}.items():
    case(f"explore-grid-{name}", "explore --env g.txt --steps 5 --out o.h5", 2, "g.txt", **{"g.txt": _text(text)})
case("explore-grid-fifo", "explore --env g.txt --steps 5 --out o.h5", 2, "g.txt", **{"g.txt": _fifo})
case("explore-resume-not-a-run", "explore --env grid.txt --steps 5 --out d.h5 --resume", None, "d.h5")


class _Hung(BaseException):
    """Raised by the alarm: a command blocked (e.g. reading a FIFO) instead of refusing it."""


def _on_alarm(signum, frame):  # noqa: ARG001
    raise _Hung("the command blocked for 30 s")


# -- the check --------------------------------------------------------------------------
def _snapshot(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        st = p.lstat()
        if stat.S_ISLNK(st.st_mode):
            out[rel] = "link:" + os.readlink(p)
        elif stat.S_ISREG(st.st_mode):
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[rel] = stat.filemode(st.st_mode)
    return out


@pytest.mark.parametrize("c", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_refused_cleanly(c: Case, asset_dir: Path, tmp_path: Path, monkeypatch):
    for name in ("d.h5", "m.ckpt", "p.ckpt", "robot.yaml", "grid.txt"):
        shutil.copy(asset_dir / name, tmp_path / name)
    for name, make in c.files.items():
        make(tmp_path / name, asset_dir)
    monkeypatch.chdir(tmp_path)
    before = _snapshot(tmp_path)
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    signal.alarm(30)
    try:
        r = runner.invoke(app, c.argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    err = r.stderr.strip()
    lines = err.splitlines()
    expected = (1, 2) if c.code is None else (c.code,)
    assert r.exit_code in expected, f"exit {r.exit_code}: {err or r.output}"
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in r.output and "internal error" not in err, err
    assert c.match.lower() in err.lower(), err
    assert not (tmp_path / "PWNED").exists()
    assert _snapshot(tmp_path) == before, "an input changed or a file was left behind"


def test_corpus_is_large_enough():
    assert len(CASES) >= 100
    assert len({c.id for c in CASES}) == len(CASES)
