"""End-to-end tests of `lssm fit-model` (and `lssm info` on checkpoints)."""

import json
import os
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
    r = invoke("fit-model", dataset, "--out", out, "--steps", 3, "--config", cfg, "--set", "model.num_systems=3", "-q")
    assert r.exit_code == 0, r.output
    meta = read_checkpoint(out).meta
    assert meta.params["switching"] == "concrete" and meta.params["z_dim"] == 6 and meta.params["num_systems"] == 3
    assert meta.train["batch_size"] == 4


@pytest.mark.parametrize(
    "args, message",
    [
        (["--model", "transformer"], "unknown model 'transformer'"),
        (["--set", "model.z_dim=0"], "--set model.z_dim=0: Input should be greater than or equal to 1"),
        (["--set", "model.warp=9"], "--set model.warp: model has no setting 'warp'"),
        (["--set", "modle.z_dim=9"], "no section or setting 'modle' (known: kind, preset, model, train)"),
        (["--set", "nonsense"], "must look like section.field=value"),
        (["--preset", "huge"], "unknown preset 'huge'"),
        (["--extra-steps", "3"], "--extra-steps needs --resume"),
        (["--set", "train.min_window=30", "--set", "train.max_window=5"], "max_window (5) is below min_window (30)"),
        (["--set", "train.lr=Infinity"], "--set train.lr=Infinity: Input should be a finite number"),
        (["--set", "train.lr=NaN"], "--set train.lr=NaN: Input should be a finite number"),
        (["--set", "model.temp_prior=Infinity"], "--set model.temp_prior=Infinity: Input should be a finite number"),
        (["--set", "kind=3"], "unknown model '3'"),
        (["--set", "model.z_dim=[4]"], "--set model.z_dim=[4]: Input should be a valid integer"),
        (["--set", "model.z_dim=10000000"], "the slds-dvbf model would need"),
        (["--model", "rssm", "--set", "model.hidden=2000000"], "the rssm model would need"),
    ],
)
def test_usage_errors(tmp_path, dataset, args, message):
    r = invoke("fit-model", dataset, "--out", tmp_path / "m.ckpt", "--steps", 2, *args)
    assert r.exit_code == 2, r.output
    assert message in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "m.ckpt").exists()


@pytest.mark.parametrize("text, message", [
    ("params: {z_dim: -1}\n", "z_dim"),
    ("model: transformer\n", "unknown model 'transformer'"),
    ("preset: huge\n", "unknown preset 'huge'"),
    ("train: {lr: .inf}\n", "lr: Input should be a finite number"),
    ("train: {min_window: 9, max_window: 3}\n", "max_window (3) is below min_window (9)"),
])
def test_model_config_file_errors_name_the_file(tmp_path, dataset, text, message):
    cfg = tmp_path / "model.yaml"
    cfg.write_text(text)
    r = invoke("fit-model", dataset, "--out", tmp_path / "m.ckpt", "--config", cfg)
    assert r.exit_code == 2, r.output
    assert r.output.startswith(f"error: {cfg}: ") and message in r.output and len(r.output.strip().splitlines()) == 1


def test_policy_config_file_errors_name_the_file(tmp_path, dataset):
    model = tmp_path / "m.ckpt"
    assert invoke("fit-model", dataset, "--out", model, "--steps", 1, "-q").exit_code == 0
    cfg = tmp_path / "policy.yaml"
    cfg.write_text("gamma: 7\n")
    r = invoke("fit-policy", model, "--data", dataset, "--out", tmp_path / "p.ckpt", "--config", cfg)
    assert r.exit_code == 2 and r.output.startswith(f"error: {cfg}: gamma") and len(r.output.strip().splitlines()) == 1
    for bad in ("mbac.policy_lr=Infinity", "mbac.hidden=100000000"):
        r = invoke("fit-policy", model, "--data", dataset, "--out", tmp_path / "p.ckpt", "--set", bad)
        assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "p.ckpt").exists()


