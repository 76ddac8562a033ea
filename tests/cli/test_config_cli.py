"""One config tree across the commands: ``--set section.field=value``, ``--print-config``,
the old spellings, options whose defaults and help are the fields', and the resolved
settings saved with every output and shown by ``lssm info``."""

import json
from pathlib import Path

import pytest
import typer
import yaml
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.control.settings import MBACFit, MBACParams
from lssm_cli.data import read_header
from lssm_cli.explore.run import ExploreConfig
from lssm_cli.models.settings import FitConfig
from lssm_cli.run.settings import LoopParams

runner = CliRunner()
CHAIN = Path(__file__).resolve().parents[2] / "examples" / "grids" / "chain.txt"


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def inputs(tmp_path, write_dataset):
    """A panda-sim dataset, one recorded on drone-sim (by its header), and a stand-in model file."""
    write_dataset(tmp_path / "d.h5", episodes=2)
    write_dataset(tmp_path / "drone.h5", episodes=2, env_id="lssm/DroneSim-v0")
    (tmp_path / "m.ckpt").write_bytes(b"")  # --print-config reads no model
    return tmp_path


def commands(d):
    """(command line, a --set path it takes, the value) for every command that has settings."""
    return [
        (["fit-model", d / "d.h5", "--out", d / "o.ckpt"], "model.z_dim", 32),
        (["fit-model", d / "d.h5", "--out", d / "o.ckpt"], "train.batch_size", 64),
        (["fit-policy", d / "m.ckpt", "--data", d / "d.h5", "--out", d / "p.ckpt"], "mbac.horizon", 10),
        (["fit-policy", "--algo", "sac", "--env", "point-mass", "--out", d / "sac"], "sac.net_arch", [64, 64]),
        (["train", "--env", "point-mass", "--out", d / "run"], "loop.collect_steps", 200),
        (["train", "--env", "point-mass", "--out", d / "run"], "mbac.horizon", 10),
        (["train", "--env", "point-mass", "--out", d / "run"], "model.z_dim", 16),
        (["explore", "--env", CHAIN, "--out", d / "e.h5"], "explorer.samples", 5),
        (["collect", "--env", "point-mass", "--policy", "ou", "--out", d / "c.h5"], "policy.damping", 0.07),
    ]


def _at(settings, path):
    for part in path.split("."):
        settings = settings[part]
    return settings


def test_every_command_takes_set_and_prints_its_resolved_config_without_running(inputs):
    before = sorted(inputs.iterdir())
    for args, path, value in commands(inputs):
        text = value if isinstance(value, (int, float)) else json.dumps(value)
        r = invoke(*args, "--set", f"{path}={text}", "--print-config", "--json")
        assert r.exit_code == 0 and r.stderr == "", (args, r.output)
        settings = json.loads(r.stdout)
        assert _at(settings, path) == value, (args, settings)
        y = invoke(*args, "--set", f"{path}={text}", "--print-config")
        assert y.exit_code == 0 and yaml.safe_load(y.stdout) == settings, args
    assert sorted(inputs.iterdir()) == before  # nothing run, nothing written


def test_printed_configs_hold_every_setting_resolved(inputs):
    fit = json.loads(invoke("fit-model", inputs / "d.h5", "--out", inputs / "o.ckpt", "--model", "rssm", "--print-config", "--json").stdout)
    assert fit["kind"] == "rssm" and fit["preset"] == "small" and fit["model"]["h_dim"] == 32 and fit["train"]["lr"] == 1e-3
    assert set(fit["train"]) == set(FitConfig().resolve()[1].model_dump())
    loop = json.loads(invoke("train", "--env", "panda-sim", "--out", inputs / "run", "--print-config", "--json").stdout)
    assert set(loop) == {"loop", "model", "train", "mbac"} and loop["loop"]["env_steps"] == 60000
    assert loop["mbac"]["horizon"] == 10 and loop["mbac"]["reward"] == "decoded" and loop["mbac"]["critic"] == "value" and "policy" not in loop["loop"]
    explore = json.loads(invoke("explore", "--env", CHAIN, "--out", inputs / "e.h5", "--horizon", 2, "--print-config", "--json").stdout)
    assert explore["explorer"]["horizon"] == 2 and explore["explorer"]["seed"] is None  # drawn when the run starts


