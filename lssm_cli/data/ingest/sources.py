"""Robot logs as topics of timed messages: rosbag2 (sqlite3, MCAP) and ROS 1 bags through
``rosbags``, LeRobot v3 datasets through ``pyarrow``, CSV through the standard library.

A ``Log`` answers ``read(topic, fields, stamp)``: the topic's arrival times in seconds (bags:
since the bag's first message; tables: as the time column says) and, per field, one 1-D
array of numbers per message. Tables (CSV, LeRobot) are topics too: a CSV file per topic in
a directory, or one wide file (topic ''), a row holding a topic's message where its cells
are not empty.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

import numpy as np

from lssm_cli import extras
from lssm_cli.errors import ConfigError, DatasetError, UsageError

FORMATS = ("rosbag2", "rosbag1", "lerobot", "csv")

_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_.\-/ ]*?)((?:\[\d*(?::\d*)?\])*)$")
_INDEX = re.compile(r"\[(\d*)(?::(\d*))?\]")


def detect_format(source: Path) -> str:
    """The format of ``source`` from its name and contents (see ``FORMATS``)."""
    if not source.exists():
        raise UsageError(f"{source}: no such file or directory")
    if source.is_dir():
        if (source / "metadata.yaml").is_file():
            return "rosbag2"
        if (source / "meta" / "info.json").is_file():
            return "lerobot"
        if any(source.glob("*.csv")):
            return "csv"
        raise UsageError(f"{source}: not a rosbag2 (metadata.yaml), LeRobot (meta/info.json) or CSV directory; give --format")
    suffix = source.suffix.lower()
    fmt = {".db3": "rosbag2", ".mcap": "rosbag2", ".bag": "rosbag1", ".csv": "csv"}.get(suffix)
    if fmt is None:
        raise UsageError(f"{source}: cannot tell the log format from '{suffix}'; give --format")
    return fmt


def _indices(suffix: str) -> list[tuple[int, Optional[int], bool]]:
    return [(int(a or 0), int(b) if b else None, ":" in m.group(0)) for m in _INDEX.finditer(suffix) for a, b in [m.groups()]]


def _apply(v: np.ndarray, idx: list[tuple[int, Optional[int], bool]]) -> np.ndarray:
    for a, b, is_slice in idx:
        v = v[a:b] if is_slice else v[a:a + 1]
    return v


def _numbers(obj, path: str) -> np.ndarray:
    """All numbers of a message field, in declaration order (a nested message's fields
    recursively, its header left out)."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise ValueError(f"'{path}' holds {obj.dtype} values, not numbers")
        return obj.astype(np.float64).ravel()
    if isinstance(obj, (bool, int, float, np.number, np.bool_)):
        return np.array([float(obj)])
    if isinstance(obj, (list, tuple)):
        parts = [_numbers(o, path) for o in obj]
        return np.concatenate(parts) if parts else np.zeros(0)
    if dataclasses.is_dataclass(obj):
        parts = [_numbers(getattr(obj, f.name), f"{path}.{f.name}") for f in dataclasses.fields(obj)
                 if f.name not in ("header", "__msgtype__")]
        return np.concatenate(parts) if parts else np.zeros(0)
    raise ValueError(f"'{path}' is a {type(obj).__name__}, not numbers")


class Log:
    """A robot log: ``read`` topics by field; ``name`` for messages."""

    name: str

    def topics(self) -> list[str]:
        raise NotImplementedError

    def read(self, topic: str, fields: Sequence[str], stamp: str = "log") -> tuple[np.ndarray, list[list[np.ndarray]]]:
        """(N,) arrival times in seconds and, per field, N 1-D arrays of numbers."""
        raise NotImplementedError

    def label(self, topic: str) -> str:
        """How messages name ``topic``."""
        return f"topic {topic}"

    def _no_topic(self, topic: str) -> DatasetError:
        have = ", ".join(repr(t) for t in self.topics()) or "none"
        what = "topic" if isinstance(self, BagLog) else "table"
        return DatasetError(f"{self.name}: no {what} {topic!r} (it has {have})")


