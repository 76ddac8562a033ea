"""``lssm import``: a robot log (rosbag2, ROS 1 bag, LeRobot v3, CSV) into a dataset."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from lssm_cli.cli.common import BadSample, handle_errors, print_config, print_config_option, print_json, set_option, stderr, warn
from lssm_cli.config import load_robot_config, tree
from lssm_cli.config.ingest import ImportMapping, load_import_mapping, with_overrides
from lssm_cli.data.ingest import import_log as read_log
from lssm_cli.data.store import DatasetWriter
from lssm_cli.errors import UsageError
from lssm_cli.outputs import check_output


class LogFormat(str, Enum):
    auto = "auto"
    rosbag2 = "rosbag2"
    rosbag1 = "rosbag1"
    lerobot = "lerobot"
    csv = "csv"


@handle_errors
def import_log(
    source: Path = typer.Argument(..., help="The log: a rosbag2 directory (sqlite3 or MCAP), a ROS 1 bag (.bag), a LeRobot v3 directory, a CSV file or a directory of CSV files."),
    config: Path = typer.Option(..., "--config", "-c", help="Robot config file; its 'import' section maps the log (docs/real-robot.md)."),
    out: Path = typer.Option(..., "--out", "-o", help="Dataset file to write (HDF5)."),
    mapping: Optional[Path] = typer.Option(None, "--mapping", "-m", help="Import mapping file, in place of the robot config's 'import' section."),
    fmt: LogFormat = typer.Option(LogFormat.auto, "--format", case_sensitive=False, help="Log format; auto tells it from the name and contents."),
    append: bool = typer.Option(False, "--append", help="Add the log's episodes to an existing dataset (robot config and env must match)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset."),
    on_bad_sample: BadSample = typer.Option(
        BadSample.error, "--on-bad-sample", case_sensitive=False,
        help="Samples with NaN, a wrong number of values or a time going back, and episodes with a gap: error "
             "(stop, one line naming topic, field and time; nothing written) or drop (leave them out, counted on stderr and in --json).",
    ),
    set_: Optional[list[str]] = set_option("import.episodes.by=gap, import.episodes.gap=0.5, import.actions.ticks=8"),
    print_config_: bool = print_config_option(),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
) -> None:
    """Import a robot log into a crash-safe HDF5 dataset: streams at their native rates in
    measurements/, per-step stacks by the multi-rate slot rule, commands held to the control period.
    The whole log is read and checked before the first episode is written."""
    sets = tree.parse(set_ or [], {"import": ImportMapping}).get("import", {})
    spec = with_overrides(load_import_mapping(config, mapping), sets)
    if print_config_:
        print_config({"import": spec.model_dump(mode="json")}, json_out)
        return
    if append and overwrite:
        raise UsageError("--append and --overwrite exclude each other")
    mode = "append" if append else "overwrite" if overwrite else "create"
    check_output(out, [source, config, mapping], "update" if append else mode, what="dataset", hint="pass --append or --overwrite")
    robot = load_robot_config(config)
    result = read_log(source, robot, spec, fmt=fmt.value, drop=on_bad_sample is BadSample.drop)
    env_id = spec.env_id or f"robot/{robot.name}"
    params = {"source": str(source), "format": fmt.value, "on_bad_sample": on_bad_sample.value,
              "mapping": spec.model_dump(mode="json")}
    with DatasetWriter(out, robot_config=robot, env_id=env_id, policy="import", policy_params=params, mode=mode) as writer:
        for ep in result.episodes:
            writer.add(ep)
        total = writer.num_episodes
    p = result.problems
    steps = sum(ep.num_steps for ep in result.episodes)
    if p.dropped_samples or p.dropped_episodes:
        why = ", ".join(f"{n} {k}" for k, n in (p.samples + p.episodes).most_common())
        warn(f"dropped {p.dropped_samples} sample{'s' if p.dropped_samples != 1 else ''} and "
             f"{p.dropped_episodes} episode{'s' if p.dropped_episodes != 1 else ''} ({why})")
    if json_out:
        print_json({"out": str(out), "source": str(source), "env_id": env_id, "episodes": len(result.episodes),
                    "steps": steps, "total_episodes": total, "dropped_samples": p.dropped_samples,
                    "dropped_episodes": p.dropped_episodes, "dropped": dict(p.samples + p.episodes)})
    else:
        stderr.print(f"imported {len(result.episodes)} episodes ({steps} steps) from {source} to {out}; it holds {total} episodes")