def test_the_drones_tuning_comes_with_its_data_or_env(inputs):
    def mbac(*args):
        r = invoke(*args, "--print-config", "--json")
        assert r.exit_code == 0, r.output
        return json.loads(r.stdout)

    drone = mbac("fit-policy", inputs / "m.ckpt", "--data", inputs / "drone.h5", "--out", inputs / "p.ckpt")
    panda = mbac("fit-policy", inputs / "m.ckpt", "--data", inputs / "d.h5", "--out", inputs / "p.ckpt")
    assert drone["env_preset"] == "drone" and panda["env_preset"] == "panda"
    assert (drone["mbac"]["prev_actions"], drone["mbac"]["ramp"], drone["mbac"]["horizon"], drone["mbac"]["batch_size"]) == (2, 8, 10, 128)
    assert (panda["mbac"]["prev_actions"], panda["mbac"]["horizon"], panda["mbac"]["batch_size"], panda["mbac"]["reward"]) == (0, 10, 64, "decoded")
    loop = mbac("train", "--env", "drone-sim", "--out", inputs / "run", "--set", "mbac.batch_size=32")
    assert loop["mbac"]["prev_actions"] == 2 and loop["mbac"]["action_range"] == "data" and loop["mbac"]["batch_size"] == 32


@pytest.mark.parametrize("args, old, path, value", [
    (["fit-model", "{d}/d.h5", "--out", "{d}/o.ckpt"], ["--set", "z_dim=4"], "model.z_dim", 4),
    (["fit-model", "{d}/d.h5", "--out", "{d}/o.ckpt"], ["--set", "params.hidden=16"], "model.hidden", 16),
    (["fit-model", "{d}/d.h5", "--out", "{d}/o.ckpt"], ["--set", "model=rssm"], "kind", "rssm"),
    (["fit-model", "{d}/d.h5", "--out", "{d}/o.ckpt"], ["--set", "switching=concrete"], "model.switching", "concrete"),
    (["fit-policy", "{d}/m.ckpt", "--data", "{d}/d.h5", "--out", "{d}/p.ckpt"], ["--set", "horizon=3"], "mbac.horizon", 3),
    (["fit-policy", "--algo", "sac", "--env", "point-mass", "--out", "{d}/sac"], ["--set", "net_arch=[16,16]"], "sac.net_arch", [16, 16]),
    (["train", "--env", "point-mass", "--out", "{d}/run"], ["--set", "iterations=5"], "loop.iterations", 5),
    (["train", "--env", "point-mass", "--out", "{d}/run"], ["--set", 'policy={"horizon": 3, "gamma": 0.9}'], "mbac.gamma", 0.9),
    (["train", "--env", "point-mass", "--out", "{d}/run"], ["--set", "critic=mc"], "mbac.critic", "mc"),
    (["train", "--env", "point-mass", "--out", "{d}/run"], ["--set", 'model_params={"z_dim": 4}'], "model.z_dim", 4),
    (["train", "--env", "point-mass", "--out", "{d}/run"], ["--set", 'model_train={"lr": 0.01}'], "train.lr", 0.01),
    (["train", "--env", "drone-sim", "--out", "{d}/run"], ["--set", 'initial_policy="pid"'], "loop.initial_policy", "pid"),
    (["collect", "--env", "point-mass", "--policy", "ou", "--out", "{d}/c.h5"], ["-p", "damping=0.1"], "policy.damping", 0.1),
])
def test_old_spellings_still_work_with_a_one_line_warning(inputs, args, old, path, value):
    args = [a.format(d=inputs) if isinstance(a, str) else a for a in args]
    r = invoke(*args, *old, "--print-config", "--json")
    assert r.exit_code == 0, r.output
    assert _at(json.loads(r.stdout), path) == value
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"warning: {old[0]} {old[1]} is deprecated; use --set "), r.stderr
    new = lines[0].split("; use ", 1)[1].split(" --set ")  # the new spelling gives the same settings, silently
    again = invoke(*args, *[x for n in new for x in ("--set", n.removeprefix("--set ").strip("'"))], "--print-config", "--json")
    assert again.exit_code == 0 and again.stderr == "" and json.loads(again.stdout) == json.loads(r.stdout), again.output