def test_existing_checkpoint_and_resume_rules(tmp_path, dataset):
    out = tmp_path / "m.ckpt"
    assert invoke("fit-model", dataset, "--out", out, "--steps", 2, "-q").exit_code == 0
    r = invoke("fit-model", dataset, "--out", out, "--steps", 2)
    assert r.exit_code == 2 and "--resume or --overwrite" in r.output
    r = invoke("fit-model", dataset, "--out", out, "--resume", "--set", "model.z_dim=4")
    assert r.exit_code == 2 and "own config" in r.output
    r = invoke("fit-model", dataset, "--out", out, "--resume", "--extra-steps", 3, "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["steps"] == 5 and json.loads(r.stdout)["resumed_from"] == 2
    r = invoke("fit-model", tmp_path / "nope.h5", "--out", tmp_path / "x.ckpt")
    assert r.exit_code == 2 and "no such dataset" in r.output
    r = invoke("fit-model", dataset, "--out", tmp_path / "new.ckpt", "--resume")
    assert r.exit_code == 2 and "exactly one of --steps" in r.output


def test_resume_after_sigkill(tmp_path, dataset, kill_once_saved):
    """Kill a real `lssm fit-model` mid-run: the last checkpoint loads, --resume goes on and
    ends with the weights of an uninterrupted fit, each step logged once."""
    import torch

    from lssm_cli.models.train import FitConfig, fit

    out = tmp_path / "m.ckpt"
    last = kill_once_saved(["fit-model", dataset, "--out", out, "--steps", 100000, "--set", "train.checkpoint_every=5",
                            "--set", "train.log_every=2", "-q"], out, 10)
    assert last >= 10 and last % 5 == 0
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "lssm_cli", "fit-model", str(dataset), "--out", str(out), "--resume",
                        "--extra-steps", "5", "--json"], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["resumed_from"] == last and s["steps"] == last + 5
    assert not [q for q in tmp_path.iterdir() if q.name.endswith(".tmp")], "stale temp file left"
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    steps = [json.loads(line)["step"] for line in lines]  # a line cut by the kill went with the steps after the checkpoint
    assert steps == sorted({*range(2, last + 5, 2), last + 5}), "steps logged after the checkpoint were logged twice"
    (tmp_path / "full").mkdir()
    fit([dataset], tmp_path / "full" / "m.ckpt", FitConfig(train={"checkpoint_every": 5, "log_every": 2}), last + 5)
    a, b = read_checkpoint(out).model_state, read_checkpoint(tmp_path / "full" / "m.ckpt").model_state
    assert all(torch.equal(a[k], b[k]) for k in b), "the resumed fit ended elsewhere than an uninterrupted one"


