"""Sweeps (lssm_cli.run.sweep) with Optuna: trials, objective, pruning, resuming after a kill,
the best config. Most run a stand-in for lssm (fake_stage.py); one runs real stages (slow)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

pytest.importorskip("optuna")

from lssm_cli.config.loader import load_model  # noqa: E402
from lssm_cli.errors import LssmError  # noqa: E402
from lssm_cli.models.settings import FitConfig  # noqa: E402
from lssm_cli.run import sweep as sweep_module  # noqa: E402
from lssm_cli.run.sweep import Sweep, SweepConfig, figure, stages, summary  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FAKE = Path(__file__).with_name("fake_stage.py")
SPACE = {"model.z_dim": {"low": 1, "high": 9}, "train.lr": {"low": 1e-4, "high": 1e-2, "log": True}}


def config(**over):
    return SweepConfig(**{"fit_model": "d.h5 --steps 3", "evaluate": ["--data", "d.h5"], "space": SPACE,
                          "objective": "model.mse.5", **over})


@pytest.fixture
def fake(monkeypatch):
    monkeypatch.setattr(sweep_module, "PROGRAM", ("-", str(FAKE)))


def trials_of(sweep):
    return sweep.study.get_trials(deepcopy=False)


def test_a_sweep_runs_its_trials_scores_the_objective_and_writes_the_best_config(tmp_path, fake):
    seen = []
    sweep = Sweep(config(), tmp_path, tmp_path / "sw", lambda n, state, v, error: seen.append((n, state, v)))
    assert sweep.run(3) == 3
    done = trials_of(sweep)
    assert [t.state.name for t in done] == ["COMPLETE"] * 3 and [s[:2] for s in seen] == [(i, "complete") for i in range(3)]
    for t in done:  # the objective is the figure evaluate printed for the trial's values
        assert t.value == pytest.approx((t.params["model.z_dim"] - 5) ** 2 + t.params["train.lr"])
    best = min(done, key=lambda t: t.value)
    summary_ = json.loads((tmp_path / "sw" / "best.json").read_text())
    assert summary_["trial"] == best.number and summary_["params"] == best.params
    written = load_model(FitConfig, tmp_path / "sw" / "best-model.yaml")  # ready for --config
    assert written.params["z_dim"] == best.params["model.z_dim"] and written.train["lr"] == best.params["train.lr"]
    assert summary(sweep)["trials"] == 3 and sweep.run(3) == 0  # nothing left to do


def test_a_failing_stage_fails_its_trial_and_the_sweep_goes_on(tmp_path, fake):
    sweep = Sweep(config(space={"model.z_dim": {"choices": [0]}}), tmp_path, tmp_path / "sw")
    sweep.run(2)
    assert [t.state.name for t in trials_of(sweep)] == ["FAIL", "FAIL"]
    assert "evaluate exited 1: error: z_dim 0 fails" in trials_of(sweep)[0].user_attrs["error"]
    assert len(sweep.finished()) == 2 and sweep.write_best() is None


def test_trials_worse_than_the_median_at_a_step_are_pruned(tmp_path, fake, monkeypatch):
    space = {"model.z_dim": {"choices": [5, 4, 9]}}
    cfg = config(space=space, prune={"metric": "val_recon", "startup_trials": 2})
    sweep = Sweep(cfg, tmp_path, tmp_path / "sw")
    for z in (5, 4, 9):
        sweep.study.enqueue_trial({"model.z_dim": z})
    sweep.run(3)
    assert [t.state.name for t in trials_of(sweep)] == ["COMPLETE", "COMPLETE", "PRUNED"]
    assert trials_of(sweep)[2].intermediate_values  # reported from metrics.jsonl


DRIVER = """import sys
from pathlib import Path
from lssm_cli.run import sweep
from lssm_cli.run.sweep import Sweep, SweepConfig
sweep.PROGRAM = ("-", sys.argv[3])
Sweep(SweepConfig.model_validate_json(sys.argv[2]), Path(sys.argv[1]), Path(sys.argv[1]) / "sw").run(3, int(sys.argv[4]))
"""


@pytest.mark.parametrize("parallel", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_a_sweep_killed_mid_trial_resumes_and_loses_or_repeats_no_trial(tmp_path, fake, parallel):
    cfg = config()
    env = dict(os.environ, FAKE_STEP_S="0.3", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    driver = subprocess.Popen([sys.executable, "-c", DRIVER, str(tmp_path), cfg.model_dump_json(), str(FAKE), str(parallel)],
                              env=env, stderr=subprocess.PIPE)
    pid_file = tmp_path / "sw" / "trial-0001" / "model.pid"
    deadline = time.monotonic() + 60
    while not pid_file.exists() and time.monotonic() < deadline and driver.poll() is None:
        time.sleep(0.05)
    assert pid_file.exists(), driver.stderr.read().decode()
    time.sleep(0.1)
    stage_pid = int(pid_file.read_text())
    driver.send_signal(signal.SIGKILL)
    driver.wait(10)
    for _ in range(50):  # the stage dies with the driver
        try:
            os.kill(stage_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        pytest.fail("the stage outlived the killed driver")
    sweep = Sweep(cfg, tmp_path, tmp_path / "sw")
    assert sweep.recover() >= 1 and sweep.recover() == 0  # queued again once
    sweep.run(3, parallel)
    states = [t.state.name for t in trials_of(sweep)]
    interrupted = [t for t in trials_of(sweep) if t.user_attrs.get("interrupted")]
    complete = [t for t in trials_of(sweep) if t.state.name == "COMPLETE"]
    assert len(complete) == 3 and states.count("FAIL") == len(interrupted)  # every other trial is an interrupted one
    # each interrupted trial ran again with its values, once
    for t in interrupted:
        assert sum(c.params == t.params for c in complete) == 1
    assert len({json.dumps(c.params, sort_keys=True) for c in complete}) == 3
    assert json.loads((tmp_path / "sw" / "best.json").read_text())["trial"] in [c.number for c in complete]


def test_the_stage_commands_carry_the_trials_values_to_the_stages_that_take_them(tmp_path):
    cfg = config(fit_policy="--data d.h5 --steps 2", space={"model.z_dim": {"low": 1, "high": 2}, "mbac.horizon": {"low": 3, "high": 4}})
    (fit, f_args), (pol, p_args), (ev, e_args) = stages(cfg, tmp_path, {"model.z_dim": 2, "mbac.horizon": 3})
    assert (fit, pol, ev) == ("fit-model", "fit-policy", "evaluate")
    assert f_args[:3] == ["d.h5", "--steps", "3"] and "model.z_dim=2" in f_args and "mbac.horizon=3" not in f_args
    assert p_args[0] == str(tmp_path / "model.ckpt") and "mbac.horizon=3" in p_args and "model.z_dim=2" not in p_args
    assert e_args[0] == str(tmp_path / "policy.ckpt") and "--json" in e_args


def test_a_space_over_a_setting_no_stage_takes_is_refused():
    with pytest.raises(ValueError, match="'mbac.horizon' is no setting of the stages"):
        config(space={"mbac.horizon": {"low": 1, "high": 3}})
    with pytest.raises(ValueError, match="either low and high or choices"):
        config(space={"model.z_dim": {"low": 1}})


def test_the_objective_is_a_dotted_path_into_the_evaluation():
    doc = {"model": {"mse": {"10": 0.5}}, "runs": [{"x": 2}], "bad": "text", "nan": None}
    assert figure(doc, "model.mse.10") == 0.5 and figure(doc, "runs.0.x") == 2.0
    assert figure(doc, "nan") != figure(doc, "nan")  # NaN: the trial fails
    with pytest.raises(LssmError, match="has no 'rmse'"):
        figure(doc, "model.rmse.10")
    with pytest.raises(LssmError, match="not a number"):
        figure(doc, "bad")


@pytest.mark.slow
def test_lssm_sweep_runs_real_stages_resumes_and_writes_a_config_fit_model_takes(tmp_path, write_dataset):
    write_dataset(tmp_path / "d.h5", episodes=4, env_id="e")
    sets = " ".join(f"--set train.{k}" for k in ("batch_size=8", "min_window=16", "max_window=16", "log_every=2", "threads=1"))
    (tmp_path / "sw.yaml").write_text(yaml.safe_dump({
        "fit_model": f"d.h5 --steps 4 {sets}", "evaluate": "--data d.h5 --horizons 1,5",
        "space": {"model.z_dim": {"low": 2, "high": 6}}, "objective": "model.mse.5", "prune": {"metric": "val_recon"}}))
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))

    def lssm(*args):
        return subprocess.run([sys.executable, "-m", "lssm_cli", *map(str, args)], capture_output=True, text=True,
                              env=env, cwd=tmp_path, timeout=600)

    first = lssm("sweep", "sw.yaml", "--trials", 2, "--out", "sw", "--json")
    assert first.returncode == 0, first.stderr
    res = lssm("sweep", "sw.yaml", "--trials", 3, "--out", "sw", "--json")  # resumes: one more
    assert res.returncode == 0, res.stderr
    assert "resuming the sweep (2 of 3 trials finished)" in res.stderr
    out = json.loads(res.stdout)
    assert out["trials"] == 3 and sum(out["states"].values()) == 3
    fit = lssm("fit-model", "d.h5", "--config", "sw/best-model.yaml", "-o", "best.ckpt", "--steps", 1, "--quiet")
    assert fit.returncode == 0, fit.stderr
    changed = (tmp_path / "sw.yaml").read_text().replace("high: 6", "high: 7")
    (tmp_path / "sw.yaml").write_text(changed)
    refused = lssm("sweep", "sw.yaml", "--trials", 3, "--out", "sw")
    assert refused.returncode == 2 and "holds a sweep of another config" in refused.stderr


def test_the_example_sweep_file_is_valid():
    cfg = load_model(SweepConfig, ROOT / "examples" / "sweeps" / "slds-dvbf-mse.yaml")
    assert cfg.objective == "model.mse.10" and "model.z_dim" in cfg.space


def test_without_optuna_a_sweep_names_the_extra(tmp_path, monkeypatch):
    from lssm_cli.errors import MissingExtraError

    monkeypatch.setitem(sys.modules, "optuna", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'lssm\[sweep\]'"):
        Sweep(config(), tmp_path, tmp_path / "sw")


def test_without_ray_a_sweep_on_ray_names_the_extra(tmp_path, monkeypatch):
    from lssm_cli.errors import MissingExtraError

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(MissingExtraError, match=r"--ray needs the 'ray' extra: pip install 'lssm\[ray\]'"):
        Sweep(config(), tmp_path, tmp_path / "sw").run(1, ray="local")


@pytest.fixture(scope="module")
def ray_instance():
    """A local instance whose workers run fake stages of 3 x 0.3 s (they take the environment
    Ray started with), so that a pruned fit is cancelled before it ends."""
    ray = pytest.importorskip("ray")
    before = os.environ.get("FAKE_STEP_S")
    os.environ["FAKE_STEP_S"] = "0.3"
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    finally:
        if before is None:
            del os.environ["FAKE_STEP_S"]
        else:
            os.environ["FAKE_STEP_S"] = before
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_a_sweep_on_ray_runs_its_stages_as_ray_tasks_and_prunes_there(tmp_path, fake, ray_instance):
    """Starting Ray takes 10-20 s on 2 busy cores: slow, one local instance for the module."""
    sweep = Sweep(config(), tmp_path, tmp_path / "sw")
    assert sweep.run(3, ray="local") == 3  # the instance already running; 2 trials at once (its CPUs)
    done = trials_of(sweep)
    assert [t.state.name for t in done] == ["COMPLETE"] * 3
    for t in done:
        assert t.value == pytest.approx((t.params["model.z_dim"] - 5) ** 2 + t.params["train.lr"])
        parent = int((tmp_path / "sw" / f"trial-{t.number:04d}" / "model.ppid").read_text())
        assert parent != os.getpid()  # the stage ran under a Ray worker, not under this driver
    assert json.loads((tmp_path / "sw" / "best.json").read_text())["trial"] == min(done, key=lambda t: t.value).number
    assert ray_instance.is_initialized()  # an instance it did not start is left running
    cfg = config(space={"model.z_dim": {"choices": [5, 4, 9]}}, prune={"metric": "val_recon", "startup_trials": 2})
    pruned = Sweep(cfg, tmp_path, tmp_path / "pr")
    for z in (5, 4, 9):
        pruned.study.enqueue_trial({"model.z_dim": z})
    pruned.run(3, parallel=1, ray="local")
    assert [t.state.name for t in trials_of(pruned)] == ["COMPLETE", "COMPLETE", "PRUNED"]
    assert not (tmp_path / "pr" / "trial-0002" / "model.ckpt").exists()  # its task was cancelled mid-fit


@pytest.mark.slow
def test_lssm_sweep_ray_runs_the_trials_there(tmp_path, fake, ray_instance):
    from typer.testing import CliRunner

    from lssm_cli.cli.main import app

    cfg = tmp_path / "sw.yaml"
    cfg.write_text(yaml.safe_dump(config().model_dump(mode="json")))
    r = CliRunner().invoke(app, ["sweep", str(cfg), "--trials", "2", "--out", str(tmp_path / "sw"), "--ray", "local", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["states"] == {"complete": 2}
    assert int((tmp_path / "sw" / "trial-0001" / "model.ppid").read_text()) != os.getpid()


def test_lssm_sweep_prints_a_line_per_trial_resumes_and_refuses_another_config(tmp_path, fake):
    from typer.testing import CliRunner

    from lssm_cli.cli.main import app

    cfg = tmp_path / "sw.yaml"
    cfg.write_text(yaml.safe_dump(config().model_dump(mode="json")))
    runner = CliRunner()
    first = runner.invoke(app, ["sweep", str(cfg), "--trials", "2", "--out", str(tmp_path / "sw")])
    assert first.exit_code == 0, first.output
    assert "trial 0: complete, model.mse.5 = " in first.stderr and "2 trials -> " in first.stderr
    again = runner.invoke(app, ["sweep", str(cfg), "--trials", "3", "--out", str(tmp_path / "sw"), "--json"])
    assert again.exit_code == 0, again.output
    assert "resuming the sweep (2 of 3 trials finished)" in again.stderr
    assert json.loads(again.stdout)["trials"] == 3 and json.loads(again.stdout)["states"] == {"complete": 3}
    cfg.write_text(yaml.safe_dump(config(direction="maximize").model_dump(mode="json")))
    refused = runner.invoke(app, ["sweep", str(cfg), "--trials", "3", "--out", str(tmp_path / "sw")])
    assert refused.exit_code == 2 and "holds a sweep of another config" in refused.stderr
    fresh = runner.invoke(app, ["sweep", str(cfg), "--trials", "1", "--out", str(tmp_path / "sw"), "--overwrite", "--json"])
    assert fresh.exit_code == 0 and json.loads(fresh.stdout)["trials"] == 1


def test_a_range_with_float_bounds_is_sampled_as_floats_and_one_of_ints_as_ints(tmp_path, fake):
    cfg = SweepConfig.model_validate(yaml.safe_load(
        "fit_model: d.h5\nevaluate: --data d.h5\nobjective: model.mse.5\n"
        "space: {train.relabel_goals: {low: 0.0, high: 1.0}, model.z_dim: {low: 1, high: 9}}\n"))
    sweep = Sweep(cfg, tmp_path, tmp_path / "sw")
    drawn = [sweep._suggest(sweep.study.ask()) for _ in range(5)]
    assert all(isinstance(v["model.z_dim"], int) for v in drawn)
    assert all(isinstance(v["train.relabel_goals"], float) for v in drawn)
    assert len({v["train.relabel_goals"] for v in drawn}) == 5  # not only 0 and 1


def test_lssm_sweep_with_a_relative_out_and_the_file_elsewhere_runs_and_overwrite_keeps_inputs(tmp_path, fake, monkeypatch):
    from typer.testing import CliRunner

    from lssm_cli.cli.main import app

    (tmp_path / "cfgs").mkdir()
    (tmp_path / "cfgs" / "d.h5").write_bytes(b"data")
    cfg = tmp_path / "cfgs" / "sw.yaml"
    cfg.write_text(yaml.safe_dump(config().model_dump(mode="json")))
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    ran = runner.invoke(app, ["sweep", "cfgs/sw.yaml", "--trials", "1", "--out", "sw"])
    assert ran.exit_code == 0 and "trial 0: complete" in ran.stderr, ran.output
    for out in ("cfgs", "."):  # a folder holding the sweep file or its data is never removed
        refused = runner.invoke(app, ["sweep", "cfgs/sw.yaml", "--trials", "1", "--out", out, "--overwrite"])
        assert refused.exit_code == 2 and refused.stderr.count("\n") == 1, refused.output
    assert cfg.exists() and (tmp_path / "cfgs" / "d.h5").read_bytes() == b"data"
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("x")
    refused = runner.invoke(app, ["sweep", "cfgs/sw.yaml", "--trials", "1", "--out", "other", "--overwrite"])
    assert refused.exit_code == 2 and "not a sweep folder" in refused.stderr and (tmp_path / "other" / "keep.txt").exists()


def test_a_sweep_where_no_trial_completes_fails_in_one_line_naming_the_reason(tmp_path, fake):
    from typer.testing import CliRunner

    from lssm_cli.cli.main import app

    cfg = tmp_path / "sw.yaml"
    cfg.write_text(yaml.safe_dump(config(space={"model.z_dim": {"choices": [0]}}).model_dump(mode="json")))
    res = CliRunner().invoke(app, ["sweep", str(cfg), "--trials", "1", "--out", str(tmp_path / "sw")])
    assert res.exit_code == 1 and "trial 0: fail: evaluate exited 1: error: z_dim 0 fails" in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("error: no trial of the sweep completed")
    assert "Traceback" not in res.stderr and "[W " not in res.stderr
