"""Episodes out as robot logs (rosbag2, ROS 1 bag, LeRobot v3, CSV), with the import
mapping that reads them back: for round-trip tests, and a template for real logs.

Episodes follow one another on one clock, a second apart. Bags and CSV keep each stream at
its native rate where the episode has ``measurements`` (else one message per step, stacks
flattened, ``stacked: true``); commands at their ticks; a step's reward and flags at its
observation time; a marker at each episode's start. LeRobot frames are steps: T+1 frames per
episode, the last repeating the last action (its ``next.*`` values unused), float32 as
LeRobot stores them.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from lssm_cli import extras
from lssm_cli.config.ingest import ActionSource, EpisodeCut, FieldSource, FlagSource, ImportMapping
from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.store import Episode
from lssm_cli.errors import UsageError

EPISODE_GAP = 1.0
"""Seconds between two episodes of a written log."""

ORIGIN_NS = 1_700_000_000 * 10**9
"""Bag time of a written log's first message."""


def _step_times(ep: Episode, dt: float) -> np.ndarray:
    return np.asarray(ep.step_times, dtype=np.float64) if ep.step_times is not None else np.arange(ep.num_steps + 1) * dt


def _native(episodes: Sequence[Episode], name: str) -> bool:
    return all(name in ep.measurements and ep.step_times is not None for ep in episodes)


