"""Configuration: robot configs (pydantic), file loading, stream transforms, rotations and
normalisation."""

from pathlib import Path

from lssm_cli.config.loader import load_model, read_mapping
from lssm_cli.config.normalise import Normaliser
from lssm_cli.config.robot import ActionDim, RobotConfig, SensorStream

BUILTIN_ROBOTS = Path(__file__).parent / "robots"


def load_robot_config(path: str | Path) -> RobotConfig:
    """Read and validate a robot config file (YAML, TOML or JSON); its ``import`` section
    (the log mapping of ``lssm import``, ``config/ingest.py``) is not part of the robot."""
    return load_model(RobotConfig, path, ignore=("import",))


def builtin_robot_config(name: str) -> RobotConfig:
    """The robot config shipped with the package for a built-in env (e.g. 'panda-sim')."""
    return load_robot_config(BUILTIN_ROBOTS / f"{name}.yaml")


__all__ = [
    "ActionDim",
    "RobotConfig",
    "SensorStream",
    "Normaliser",
    "load_robot_config",
    "builtin_robot_config",
    "load_model",
    "read_mapping",
]