def test_an_old_spelling_still_runs(tmp_path):
    r = invoke("collect", "--env", "point-mass", "--policy", "ou", "-p", "damping=0.1", "-n", 1, "--out", tmp_path / "c.h5", "-q")
    assert r.exit_code == 0 and "use --set policy.damping=0.1" in r.stderr, r.output
    assert read_header(tmp_path / "c.h5").collection_policy_params == {"damping": 0.1, "std": 0.2}


def _click(command):
    return {p.name: p for p in typer.main.get_command(app).commands[command].params}


@pytest.mark.parametrize("command, param, field", [
    ("fit-model", "model", FitConfig.model_fields["model"]),
    ("fit-model", "preset", FitConfig.model_fields["preset"]),
    ("fit-policy", "preset", MBACFit.model_fields["preset"]),
    ("fit-policy", "critic", MBACParams.model_fields["critic"]),
    ("train", "env_steps", LoopParams.model_fields["env_steps"]),
    *[("explore", name, ExploreConfig.model_fields[name]) for name in ("criterion", "horizon", "steps", "samples", "sequences", "warm_start")],
    ("explore", "seed", ExploreConfig.model_fields["seed"]),
])
def test_help_defaults_and_texts_are_the_fields(command, param, field):
    """--help cannot drift from the config: the options' help, default and bounds are the
    fields' (a given option overrides the field; not given, the field's default holds)."""
    p = _click(command)[param]
    assert p.help.startswith(field.description)
    if field.annotation is bool:
        assert p.default is field.default is False
    else:
        assert p.default is None
        assert p.show_default == (False if field.default is None or param == "seed" else str(field.default))
        bounds = {type(m).__name__: m for m in field.metadata}
        if "Ge" in bounds:
            assert p.min == bounds["Ge"].ge
        if "Le" in bounds:
            assert p.max == bounds["Le"].le
    text = " ".join(runner.invoke(app, [command, "--help"], env={"COLUMNS": "400"}).stdout.split())
    assert " ".join(field.description.split()[:4]) in text
    if field.default is not None and param != "seed" and field.annotation is not bool:
        assert f"[default: ({field.default})]" in text


def test_a_fit_resolves_its_config_once(tmp_path, write_dataset, monkeypatch):
    calls = []
    real = FitConfig._resolve
    monkeypatch.setattr(FitConfig, "_resolve", lambda self, source: calls.append(source) or real(self, source))
    data = write_dataset(tmp_path / "d.h5", episodes=3)
    cfg = tmp_path / "m.yaml"
    cfg.write_text("params: {z_dim: 4}\n")
    r = invoke("fit-model", data, "--out", tmp_path / "m.ckpt", "--config", cfg, "--set", "train.log_every=2", "--steps", 2, "-q")
    assert r.exit_code == 0, r.output
    assert len(calls) == 1, calls