def _events(episodes: Sequence[Episode], robot: RobotConfig, ticks: int):
    """Per topic name, (times, values (N, k)) on one clock; the streams' stacked flags."""
    dt = robot.control_period
    out: dict[str, list] = {}
    stacked = {s.name: not _native(episodes, s.name) and robot.per_step(s) > 1 for s in robot.streams}
    base = 0.0
    for i, ep in enumerate(episodes):
        st = _step_times(ep, dt)

        def add(key, times, values):
            out.setdefault(key, []).append((base + np.asarray(times, dtype=np.float64), np.asarray(values, dtype=np.float64).reshape(len(times), -1)))

        for s in robot.streams:
            if _native(episodes, s.name):
                add(s.name, *ep.measurements[s.name])
            else:
                add(s.name, st, ep.observations[s.name])
        tick = dt / ticks
        add("action", (st[:-1, None] + np.arange(ticks) * tick).ravel(), np.asarray(ep.actions).reshape(-1, robot.action_dim // ticks))
        add("reward", st[:-1], ep.rewards)
        add("terminated", st[:-1], ep.terminations)
        add("truncated", st[:-1], ep.truncations)
        add("episode", st[:1], [i])
        base += float(st[-1]) + EPISODE_GAP
    events = {k: (np.concatenate([t for t, _ in v]), np.concatenate([x for _, x in v])) for k, v in out.items()}
    return events, stacked


def _mapping(robot: RobotConfig, env_id: str, stacked: dict[str, bool], ticks: int, topic, field: str,
             cut: EpisodeCut, steps: str = "grid", time_column: str = "time") -> ImportMapping:
    return ImportMapping(
        env_id=env_id,
        streams={s.name: FieldSource(topic=topic(s.name), fields=[field(s.name)], stacked=stacked[s.name]) for s in robot.streams},
        actions=ActionSource(topic=topic("action"), fields=[field("action")], ticks=ticks),
        rewards=FlagSource(topic=topic("reward"), field=field("reward")),
        terminations=FlagSource(topic=topic("terminated"), field=field("terminated")),
        truncations=FlagSource(topic=topic("truncated"), field=field("truncated")),
        episodes=cut, steps=steps, time_column=time_column,
    )


def write_bag(episodes: Sequence[Episode], robot: RobotConfig, path: str | Path, *, env_id: str = "",
              storage: Literal["sqlite3", "mcap", "ros1"] = "sqlite3", ticks: int = 1) -> ImportMapping:
    """A rosbag2 directory (``storage`` sqlite3 or mcap) or a ROS 1 bag file (``ros1``):
    a topic ``/lssm/<stream>`` of std_msgs Float64MultiArray per stream, ``/lssm/action``
    (``ticks`` commands per step), ``/lssm/reward`` (Float64), ``/lssm/terminated`` and
    ``/lssm/truncated`` (Bool), ``/lssm/episode`` (UInt32 at each start)."""
    extras.rosbags("writing bags")
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    events, stacked = _events(episodes, robot, ticks)
    ros1 = storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    array, layout = ts.types["std_msgs/msg/Float64MultiArray"], ts.types["std_msgs/msg/MultiArrayLayout"]
    kinds = {"reward": "std_msgs/msg/Float64", "terminated": "std_msgs/msg/Bool", "truncated": "std_msgs/msg/Bool",
             "episode": "std_msgs/msg/UInt32"}

    def message(kind: str, v: np.ndarray):
        if kind == "std_msgs/msg/Float64MultiArray":
            return array(layout=layout(dim=[], data_offset=0), data=np.asarray(v, dtype=np.float64))
        value = {"std_msgs/msg/Float64": float, "std_msgs/msg/Bool": bool, "std_msgs/msg/UInt32": int}[kind](v[0])
        return ts.types[kind](data=value)

    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
    with writer:
        queue = []
        for key, (times, values) in events.items():
            kind = kinds.get(key, "std_msgs/msg/Float64MultiArray")
            conn = writer.add_connection(f"/lssm/{key}", kind, typestore=ts)
            for t, v in zip(times, values):
                queue.append((ORIGIN_NS + int(round(t * 1e9)), len(queue), conn, serialize(message(kind, v), kind)))
        for t, _, conn, raw in sorted(queue, key=lambda q: (q[0], q[1])):
            writer.write(conn, t, raw)
    return _mapping(robot, env_id, stacked, ticks, lambda k: f"/lssm/{k}", lambda k: "data",
                    EpisodeCut(by="marker", topic="/lssm/episode"))


def _number(x: float) -> str:
    return format(float(x), ".17g")


def write_csv(episodes: Sequence[Episode], robot: RobotConfig, path: str | Path, *, env_id: str = "",
              wide: bool = True, ticks: int = 1) -> ImportMapping:
    """One wide CSV file (``wide``: a row per message, columns ``time``, ``episode`` and
    ``<name>[j]``, cells of other topics empty) or a directory of CSV files, one per topic
    (``<name>.csv`` with ``time`` and ``<name>[j]``; ``episode.csv`` marks the starts)."""
    path = Path(path)
    events, stacked = _events(episodes, robot, ticks)
    widths = {k: v.shape[1] for k, (_, v) in events.items()}
    if wide:
        columns = ["time", "episode"] + [f"{k}[{j}]" if widths[k] > 1 or k not in ("reward", "terminated", "truncated") else k
                                         for k in events if k != "episode" for j in range(widths[k])]
        starts = events["episode"][0]
        rows = []
        for k, (times, values) in events.items():
            if k == "episode":
                continue
            col = columns.index(f"{k}[0]" if f"{k}[0]" in columns else k)
            for t, v in zip(times, values):
                row = [""] * len(columns)
                row[0] = _number(t)
                row[1] = str(int(np.searchsorted(starts, t + 1e-9, side="right") - 1))
                row[col:col + len(v)] = [_number(x) for x in v]
                rows.append((t, row))
        rows.sort(key=lambda r: r[0])
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(columns)
            w.writerows(r for _, r in rows)
        return _mapping(robot, env_id, stacked, ticks, lambda k: "", lambda k: k, EpisodeCut(by="column", topic="episode"))
    path.mkdir(parents=True, exist_ok=True)
    for k, (times, values) in events.items():
        names = [k] if widths[k] == 1 and k in ("reward", "terminated", "truncated", "episode") else [f"{k}[{j}]" for j in range(widths[k])]
        with open(path / f"{k}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["time", *names])
            w.writerows([_number(t), *(_number(x) for x in v)] for t, v in zip(times, values))
    return _mapping(robot, env_id, stacked, ticks, lambda k: k, lambda k: k, EpisodeCut(by="marker", topic="episode"))


def write_lerobot(episodes: Sequence[Episode], robot: RobotConfig, path: str | Path, *, env_id: str = "",
                  episodes_per_file: int = 1000) -> ImportMapping:
    """A LeRobot v3 layout: ``meta/info.json`` and ``data/chunk-000/file-NNN.parquet``
    (``episodes_per_file`` episodes each), a frame per observation."""
    extras.parquet("writing LeRobot datasets")
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    if path.exists() and any(path.iterdir()):
        raise UsageError(f"{path}: not empty")
    dt = robot.control_period
    frames: list[dict] = []
    index = 0
    files = []
    for i, ep in enumerate(episodes):
        st = _step_times(ep, dt)
        t = ep.num_steps
        last = lambda a, k: a[min(k, t - 1)]  # noqa: E731  (the last frame repeats the last step)
        for k in range(t + 1):
            row = {f"observation.{s.name}": np.asarray(ep.observations[s.name][k], dtype=np.float32).ravel().tolist()
                   for s in robot.streams}
            row.update({
                "action": np.asarray(last(ep.actions, k), dtype=np.float32).tolist(),
                "next.reward": float(last(ep.rewards, k)) if k < t else 0.0,
                "next.terminated": bool(ep.terminations[k]) if k < t else False,
                "next.truncated": bool(ep.truncations[k]) if k < t else False,
                "timestamp": float(st[k] - st[0]),
                "frame_index": k, "episode_index": i, "index": index, "task_index": 0,
            })
            row["next.done"] = row["next.terminated"] or row["next.truncated"]
            frames.append(row)
            index += 1
        if (i + 1) % episodes_per_file == 0 or i + 1 == len(episodes):
            files.append(frames)
            frames = []
    features = {f"observation.{s.name}": {"dtype": "float32", "shape": list(robot.obs_shape(s)), "names": None} for s in robot.streams}
    features.update({
        "action": {"dtype": "float32", "shape": [robot.action_dim], "names": [a.name for a in robot.actions]},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        **{k: {"dtype": "bool", "shape": [1], "names": None} for k in ("next.terminated", "next.truncated", "next.done")},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        **{k: {"dtype": "int64", "shape": [1], "names": None} for k in ("frame_index", "episode_index", "index", "task_index")},
    })
    schema = pa.schema([(k, pa.list_(pa.float32())) if k.startswith("observation.") or k == "action"
                        else (k, pa.float32() if v["dtype"] == "float32" else pa.bool_() if v["dtype"] == "bool" else pa.int64())
                        for k, v in features.items()])
    (path / "data" / "chunk-000").mkdir(parents=True)
    (path / "meta").mkdir()
    for j, rows in enumerate(files):
        table = pa.Table.from_pylist(rows, schema=schema)
        pq.write_table(table, path / "data" / "chunk-000" / f"file-{j:03d}.parquet")
    fps = 1.0 / dt
    info = {
        "codebase_version": "v3.0", "robot_type": robot.name, "total_episodes": len(episodes), "total_frames": index,
        "total_tasks": 1, "chunks_size": 1000, "fps": round(fps) if abs(fps - round(fps)) < 1e-9 else fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "features": features,
    }
    (path / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    return _mapping(robot, env_id, {s.name: robot.per_step(s) > 1 for s in robot.streams}, 1, lambda k: "",
                    lambda k: {"reward": "next.reward", "terminated": "next.terminated", "truncated": "next.truncated",
                               "action": "action"}.get(k, f"observation.{k}"),
                    EpisodeCut(by="column", topic="episode_index"), steps="actions", time_column="timestamp")