def test_bad_samples_stop_the_fit_or_are_dropped(tmp_path, dataset, poison):
    import math

    poison(dataset, {"episode_2/actions": ((1, 3), math.nan)})
    out = tmp_path / "m.ckpt"
    r = invoke("fit-model", dataset, "--out", out, "--steps", 2)
    assert r.exit_code == 1 and r.stderr.strip().splitlines() == [f"error: {dataset}: episode 2: actions holds nan at step 1"]
    assert not out.exists()
    r = invoke("fit-model", dataset, "--out", out, "--steps", 2, "--on-bad-sample", "drop", "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["dropped_episodes"] == 1 and s["train_episodes"] + s["val_episodes"] == 4
    assert "dropped 1 episode holding NaN or infinite values" in r.stderr
    r = invoke("fit-model", dataset, "--out", out, "--steps", 2, "--on-bad-sample", "skip")
    assert r.exit_code == 2 and "--on-bad-sample" in r.stderr


def _one_line(r, code, message):
    assert r.exit_code == code, r.output
    assert message in r.output and len(r.output.strip().splitlines()) == 1 and "internal error" not in r.output


def test_an_output_that_is_an_input_is_refused_and_left_as_it_was(tmp_path, dataset):
    before = dataset.read_bytes()
    os.link(dataset, tmp_path / "backup.h5")
    (tmp_path / "alias.h5").symlink_to(dataset)
    for out in (dataset, tmp_path / "backup.h5", tmp_path / "alias.h5"):
        r = invoke("fit-model", dataset, "--out", out, "--steps", 2, "--overwrite")
        _one_line(r, 2, "is also an input of this command")
    cfg = tmp_path / "model.yaml"
    cfg.write_text("model: rssm\n")
    _one_line(invoke("fit-model", dataset, "--config", cfg, "--out", cfg, "--overwrite"), 2, "is also an input")
    assert dataset.read_bytes() == before and cfg.read_text() == "model: rssm\n"


def test_a_checkpoint_another_process_writes_is_refused_at_once(tmp_path, dataset, lock_holder):
    out = tmp_path / "m.ckpt"
    assert invoke("fit-model", dataset, "--out", out, "--steps", 2, "-q").exit_code == 0
    assert not (tmp_path / ".m.ckpt.lock").exists()  # removed on exit
    before = out.read_bytes()
    holder = lock_holder(out)
    _one_line(invoke("fit-model", dataset, "--out", out, "--resume", "--extra-steps", 3), 1, f"another lssm process is writing {out}")
    _one_line(invoke("fit-model", dataset, "--out", out, "--overwrite", "--steps", 3), 1, "another lssm process is writing")
    assert out.read_bytes() == before
    holder.kill()  # a stale lock file left by a killed process blocks nothing
    holder.wait()
    r = invoke("fit-model", dataset, "--out", out, "--resume", "--extra-steps", 3, "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["steps"] == 5 and not (tmp_path / ".m.ckpt.lock").exists()


@pytest.mark.slow
def test_two_real_resumes_of_one_checkpoint_cannot_both_run(tmp_path, dataset):
    out = tmp_path / "m.ckpt"
    assert invoke("fit-model", dataset, "--out", out, "--steps", 2, "-q").exit_code == 0
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "lssm_cli", "fit-model", str(dataset), "--out", str(out), "--resume", "-q"]
    first = subprocess.Popen([*cmd, "--extra-steps", "100000"], env=env, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / ".m.ckpt.lock").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        second = subprocess.run([*cmd, "--extra-steps", "100"], env=env, capture_output=True, text=True, timeout=120)
        assert second.returncode == 1, second.stderr
        assert second.stderr.strip() == f"error: another lssm process is writing {out}"
        assert first.poll() is None
    finally:
        first.kill()
        first.wait()


def test_resume_without_a_checkpoint_starts_a_fresh_fit(tmp_path, dataset):
    """The README's cron recipe on a fresh directory."""
    out = tmp_path / "m.ckpt"
    r = invoke("fit-model", dataset, "--out", out, "--resume", "--extra-steps", 3, "--json")
    assert r.exit_code == 0, r.output
    assert f"{out}: no checkpoint yet; starting a fresh fit" in " ".join(r.stderr.split())
    assert json.loads(r.stdout)["steps"] == 3 and json.loads(r.stdout)["resumed_from"] == 0
    r = invoke("fit-model", dataset, "--out", out, "--resume", "--extra-steps", 3, "--json")
    assert r.exit_code == 0, r.output
    assert "fresh" not in r.stderr and json.loads(r.stdout)["resumed_from"] == 3 and read_checkpoint(out).meta.step == 6


def test_an_unwritable_directory_is_refused_before_training(tmp_path, dataset, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == ro and mode & os.W_OK else access(p, mode, **kw))
    _one_line(invoke("fit-model", dataset, "--out", ro / "m.ckpt", "--steps", 2), 2, f"directory {ro} is not writable")
    assert not list(ro.iterdir())


def _rewrite_checkpoint(path, edit_meta=None, edit_weights=None):
    import torch

    blob = torch.load(path, weights_only=True)
    meta = json.loads(blob["meta"])
    if edit_meta:
        edit_meta(meta)
    if edit_weights:
        edit_weights(blob["model"])
    blob["meta"] = json.dumps(meta)
    torch.save(blob, path)


def test_damaged_checkpoints_fail_in_one_line(tmp_path, dataset):
    import torch

    out = tmp_path / "m.ckpt"
    assert invoke("fit-model", dataset, "--out", out, "--steps", 2, "-q").exit_code == 0
    good = out.read_bytes()
    _rewrite_checkpoint(out, edit_meta=lambda m: m.pop("step"))
    _one_line(invoke("fit-model", dataset, "--out", out, "--resume", "--extra-steps", 1), 1, "damaged checkpoint metadata: no 'step'")
    out.write_bytes(good)
    _rewrite_checkpoint(out, edit_meta=lambda m: m.pop("fit_config"))
    _one_line(invoke("evaluate", out, "--data", dataset), 1, "no 'fit_config'")
    out.write_bytes(good)
    _rewrite_checkpoint(out, edit_meta=lambda m: m["fit_config"].update(model="transformer"))
    _one_line(invoke("evaluate", out, "--data", dataset), 1, "damaged checkpoint metadata: fit_config")

    def mismatch(state):
        for k in list(state)[:5]:
            state[k] = torch.zeros(3, 1)
        state["extra.weight"] = torch.zeros(1)

    out.write_bytes(good)
    _rewrite_checkpoint(out, edit_weights=mismatch)
    for args in (["evaluate", out, "--data", dataset], ["fit-model", dataset, "--out", out, "--resume", "--extra-steps", 1]):
        r = invoke(*args)
        _one_line(r, 1, "weights do not fit the model its metadata describes: 6 mismatched tensors (")
        assert "and 3 more" in r.output and len(r.output) < 400
    pickled = tmp_path / "raw.ckpt"
    torch.save({"meta": "{}"}, pickled, _use_new_zipfile_serialization=False)  # a raw pickle, not a torch archive
    _one_line(invoke("info", pickled), 1, f"{pickled}: not an lssm checkpoint")


def test_the_first_use_build_is_announced_and_kept_out_of_the_rate(tmp_path, dataset, monkeypatch):
    from lssm_cli.models import native

    build_s = 3.0  # well above what 4 small steps take on a loaded 2-core machine (1.7 s at load 7)

    def slow_failing_compile(out):
        time.sleep(build_s)
        raise RuntimeError("no compiler in this test")

    monkeypatch.setattr(native, "_loaded", {})  # as in a fresh process
    monkeypatch.setattr(native, "_library_path", lambda: tmp_path / "not-built-yet.so")
    monkeypatch.setattr(native, "_compile", slow_failing_compile)
    with pytest.warns(UserWarning, match="native SLDS-DVBF loops unavailable"):
        r = invoke("fit-model", dataset, "--out", tmp_path / "m.ckpt", "--steps", 4, "--json")
    assert r.exit_code == 0, r.output
    assert native.BUILD_MESSAGE in " ".join(r.stderr.split())  # said off a terminal too
    assert json.loads(r.stdout)["seconds"] < build_s  # 4 small steps; the build is not in them


def test_resume_print_config_shows_the_checkpoints_config(tmp_path, dataset):
    out = tmp_path / "m.ckpt"
    assert invoke("fit-model", dataset, "--out", out, "--steps", 2, "--set", "model.z_dim=6", "-q").exit_code == 0
    r = invoke("fit-model", dataset, "--out", out, "--resume", "--extra-steps", 1, "--print-config", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["model"]["z_dim"] == 6 and read_checkpoint(out).meta.step == 2
