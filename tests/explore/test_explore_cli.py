"""End-to-end tests of `lssm explore`."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest
import typer
from typer.testing import CliRunner

from lssm_cli.cli.explore import explore

ROOT = Path(__file__).resolve().parents[2]
GRIDS = ROOT / "examples" / "grids"
runner = CliRunner()


def _app():
    from lssm_cli.cli import main

    if any(c.name == "explore" for c in main.app.registered_commands):
        return main.app
    app = typer.Typer()
    app.callback()(lambda: None)
    app.command("explore")(explore)
    return app


def invoke(*args):
    return runner.invoke(_app(), ["explore", *[str(a) for a in args]])


def test_json_summary_of_the_chain(tmp_path):
    out = tmp_path / "chain.h5"
    r = invoke("--env", GRIDS / "chain.txt", "--criterion", "novelty", "--steps", 10_000, "--seed", 0, "--out", out, "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["visits"] == [2000] * 5 and d["file"] == str(out) and d["complete"]
    assert d["lava"] is None and d["actions"] == ["left"] + ["right"] * 8 and sum(d["action_counts"]) == 10_000
    assert {"seconds", "steps_per_s", "seed", "samples", "cells"} <= d.keys()
    with h5py.File(out, "r") as f:
        assert f["visits"][()].tolist() == [2000] * 5 and f.attrs["criterion"] == "novelty"


def test_lava_map_reports_the_ratio_against_information_gain_and_plots(tmp_path):
    out = tmp_path / "lava.h5"
    r = invoke(
        "--env", GRIDS / "lava.txt", "--criterion", "eg", "--horizon", 1, "--steps", 300, "--seed", 2,
        "--out", out, "--plots", tmp_path / "png", "--json",
    )
    assert r.exit_code == 0, r.output
    lava = json.loads(r.stdout)["lava"]
    assert lava["cells"] == 4 and sum(lava["ig_visits"]) == 300
    assert lava["ratio_vs_ig"] == pytest.approx(lava["visit_ratio"] / lava["ig_visit_ratio"])
    pngs = sorted(p.name for p in (tmp_path / "png").iterdir())
    assert pngs == ["lava-actions.png", "lava-ig_visits.png", "lava-lava_ratio.png", "lava-visits.png"]
    assert all((tmp_path / "png" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    r = invoke("--env", GRIDS / "lava.txt", "--criterion", "ig", "--steps", 300, "--seed", 2, "--out", tmp_path / "ig.h5", "--json")
    assert json.loads(r.stdout)["lava"]["ratio_vs_ig"] == pytest.approx(1.0)


def test_human_output_draws_the_visits_on_the_map(tmp_path):
    r = invoke("--env", GRIDS / "chain.txt", "--criterion", "ig", "--steps", 50, "--seed", 1, "--out", tmp_path / "c.h5")
    assert r.exit_code == 0, r.output
    assert len(r.stdout.strip().splitlines()) == 1 and len(r.stdout.split()) == 5
    assert "IG on chain: 50 steps" in r.output


@pytest.mark.parametrize(
    "args, message",
    [
        (["--criterion", "curiosity"], "unknown criterion 'curiosity'"),
        (["--criterion", "ig", "--sequences"], "sequences applies to criterion eg only"),
        (["--criterion", "novelty", "--warm-start"], "warm_start applies to criterion eg only"),
        (["--criterion", "ig", "--set", "explorer.sequences=true"], "sequences applies to criterion eg only"),
        (["--set", "explorer.samples=0"], "--set explorer.samples=0: Input should be greater than or equal to 1"),
        (["--set", "explorer.horizons=2"], "explorer has no setting 'horizons'"),
        (["--overwrite", "--resume"], "exclude each other"),
    ],
)
def test_usage_errors_are_one_line_and_write_nothing(tmp_path, args, message):
    r = invoke("--env", GRIDS / "chain.txt", "--steps", 10, "--out", tmp_path / "r.h5", *args)
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], r.output
    assert list(tmp_path.iterdir()) == []


def test_layout_and_output_errors(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("S.?\n")
    r = invoke("--env", bad, "--steps", 5, "--out", tmp_path / "r.h5")
    assert r.exit_code == 2 and "unknown map character '?'" in r.output and f"{bad}:1:3" in r.output
    r = invoke("--env", tmp_path / "none.txt", "--steps", 5, "--out", tmp_path / "r.h5")
    assert r.exit_code == 2 and "no such layout file" in r.output
    r = invoke("--env", GRIDS / "chain.txt", "--steps", 5, "--out", tmp_path / "no" / "r.h5")
    assert r.exit_code == 2 and "does not exist" in r.output
    out = tmp_path / "r.h5"
    assert invoke("--env", GRIDS / "chain.txt", "--steps", 5, "--out", out, "-q").exit_code == 0
    r = invoke("--env", GRIDS / "chain.txt", "--steps", 5, "--out", out)
    assert r.exit_code == 2 and "--overwrite or --resume" in r.output
    assert invoke("--env", GRIDS / "chain.txt", "--steps", 5, "--out", out, "--overwrite", "-q").exit_code == 0
    r = invoke("--env", GRIDS / "empty-room.txt", "--steps", 9, "--out", out, "--resume")
    assert r.exit_code == 2 and "another layout" in r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.txt", "r.h5"]


def test_the_layout_is_never_its_own_output_and_a_locked_run_is_refused(tmp_path, lock_holder):
    lava = tmp_path / "lava.txt"
    lava.write_text((GRIDS / "lava.txt").read_text())
    (tmp_path / "alias.txt").symlink_to(lava)
    for out in (lava, tmp_path / "alias.txt"):
        r = invoke("--env", lava, "--steps", 5, "--out", out, "--overwrite")
        assert r.exit_code == 2 and "is also an input of this command" in r.output, r.output
    assert lava.read_text() == (GRIDS / "lava.txt").read_text()
    out = tmp_path / "r.h5"
    r = invoke("--env", GRIDS / "chain.txt", "--steps", 5, "--out", out, "--resume")
    assert r.exit_code == 0 and "no run to resume yet; starting a fresh one" in " ".join(r.stderr.split())
    before = out.read_bytes()
    lock_holder(out)
    r = invoke("--env", GRIDS / "chain.txt", "--steps", 9, "--out", out, "--resume")
    assert r.exit_code == 1 and r.output.strip() == f"error: another lssm process is writing {out}", r.output
    assert out.read_bytes() == before


def test_resume_continues_with_the_stored_seed(tmp_path):
    out = tmp_path / "r.h5"
    args = ["--env", GRIDS / "noisy-actions-0.2.txt", "--criterion", "surprise", "--out", out, "--json"]
    full = invoke(*args[:4], "--out", tmp_path / "full.h5", "--steps", 200, "--seed", 5, "--json")
    part = invoke(*args, "--steps", 120, "--seed", 5)
    assert part.exit_code == 0 and full.exit_code == 0
    more = invoke(*args, "--steps", 200, "--resume")
    assert more.exit_code == 0, more.output
    a, b = json.loads(more.stdout), json.loads(full.stdout)
    assert a["seed"] == 5 and a["visits"] == b["visits"] and a["action_counts"] == b["action_counts"]


def _cli_env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


_SCRIPT = (
    "import typer; from lssm_cli.cli.explore import explore; app = typer.Typer(); "
    "app.callback()(lambda: None); app.command('explore')(explore); app()"
)


def test_sigterm_writes_what_it_has_and_the_run_resumes(tmp_path):
    out = tmp_path / "r.h5"
    base = [sys.executable, "-c", _SCRIPT, "explore", "--env", str(GRIDS / "lava.txt"), "--criterion", "eg", "--horizon", "2"]
    cmd = base + ["--steps", "1000000", "--seed", "0", "--out", str(out), "--checkpoint-every", "1"]
    p = subprocess.Popen(cmd, env=_cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not out.exists():
        time.sleep(0.05)
    time.sleep(0.3)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 130, err
    assert "interrupted" in err and "\x1b" not in err
    with h5py.File(out, "r") as f:
        done = int(f.attrs["completed_steps"])
        assert not f.attrs["complete"] and done > 0 and f["visits"][()].sum() == done
    assert sorted(x.name for x in tmp_path.iterdir()) == ["r.h5"]  # no temporary files left
    r = subprocess.run(base + ["--steps", str(done + 20), "--out", str(out), "--resume", "--json"],
                       env=_cli_env(), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["complete"] and sum(d["visits"]) == done + 20 and d["lava"]["ratio_vs_ig"] is not None