def test_the_resolved_config_is_saved_with_the_outputs_and_shown_by_info(tmp_path, write_dataset):
    data = write_dataset(tmp_path / "d.h5", episodes=3)
    fit = ["fit-model", data, "--out", tmp_path / "m.ckpt", "--set", "model.z_dim=4", "--set", "train.log_every=2"]
    printed = json.loads(invoke(*fit, "--print-config", "--json").stdout)
    assert invoke(*fit, "--steps", 2, "-q").exit_code == 0
    d = json.loads(invoke("info", tmp_path / "m.ckpt", "--json").stdout)
    assert {"kind": d["model"], "preset": d["fit_config"]["preset"], "model": d["params"], "train": d["train"]} == printed
    assert d["fit_config"]["params"] == printed["model"] and d["fit_config"]["train"] == printed["train"]  # every value, not the overrides
    shown = invoke("info", tmp_path / "m.ckpt").stdout
    assert "model.z_dim" in shown and "train.log_every" in shown

    run = ["explore", "--env", CHAIN, "--out", tmp_path / "e.h5", "--set", "explorer.horizon=2", "--seed", 3, "--steps", 20]
    printed = json.loads(invoke(*run, "--print-config", "--json").stdout)
    assert invoke(*run, "-q").exit_code == 0
    assert json.loads(invoke("info", tmp_path / "e.h5", "--json").stdout)["config"] == printed
    assert "explorer.horizon" in invoke("info", tmp_path / "e.h5").stdout
    resumed = invoke("explore", "--env", CHAIN, "--out", tmp_path / "e.h5", "--resume", "--set", "explorer.horizon=2", "--print-config", "--json")
    assert resumed.exit_code == 0  # the run's own seed; steps: the default a resume runs up to
    assert json.loads(resumed.stdout) == {"explorer": {**printed["explorer"], "steps": ExploreConfig().steps}}
    r = invoke("explore", "--env", CHAIN, "--out", tmp_path / "e.h5", "--resume", "--print-config")
    assert r.exit_code == 2 and "the file was run with horizon=2" in r.output  # as the resume itself would say

    col = ["collect", "--env", "point-mass", "--policy", "ou", "--set", "policy.std=0.3", "-n", 1, "--out", tmp_path / "c.h5"]
    printed = json.loads(invoke(*col, "--print-config", "--json").stdout)
    assert invoke(*col, "-q").exit_code == 0
    assert read_header(tmp_path / "c.h5").collection_policy_params == printed["policy"] == {"damping": 0.05, "std": 0.3}


def test_a_train_run_folder_keeps_its_resolved_config(tmp_path):
    run = ["train", "--env", "point-mass", "--out", tmp_path / "run", "--env-steps", 40, "--set", "loop.initial_steps=40",
           "--set", "loop.iterations=2", "--set", "loop.initial_model_steps=2", "--set", "loop.eval_episodes=1",
           "--set", "mbac.horizon=3", "--set", "model.z_dim=4"]
    printed = json.loads(invoke(*run, "--print-config", "--json").stdout)
    r = invoke(*run, "-q")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "run" / "loop.json").read_text())["config"] == printed
    d = json.loads(invoke("info", tmp_path / "run", "--json").stdout)
    assert d["kind"] == "train-run" and d["config"] == printed and d["env"] == "lssm/PointMass-v0"
    assert "mbac.horizon" in invoke("info", tmp_path / "run").stdout
    again = invoke("train", "--env", "point-mass", "--out", tmp_path / "run", "--print-config", "--json")  # a resumed run: its own
    assert again.exit_code == 0 and json.loads(again.stdout) == printed


def test_an_old_run_folder_with_critic_as_a_loop_setting_resumes(tmp_path):
    from lssm_cli.run.loop import describe_run

    old = LoopParams(**{"iterations": 5, "critic": "mc", "policy": {"horizon": 3}})
    assert old.policy == {"horizon": 3, "critic": "mc"} and old.mbac(None).critic == "mc"
    (tmp_path / "loop.json").write_text(json.dumps({"env": "lssm/PointMass-v0", "seed": 0, "cycle": 0,
                                                    "params": {**LoopParams().model_dump(), "critic": "mc"}}))
    assert describe_run(tmp_path)["config"]["mbac"]["critic"] == "mc"


def test_every_setting_has_a_description():
    from lssm_cli.control.pid import PIDGoalParams, PIDParams
    from lssm_cli.control.runtime import LearnedPolicyParams
    from lssm_cli.control.scripted import OUParams, RandomParams
    from lssm_cli.control.settings import SACParams
    from lssm_cli.models import MODELS, model_class
    from lssm_cli.models.settings import TrainParams

    models = [FitConfig, TrainParams, MBACFit, MBACParams, SACParams, LoopParams, ExploreConfig, OUParams, RandomParams,
              PIDParams, PIDGoalParams, LearnedPolicyParams, *(model_class(k).Params for k in MODELS)]
    missing = [f"{m.__name__}.{name}" for m in models for name, f in m.model_fields.items() if not (f.description or "").strip()]
    assert missing == []