class BagLog(Log):
    """A rosbag2 directory or file, or a ROS 1 bag, read through ``rosbags``' AnyReader."""

    def __init__(self, path: Path):
        extras.rosbags("lssm import of a bag")
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.name = str(path)
        self._reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        try:
            self._reader.open()
        except Exception as e:  # noqa: BLE001  (rosbags raises its own classes per format)
            raise DatasetError(f"{path}: cannot read the bag: {e}") from None
        self._origin = int(self._reader.start_time)
        self._cache: dict[str, tuple[list[int], list]] = {}

    def close(self) -> None:
        self._reader.close()

    def topics(self) -> list[str]:
        return sorted(self._reader.topics)

    def _messages(self, topic: str):
        if topic not in self._cache:
            conns = [c for c in self._reader.connections if c.topic == topic]
            if not conns:
                raise self._no_topic(topic)
            times, msgs = [], []
            for conn, t, raw in self._reader.messages(connections=conns):
                times.append(t)
                msgs.append(self._reader.deserialize(raw, conn.msgtype))
            self._cache[topic] = (times, msgs)
        return self._cache[topic]

    def read(self, topic, fields, stamp="log"):
        times, msgs = self._messages(topic)
        if stamp == "header":
            try:
                ns = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs]
            except AttributeError:
                raise DatasetError(f"{self.name}: topic {topic}: {msgs[0].__msgtype__} has no header.stamp") from None
        else:
            ns = times
        t = (np.asarray(ns, dtype=np.int64) - self._origin) / 1e9
        return t, [self._field(topic, msgs, ns, f) for f in fields]

    def _field(self, topic, msgs, ns, path: str) -> list[np.ndarray]:
        parts = []
        for name in path.split("."):
            m = _PART.match(name)
            if not m:
                raise UsageError(f"topic {topic}: cannot read field path {path!r}")
            parts.append((m.group(1), _indices(m.group(2))))
        out = []
        for msg in msgs:
            obj = msg
            try:
                for name, idx in parts:
                    obj = getattr(obj, name)
                    if idx:
                        obj = _apply(np.asarray(obj), idx)
                out.append(_numbers(obj, path))
            except AttributeError:
                names = [f.name for f in dataclasses.fields(obj) if f.name != "__msgtype__"] if dataclasses.is_dataclass(obj) else []
                raise DatasetError(f"{self.name}: topic {topic}: {msg.__msgtype__} has no field {path!r} "
                                   f"(at {name!r}; there: {', '.join(names) or 'no fields'})") from None
            except ValueError as e:
                raise DatasetError(f"{self.name}: topic {topic}: field {e}") from None
        return out


@dataclasses.dataclass
class Table:
    """Columns of equal length: name -> (N,) floats or (N,) objects (lists per row)."""

    columns: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def rows(self, mask: np.ndarray) -> "Table":
        return Table({k: v[mask] for k, v in self.columns.items()})


