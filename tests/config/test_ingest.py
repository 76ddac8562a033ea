"""The import mapping of `lssm import`: where it is read from, and the example in
docs/real-robot.md."""

import re
from pathlib import Path

import pytest
import yaml

from lssm_cli.config import builtin_robot_config, load_robot_config
from lssm_cli.config.ingest import ImportMapping, load_import_mapping
from lssm_cli.errors import ConfigError

DOC = Path(__file__).resolve().parents[2] / "docs" / "real-robot.md"


def test_the_example_mapping_of_the_guide_validates():
    block = re.search(r"```yaml\n(.*?)```", DOC.read_text(), re.S).group(1)
    mapping = ImportMapping.model_validate(yaml.safe_load(block)["import"])
    assert mapping.actions.ticks == 8 and mapping.streams["compass"].unit == "deg"
    assert set(mapping.streams) == {s.name for s in builtin_robot_config("drone-sim").streams}  # the streams of drone-sim


def test_the_mapping_comes_from_the_robot_config_or_a_file_of_its_own(tmp_path):
    robot = builtin_robot_config("point-mass")
    section = {"streams": {s.name: {"fields": [s.name]} for s in robot.streams}, "actions": {"fields": ["v"]}}
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(yaml.safe_dump({**robot.model_dump(mode="json"), "import": section}))
    assert load_robot_config(cfg) == robot
    assert load_import_mapping(cfg).actions.fields == ["v"]
    own = tmp_path / "map.yaml"
    own.write_text(yaml.safe_dump({**section, "steps": "actions"}))
    assert load_import_mapping(cfg, own).steps == "actions"
    own.write_text(yaml.safe_dump({"import": {**section, "steps": "actions"}}))
    assert load_import_mapping(cfg, own).steps == "actions"
    bare = tmp_path / "bare.yaml"
    bare.write_text(yaml.safe_dump(robot.model_dump(mode="json")))
    with pytest.raises(ConfigError, match="no 'import' section; add one or pass --mapping"):
        load_import_mapping(bare)
    cfg.write_text(yaml.safe_dump({**robot.model_dump(mode="json"), "import": {**section, "steps": "every"}}))
    with pytest.raises(ConfigError, match=r"robot.yaml: import.steps: Input should be 'grid' or 'actions'"):
        load_import_mapping(cfg)
