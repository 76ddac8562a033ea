"""End-to-end tests of `lssm import`: a robot config with an `import` section, a bag in, a
dataset that `lssm info` and `lssm fit-model` read (slow); output modes; one-line errors for bad
logs and a missing extra."""

import json
import sys

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.config import load_robot_config
from lssm_cli.control.runtime import make_collection_policy
from lssm_cli.data import load_episodes, read_header
from lssm_cli.data.ingest.writers import write_bag, write_lerobot
from lssm_cli.envs import default_robot_config, make_env
from lssm_cli.run.collect import episode_seeds, run_episode

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def recorded():
    robot = default_robot_config("panda-sim")
    env = make_env("panda-sim", episode_steps=6)
    pol = make_collection_policy("random", robot)
    eps = [run_episode(env, pol, *episode_seeds(3, i)) for i in range(2)]
    env.close()
    return robot, eps


def _config_with_mapping(tmp_path, robot, mapping):
    cfg = tmp_path / "robot.yaml"
    data = robot.model_dump(mode="json")
    data["import"] = mapping.model_dump(mode="json", exclude_defaults=True)
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    return cfg


def test_import_a_bag_then_append_and_overwrite(tmp_path, recorded):
    robot, eps = recorded
    mapping = write_bag(eps, robot, tmp_path / "bag", storage="mcap")
    cfg = _config_with_mapping(tmp_path, robot, mapping)
    assert load_robot_config(cfg) == robot  # the import section is not part of the robot
    out = tmp_path / "d.h5"
    r = invoke("import", tmp_path / "bag", "--config", cfg, "--out", out, "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["episodes"] == 2 and s["steps"] == 12 and s["dropped_samples"] == 0 and s["env_id"] == "robot/panda-sim"
    got = load_episodes(out)
    for a, b in zip(eps, got, strict=True):
        np.testing.assert_array_equal(b.actions, a.actions)
        np.testing.assert_array_equal(b.observations["joint_angles"], a.observations["joint_angles"])
        assert b.step_times is not None and "ee_position" in b.measurements
    h = read_header(out)
    assert h.collection_policy == "import" and h.collection_policy_params["format"] == "auto"
    assert h.collection_policy_params["mapping"] == mapping.model_dump(mode="json")  # how it was read, kept

    again = invoke("import", tmp_path / "bag", "--config", cfg, "--out", out)
    assert again.exit_code == 2 and "pass --append or --overwrite" in again.output
    assert invoke("import", tmp_path / "bag", "-c", cfg, "-o", out, "--append").exit_code == 0
    assert read_header(out).total_episodes == 4
    assert invoke("import", tmp_path / "bag", "-c", cfg, "-o", out, "--overwrite", "--format", "rosbag2").exit_code == 0
    assert read_header(out).total_episodes == 2


@pytest.mark.slow
def test_info_and_fit_model_read_an_imported_dataset(tmp_path, recorded):
    robot, eps = recorded
    cfg = _config_with_mapping(tmp_path, robot, write_bag(eps, robot, tmp_path / "bag.bag", storage="ros1"))
    assert invoke("import", tmp_path / "bag.bag", "-c", cfg, "-o", tmp_path / "d.h5", "--json").exit_code == 0
    info = invoke("info", tmp_path / "d.h5", "--json")
    assert info.exit_code == 0 and json.loads(info.stdout)["episodes"] == 2, info.output
    fit = invoke("fit-model", tmp_path / "d.h5", "--out", tmp_path / "m.ckpt", "--steps", 1, "--set", "train.batch_size=2", "-q")
    assert fit.exit_code == 0, fit.output


def test_a_mapping_file_beside_the_config_and_a_lerobot_dataset(tmp_path, recorded):
    robot, eps = recorded
    mapping = write_lerobot(eps, robot, tmp_path / "lerobot")
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(yaml.safe_dump(robot.model_dump(mode="json")))
    no_section = invoke("import", tmp_path / "lerobot", "-c", cfg, "-o", tmp_path / "d.h5")
    assert no_section.exit_code == 2 and "no 'import' section; add one or pass --mapping" in no_section.output
    m = tmp_path / "import.yaml"
    m.write_text(yaml.safe_dump(mapping.model_copy(update={"env_id": "lssm/PandaReach-v0"}).model_dump(mode="json")))
    r = invoke("import", tmp_path / "lerobot", "-c", cfg, "-m", m, "-o", tmp_path / "d.h5")
    assert r.exit_code == 0, r.output
    assert "imported 2 episodes (12 steps)" in r.output and read_header(tmp_path / "d.h5").env_id == "lssm/PandaReach-v0"
    typo = tmp_path / "typo.yaml"
    typo.write_text("streams: {}\nactions: {fields: [action]}\nepisodes: {by: gap}\n")
    bad = invoke("import", tmp_path / "lerobot", "-c", cfg, "-m", typo, "-o", tmp_path / "e.h5")
    assert bad.exit_code == 2 and bad.output.strip() == f"error: {typo}: episodes: episodes by gap needs 'gap'"


def test_bad_samples_stop_the_import_in_one_line_or_are_dropped(tmp_path, recorded):
    robot, (ep, _) = recorded
    obs = {**ep.observations, "ee_position": ep.observations["ee_position"].copy()}
    obs["ee_position"][2, 1] = np.inf
    import dataclasses

    mapping = write_bag([dataclasses.replace(ep, observations=obs)], robot, tmp_path / "bag")
    cfg = _config_with_mapping(tmp_path, robot, mapping)
    out = tmp_path / "d.h5"
    r = invoke("import", tmp_path / "bag", "-c", cfg, "-o", out)
    assert r.exit_code == 1
    assert r.output.strip() == (f"error: {tmp_path / 'bag'}: topic /lssm/ee_position, field data[1]: inf at "
                                f"{2 * robot.control_period:.6f} s")
    assert not out.exists()  # nothing written
    (tmp_path / "good").mkdir()
    good = _config_with_mapping(tmp_path / "good", robot, write_bag([ep], robot, tmp_path / "good.bag", storage="ros1"))
    assert invoke("import", tmp_path / "good.bag", "-c", good, "-o", out).exit_code == 0
    assert invoke("import", tmp_path / "bag", "-c", cfg, "-o", out, "--append").exit_code == 1
    assert read_header(out).total_episodes == 1  # a failed append leaves the dataset as it was
    out.unlink()
    r = invoke("import", tmp_path / "bag", "-c", cfg, "-o", out, "--on-bad-sample", "drop", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["dropped_samples"] == 1
    assert "warning: dropped 1 sample and 0 episodes (1 NaN or infinite)" in r.stderr
    assert load_episodes(out)[0].num_steps == ep.num_steps


@pytest.mark.parametrize("module, writer", [("rosbags.highlevel", "bag"), ("pyarrow.parquet", "lerobot")])
def test_a_missing_extra_is_named_in_one_line(tmp_path, recorded, monkeypatch, module, writer):
    robot, eps = recorded
    if writer == "bag":
        mapping = write_bag(eps, robot, tmp_path / "log")
    else:
        mapping = write_lerobot(eps, robot, tmp_path / "log")
    cfg = _config_with_mapping(tmp_path, robot, mapping)
    monkeypatch.setitem(sys.modules, module, None)
    r = invoke("import", tmp_path / "log", "-c", cfg, "-o", tmp_path / "d.h5")
    assert r.exit_code == 1
    assert r.output.strip().endswith("needs the 'import' extra: pip install 'lssm[import]'")
    assert r.output.count("\n") == 1


def test_set_overrides_the_mapping_and_print_config_shows_it(tmp_path, recorded):
    robot, eps = recorded
    cfg = _config_with_mapping(tmp_path, robot, write_bag(eps, robot, tmp_path / "bag"))
    gap = ["--set", "import.episodes.by=gap", "--set", "import.episodes.gap=0.5"]
    shown = invoke("import", tmp_path / "bag", "-c", cfg, "-o", tmp_path / "d.h5", *gap, "--print-config", "--json")
    assert shown.exit_code == 0, shown.output
    assert json.loads(shown.stdout)["import"]["episodes"] == {"by": "gap", "topic": "/lssm/episode", "gap": 0.5, "length": None}
    assert not (tmp_path / "d.h5").exists()
    whole = invoke("import", tmp_path / "bag", "-c", cfg, "-o", tmp_path / "d.h5", "--set", "import.episodes.by=none")
    # one episode over the whole log: the commands pause between the two episodes
    assert whole.exit_code == 1 and "topic /lssm/action, field data: nothing for 1.100 s after 0.500000 s" in whole.output
    assert invoke("import", tmp_path / "bag", "-c", cfg, "-o", tmp_path / "d.h5", *gap).exit_code == 0
    assert read_header(tmp_path / "d.h5").total_episodes == 2
    bad = invoke("import", tmp_path / "bag", "-c", cfg, "-o", tmp_path / "e.h5", "--set", "import.episodes.by=length")
    assert bad.exit_code == 2 and bad.output.strip() == "error: --set import: episodes: episodes by length needs 'length'"