class TableLog(Log):
    """Tables (CSV files, LeRobot parquet) as topics: topic name -> Table."""

    def __init__(self, name: str, tables: dict[str, Table], time_column: str, time_scale: float):
        self.name = name
        self.tables = tables
        self.time_column = time_column
        self.time_scale = time_scale

    def topics(self) -> list[str]:
        return sorted(self.tables)

    def label(self, topic: str) -> str:
        return f"table {topic!r}" if topic else ""

    def _table(self, topic: str) -> Table:
        if topic not in self.tables:
            raise self._no_topic(topic)
        return self.tables[topic]

    def _column(self, topic: str, table: Table, path: str) -> np.ndarray:
        """(N, k) values of field ``path``, NaN where a cell is empty; object columns are
        returned as lists."""
        cols = table.columns
        if path in cols:
            return cols[path]
        m = _PART.match(path)
        base, idx = (m.group(1), _indices(m.group(2))) if m else (path, [])
        if base in cols:
            col = cols[base]
            return col if not idx else np.array([_apply(np.asarray(v, dtype=np.float64).ravel(), idx) for v in col], dtype=object)
        parts = []
        while f"{base}[{len(parts)}]" in cols:
            parts.append(cols[f"{base}[{len(parts)}]"])
        if not parts:
            have = ", ".join(c for c in cols if c != self.time_column)
            where = f"{self.name}" + (f": table {topic!r}" if topic else "")
            raise DatasetError(f"{where}: no column {path!r} (it has {have})")
        stacked = np.stack(parts, axis=1)
        return stacked if not idx else np.stack([_apply(r, idx) for r in stacked])

    def read(self, topic, fields, stamp="log"):
        if stamp != "log":
            raise ConfigError(f"{self.name}: stamp: {stamp} is for bags; a table's time is its time column")
        table = self._table(topic)
        if self.time_column not in table.columns:
            raise DatasetError(f"{self.name}: no time column {self.time_column!r}" + (f" in table {topic!r}" if topic else ""))
        values = [self._column(topic, table, f) for f in fields]
        present = np.ones(len(table), bool)
        if fields:  # a row holds the topic's message where any of its cells is filled
            present = np.zeros(len(table), bool)
            for v in values:
                if v.dtype != object:
                    present |= ~np.isnan(v.reshape(len(v), -1)).all(axis=1) if v.size else False
                else:
                    present |= np.array([x is not None for x in v], bool)
        t = np.asarray(table.columns[self.time_column], dtype=np.float64).reshape(len(table)) * self.time_scale
        rows = [[np.asarray(x, dtype=np.float64).ravel() for x in v[present]] for v in values]
        return t[present], rows

    def split(self, column: str) -> list[tuple[object, "TableLog"]]:
        """One log per value of ``column`` (in order of first appearance), every table cut."""
        values = []
        for topic, table in self.tables.items():
            if column not in table.columns:
                raise DatasetError(f"{self.name}: no episode column {column!r}" + (f" in table {topic!r}" if topic else ""))
            values.append(table.columns[column])
        every = np.concatenate(values)
        every = every[~np.isnan(every)]
        unique, first = np.unique(every, return_index=True)
        keys = unique[np.argsort(first)]
        out = []
        for k in keys:
            tables = {t: tb.rows(tb.columns[column] == k) for t, tb in self.tables.items()}
            key = int(k) if float(k).is_integer() else k
            out.append((key, TableLog(f"{self.name}: {column} {key}", tables, self.time_column, self.time_scale)))
        return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _csv_table(path: Path) -> Table:
    """The columns of a CSV file with a header row as floats, empty cells NaN."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise DatasetError(f"{path}: cannot read: {e}") from None
    if not rows:
        raise DatasetError(f"{path}: empty CSV file")
    header, body = [h.strip() for h in rows[0]], rows[1:]
    width = len(header)
    columns = zip(*(r if len(r) == width else (r + [""] * width)[:width] for r in body)) if body else [()] * width
    cols: dict[str, np.ndarray] = {}
    for name, column in zip(header, columns):
        try:
            cols[name] = np.fromiter((float(c) if c and not c.isspace() else np.nan for c in column), np.float64, len(body))
        except ValueError:
            i, cell = next((i, c) for i, c in enumerate(column) if c.strip() and not _is_number(c))
            raise DatasetError(f"{path}: row {i + 2}, column {name!r}: {cell.strip()!r} is not a number") from None
    return Table(cols)


TIME_SCALES = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


def csv_log(path: Path, time_column: str, time_unit: str) -> TableLog:
    """One wide CSV file (topic '') or a directory of CSV files (topic = file stem)."""
    if path.is_dir():
        tables = {p.stem: _csv_table(p) for p in sorted(path.glob("*.csv"))}
    else:
        tables = {"": _csv_table(path)}
    return TableLog(str(path), tables, time_column, TIME_SCALES[time_unit])


def lerobot_log(path: Path) -> TableLog:
    """A LeRobot v3 dataset (``meta/info.json``, ``data/chunk-*/file-*.parquet``) as one
    table (topic '') with its ``timestamp`` in seconds; list features stay lists per row."""
    pq = extras.parquet("lssm import of a LeRobot dataset")
    try:
        info = json.loads((path / "meta" / "info.json").read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: cannot read meta/info.json: {e}") from None
    files = sorted(path.glob("data/chunk-*/file-*.parquet"))
    if not files:
        raise DatasetError(f"{path}: no data/chunk-*/file-*.parquet files")
    version = str(info.get("codebase_version", ""))
    if version and not version.startswith("v3"):
        raise DatasetError(f"{path}: LeRobot codebase_version {version}; lssm reads v3 datasets")
    import pyarrow as pa

    try:
        table = pa.concat_tables([pq.read_table(f) for f in files])
    except Exception as e:  # noqa: BLE001  (pyarrow's errors)
        raise DatasetError(f"{path}: cannot read the parquet files: {e}") from None
    cols = {}
    for name in table.column_names:
        col = table.column(name)
        if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
            arr = np.empty(len(col), dtype=object)
            arr[:] = [None if x is None else np.asarray(x, dtype=object).astype(np.float64).ravel() for x in col.to_pylist()]
            cols[name] = arr
        elif pa.types.is_integer(col.type) or pa.types.is_floating(col.type) or pa.types.is_boolean(col.type):
            cols[name] = col.to_numpy(zero_copy_only=False).astype(np.float64)
    return TableLog(str(path), {"": Table(cols)}, "timestamp", 1.0)


def open_log(source: Path, fmt: str, time_column: str = "time", time_unit: str = "s") -> Log:
    """The log at ``source`` in format ``fmt`` (``FORMATS``)."""
    if fmt in ("rosbag2", "rosbag1"):
        return BagLog(source)
    if fmt == "lerobot":
        return lerobot_log(source)
    if fmt == "csv":
        return csv_log(source, time_column, time_unit)
    raise UsageError(f"unknown log format {fmt!r} (use auto, {', '.join(FORMATS)})")
