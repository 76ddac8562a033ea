"""End-to-end tests of `lssm fit-model` (and `lssm info` on checkpoints)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.models.checkpoint import read_checkpoint

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def dataset(tmp_path, write_dataset):
    return write_dataset(tmp_path / "d.h5", episodes=5)


def test_fit_model_json_and_info(tmp_path, dataset):
    out = tmp_path / "m.ckpt"
    r = invoke("fit-model", dataset, "--out", out, "--steps", 8, "--set", "train.log_every=4", "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["steps"] == 8 and s["model"] == "slds-dvbf" and {"elbo", "recon", "kl_z", "kl_s"} <= s["train"].keys()
    info = invoke("info", out, "--json")
    assert info.exit_code == 0, info.output
    d = json.loads(info.stdout)
    assert d["kind"] == "model" and d["step"] == 8 and d["params"]["z_dim"] == 8 and d["robot"] == "panda-sim"
    assert invoke("info", out).exit_code == 0
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 2


def test_config_file_and_overrides(tmp_path, dataset):
    cfg = tmp_path / "model.yaml"
    cfg.write_text("model: slds-dvbf\npreset: small\nparams:\n  switching: concrete\n  z_dim: 6\ntrain:\n  batch_size: 4\n")
    out = tmp_path / "m.ckpt"
    r = invoke("fit-model", dataset, "--out", out, "--steps", 3, "--config", cfg, "--set", "num_systems=3", "-q")
    assert r.exit_code == 0, r.output
    meta = read_checkpoint(out).meta
    assert meta["params"]["switching"] == "concrete" and meta["params"]["z_dim"] == 6 and meta["params"]["num_systems"] == 3
    assert meta["train"]["batch_size"] == 4


@pytest.mark.parametrize(
    "args, message",
    [
        (["--model", "transformer"], "unknown model 'transformer'"),
        (["--set", "z_dim=0"], "z_dim"),
        (["--set", "warp=9"], "warp"),
        (["--set", "nonsense"], "KEY=VALUE"),
        (["--preset", "huge"], "unknown preset 'huge'"),
        (["--extra-steps", "3"], "--extra-steps needs --resume"),
    ],
)
def test_usage_errors(tmp_path, dataset, args, message):
    r = invoke("fit-model", dataset, "--out", tmp_path / "m.ckpt", "--steps", 2, *args)
    assert r.exit_code == 2, r.output
    assert message in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "m.ckpt").exists()


def test_existing_checkpoint_and_resume_rules(tmp_path, dataset):
    out = tmp_path / "m.ckpt"
    assert invoke("fit-model", dataset, "--out", out, "--steps", 2, "-q").exit_code == 0
    r = invoke("fit-model", dataset, "--out", out, "--steps", 2)
    assert r.exit_code == 2 and "--resume or --overwrite" in r.output
    r = invoke("fit-model", dataset, "--out", out, "--resume", "--set", "z_dim=4")
    assert r.exit_code == 2 and "own config" in r.output
    r = invoke("fit-model", dataset, "--out", out, "--resume", "--extra-steps", 3, "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["steps"] == 5 and json.loads(r.stdout)["resumed_from"] == 2
    r = invoke("fit-model", tmp_path / "nope.h5", "--out", tmp_path / "x.ckpt")
    assert r.exit_code == 2 and "no such dataset" in r.output
    r = invoke("fit-model", dataset, "--out", tmp_path / "new.ckpt", "--resume")
    assert r.exit_code == 2 and "exactly one of --steps" in r.output


def test_resume_after_sigkill(tmp_path, dataset):
    """Kill a real `lssm fit-model` mid-run: the last checkpoint loads and --resume goes on."""
    out = tmp_path / "m.ckpt"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "lssm_cli", "fit-model", str(dataset), "--out", str(out), "--steps", "100000",
           "--set", "train.checkpoint_every=5", "--set", "train.log_every=5", "-q"]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    step = 0
    while time.monotonic() < deadline and step < 10:
        time.sleep(0.1)
        if out.exists():
            try:
                step = read_checkpoint(out).meta["step"]
            except Exception:  # noqa: BLE001
                pass
    p.send_signal(signal.SIGKILL)
    p.wait(10)
    assert step >= 10, p.stderr.read().decode()
    last = read_checkpoint(out).meta["step"]
    assert last >= step and last % 5 == 0
    r = subprocess.run([sys.executable, "-m", "lssm_cli", "fit-model", str(dataset), "--out", str(out), "--resume",
                        "--extra-steps", "5", "--json"], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["resumed_from"] == last and s["steps"] == last + 5
    assert not [q for q in tmp_path.iterdir() if q.name.endswith(".tmp")], "stale temp file left"
    for line in (tmp_path / "metrics.jsonl").read_text().splitlines()[:-1]:
        json.loads(line)
