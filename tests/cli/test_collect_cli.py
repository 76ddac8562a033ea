"""End-to-end tests of `lssm collect`, `lssm info` and `lssm export-minari`."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.data import load_episodes, read_header

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_collect_json_summary_and_info(tmp_path):
    out = tmp_path / "d.h5"
    r = invoke("collect", "--env", "panda-sim", "--episodes", 2, "--out", out, "--seed", 3, "--json")
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["episodes"] == 2 and summary["file"] == str(out) and summary["steps"] > 0
    assert {"seconds", "steps_per_s"} <= summary.keys()
    h = read_header(out)
    assert h.total_episodes == 2 and h.seed == 3 and h.collection_policy == "random"
    info = invoke("info", out, "--json")
    assert info.exit_code == 0, info.output
    d = json.loads(info.stdout)
    assert d["episodes"] == 2 and d["steps"] == summary["steps"] and d["robot"] == "panda-sim"
    joints = next(s for s in d["streams"] if s["name"] == "joint_angles")
    assert joints["shape"] == [7] and len(joints["observed_min"]) == 7
    assert all(-0.6 <= a["observed_min"] <= a["observed_max"] <= 0.6 for a in d["actions"])
    human = invoke("info", out)
    assert human.exit_code == 0 and "joint_angles" in human.stdout and "collection runs" in human.stdout


def test_two_workers_give_the_same_data_as_one(tmp_path):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    for path, w in ((a, 1), (b, 2)):
        r = invoke("collect", "--episodes", 3, "--out", path, "--seed", 11, "--workers", w, "--policy", "ou", "-q")
        assert r.exit_code == 0, r.output
    for ea, eb in zip(load_episodes(a), load_episodes(b), strict=True):
        assert ea.seed == eb.seed
        np.testing.assert_array_equal(ea.actions, eb.actions)
        for k in ea.observations:
            np.testing.assert_array_equal(ea.observations[k], eb.observations[k])
        np.testing.assert_array_equal(ea.rewards, eb.rewards)
    assert read_header(b).collection_policy_params == {"damping": 0.05, "std": 0.2}


def test_append_and_overwrite(tmp_path):
    out = tmp_path / "d.h5"
    assert invoke("collect", "-n", 1, "--out", out, "--seed", 1, "-q").exit_code == 0
    first = load_episodes(out)[0]
    refused = invoke("collect", "-n", 1, "--out", out, "--seed", 1)
    assert refused.exit_code == 2 and "--append or --overwrite" in refused.output
    assert invoke("collect", "-n", 2, "--out", out, "--seed", 1, "--append", "-q").exit_code == 0
    eps = load_episodes(out)
    assert len(eps) == 3 and eps[0].seed == first.seed and len({e.seed for e in eps}) == 3
    assert invoke("collect", "-n", 1, "--out", out, "--overwrite", "-q").exit_code == 0
    assert read_header(out).total_episodes == 1


@pytest.mark.parametrize(
    "args, code, message",
    [
        (["--env", "mars-rover"], 2, "unknown env 'mars-rover'"),
        (["--policy", "genius"], 2, "unknown policy 'genius'"),
        (["--episodes", "-3"], 2, "--episodes"),
        (["--workers", "0"], 2, "--workers"),
        (["--policy", "ou", "--set", "policy.damping"], 2, "must look like section.field=value"),
        (["--policy", "ou", "--set", "policy.temperature=3"], 2, "policy has no setting 'temperature' (known: damping, std)"),
        (["--policy", "ou", "--set", "policy.damping=0"], 2, "--set policy.damping=0: Input should be greater than 0"),
        (["--append", "--overwrite"], 2, "exclude each other"),
        (["--seed", str(2**64)], 2, "--seed"),
    ],
)
def test_usage_errors_are_one_line_and_write_nothing(tmp_path, args, code, message):
    out = tmp_path / "d.h5"
    r = invoke("collect", "--out", out, "-n", 1, *args)
    assert r.exit_code == code, r.output
    assert message in r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    assert "Traceback" not in r.output
    assert list(tmp_path.iterdir()) == []


def test_unwritable_path_and_bad_config(tmp_path):
    r = invoke("collect", "-n", 1, "--out", tmp_path / "no" / "such" / "dir" / "d.h5")
    assert r.exit_code == 2 and "does not exist" in r.output
    import yaml

    cfg = yaml.safe_load(Path(__file__).resolve().parents[2].joinpath("examples/robots/panda-sim.yaml").read_text())
    cfg["streams"][0]["ranges"][6] = [2.8973, 2.8973]  # the Table 3.5 typo
    bad = tmp_path / "robot.yaml"
    bad.write_text(yaml.safe_dump(cfg))
    r = invoke("collect", "-n", 1, "--out", tmp_path / "d.h5", "--config", bad)
    assert r.exit_code == 2 and str(bad) in r.output and "joint_angles" in r.output and "(j7)" in r.output
    assert not (tmp_path / "d.h5").exists()


def test_config_that_does_not_fit_the_env(tmp_path, panda_config):
    cfg = panda_config.model_dump(mode="json")
    cfg["streams"] = cfg["streams"][:3]  # no goal streams
    p = tmp_path / "robot.json"
    p.write_text(json.dumps(cfg))
    r = invoke("collect", "-n", 1, "--out", tmp_path / "d.h5", "--config", p)
    assert r.exit_code == 2 and "goal_position" in r.output, r.output
    assert not (tmp_path / "d.h5").exists()


def test_appending_with_another_robot_config_is_refused(tmp_path, panda_config):
    out = tmp_path / "d.h5"
    assert invoke("collect", "-n", 1, "--out", out, "-q").exit_code == 0
    cfg = panda_config.model_dump(mode="json")
    cfg["streams"][1]["ranges"][2] = [0.0, 3.0]
    p = tmp_path / "robot.yaml"
    import yaml

    p.write_text(yaml.safe_dump(cfg))
    before = out.read_bytes()
    r = invoke("collect", "-n", 1, "--out", out, "--append", "--config", p)
    assert r.exit_code == 2 and "robot config differs" in r.output
    assert out.read_bytes() == before


def test_info_errors(tmp_path):
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        f["x"] = 1
    r = invoke("info", plain)
    assert r.exit_code == 1 and "not an lssm dataset" in r.output and len(r.output.strip().splitlines()) == 1
    r = invoke("info", tmp_path / "missing.h5")
    assert r.exit_code == 1 and "no such file" in r.output


def test_info_on_a_fifo_fails_at_once(tmp_path):
    fifo = tmp_path / "pipe.h5"
    os.mkfifo(fifo)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "lssm_cli", "info", str(fifo)], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith(f"error: {fifo}: not a regular file") and len(r.stderr.splitlines()) == 1


def test_collect_and_export_never_write_over_their_inputs(tmp_path):
    pytest.importorskip("minari")
    robot = tmp_path / "robot.yaml"
    robot.write_text(Path(__file__).resolve().parents[2].joinpath("examples/robots/panda-sim.yaml").read_text())
    before = robot.read_text()
    r = invoke("collect", "-n", 1, "--config", robot, "--out", robot, "--overwrite")
    assert r.exit_code == 2 and "is also an input of this command" in r.output, r.output
    assert robot.read_text() == before
    folder = tmp_path / "mx"
    assert invoke("collect", "-n", 1, "--out", tmp_path / "d.h5", "-q").exit_code == 0
    assert invoke("export-minari", tmp_path / "d.h5", folder, "--json").exit_code == 0
    os.replace(tmp_path / "d.h5", folder / "d.h5")  # the dataset now lies in the export
    r = invoke("export-minari", folder / "d.h5", folder, "--overwrite")
    assert r.exit_code == 2 and "holds an input of this command" in r.output, r.output
    r = invoke("export-minari", folder / "d.h5", folder / "d.h5", "--overwrite")
    assert r.exit_code == 2 and "is also an input" in r.output, r.output
    assert read_header(folder / "d.h5").total_episodes == 1


def test_export_minari_loads_in_minari(tmp_path):
    minari = pytest.importorskip("minari")
    out = tmp_path / "d.h5"
    assert invoke("collect", "-n", 2, "--out", out, "--seed", 5, "-q").exit_code == 0
    r = invoke("export-minari", out, tmp_path / "mx", "--json")
    assert r.exit_code == 0, r.output
    ds = minari.MinariDataset(str(tmp_path / "mx"))
    assert ds.total_episodes == 2
    assert json.loads(r.stdout) == {"dir": str(tmp_path / "mx"), "id": ds.id, "episodes": 2, "steps": ds.total_steps}
    ours = load_episodes(out)
    for theirs, mine in zip(ds.iterate_episodes(), ours, strict=True):
        np.testing.assert_array_equal(theirs.actions, mine.actions)
        np.testing.assert_array_equal(theirs.observations["joint_angles"], mine.observations["joint_angles"])


def test_version_and_help():
    r = invoke("--version")
    assert r.exit_code == 0 and r.stdout.startswith("lssm ")
    r = invoke("--help")
    assert r.exit_code == 0
    for cmd in ("collect", "info", "export-minari"):
        assert cmd in r.stdout


def _cli_env():
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_sigkill_of_a_real_collect_keeps_committed_episodes(tmp_path):
    """Kill `lssm collect` with SIGKILL mid-run: the file opens and holds whole episodes."""
    out = tmp_path / "d.h5"
    cmd = [sys.executable, "-m", "lssm_cli", "collect", "-n", "1000", "--out", str(out), "--seed", "0", "-q"]
    p = subprocess.Popen(cmd, env=_cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if out.exists():
            try:
                if read_header(out).total_episodes >= 3:
                    break
            except Exception:  # noqa: BLE001  (a reader racing the rename may retry)
                pass
        time.sleep(0.05)
    time.sleep(0.13)  # land somewhere inside an episode or a commit
    p.send_signal(signal.SIGKILL)
    p.wait(10)
    h = read_header(out)
    eps = load_episodes(out)
    assert h.total_episodes == len(eps) >= 3
    assert [e.id for e in eps] == list(range(len(eps)))
    for e in eps:
        assert (e.terminations | e.truncations)[-1]
        assert all(v.shape[0] == e.num_steps + 1 for v in e.observations.values())
    assert sum(e.num_steps for e in eps) == h.total_steps
    # a later run appends after the killed one, cleaning up its leftovers
    r = subprocess.run(cmd[:4] + ["-n", "1", "--out", str(out), "--append", "-q"], env=_cli_env(), capture_output=True)
    assert r.returncode == 0, r.stderr
    assert read_header(out).total_episodes == len(eps) + 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5"]


def test_json_stdout_is_clean_in_a_real_process(tmp_path):
    out = tmp_path / "d.h5"
    r = subprocess.run(
        [sys.executable, "-m", "lssm_cli", "collect", "-n", "1", "--out", str(out), "--json"],
        env=_cli_env(), capture_output=True, text=True,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["episodes"] == 1
    assert "\x1b" not in r.stderr  # no progress bar escape codes when stderr is not a terminal


def test_export_minari_to_a_relative_directory(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    monkeypatch.chdir(tmp_path)
    assert invoke("collect", "-n", 1, "--out", "d.h5", "--seed", 5, "-q").exit_code == 0
    r = invoke("export-minari", "d.h5", "sub_mx")
    assert r.exit_code == 0, r.output
    assert minari.MinariDataset(str(tmp_path / "sub_mx")).total_episodes == 1


@pytest.mark.slow
def test_a_file_size_limit_ends_collect_with_one_line(tmp_path):
    """`lssm collect` under RLIMIT_FSIZE (SIGXFSZ ignored), fresh and --append: one error
    line, exit 1, the committed episodes kept, no shadow, spare or lock left (it segfaulted)."""
    import resource

    out = tmp_path / "d.h5"
    committed = 0
    for limit, extra in ((300_000, []), (600_000, ["--append"])):
        def limited(limit=limit):
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

        r = subprocess.run([sys.executable, "-m", "lssm_cli", "collect", "-n", "100", "--out", str(out), "--seed", "0",
                            "-q", *extra], env=_cli_env(), capture_output=True, text=True, preexec_fn=limited, timeout=120)
        assert r.returncode == 1, r.stderr[-2000:]
        n = read_header(out).total_episodes
        assert r.stderr.splitlines() == [f"error: {out}: file too large; it keeps its {n} committed episodes"]
        assert n > committed and len(load_episodes(out)) == n
        assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5"]
        committed = n
