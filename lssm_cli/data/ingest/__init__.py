"""``lssm import``: robot logs (rosbag2, ROS 1 bags, LeRobot v3, CSV) to lssm episodes
(``import_log``), and episodes out to those formats with the mapping that reads them back
(``writers``), for round trips and for users who want their data there."""

from __future__ import annotations

from pathlib import Path

from lssm_cli.config.ingest import ImportMapping
from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.ingest.episodes import ImportResult, Problems, log_episodes
from lssm_cli.data.ingest.sources import FORMATS, BagLog, detect_format, open_log
from lssm_cli.errors import DatasetError

__all__ = ["FORMATS", "ImportResult", "Problems", "detect_format", "import_log", "log_episodes", "open_log"]


def import_log(source: str | Path, robot: RobotConfig, mapping: ImportMapping, fmt: str = "auto",
               drop: bool = False) -> ImportResult:
    """Every episode of the log at ``source`` read by ``mapping`` for ``robot``, in memory
    (nothing is written); ``drop`` leaves bad samples and episodes out, counted in
    ``result.problems``, where they would otherwise raise a one-line ``DatasetError``."""
    source = Path(source)
    mapping.check_against(robot)
    fmt = detect_format(source) if fmt == "auto" else fmt
    log = open_log(source, fmt, mapping.time_column, mapping.time_unit)
    problems = Problems(drop=drop)
    try:
        episodes = log_episodes(log, robot, mapping, problems)
    finally:
        if isinstance(log, BagLog):
            log.close()
    if not episodes:
        after = " after dropping bad samples" if problems.dropped_samples or problems.dropped_episodes else ""
        raise DatasetError(f"{source}: no episode with a complete step{after}")
    return ImportResult(episodes, problems)
