"""The HDF5 episode store: one file per dataset, one group per episode (Minari's layout).

Layout (format ``lssm-dataset``, version 1; see docs/dataset-format.md)::

    /                      attrs: format, format_version, robot_config (JSON), env_id,
                                  collection_policy, collection_policy_params (JSON), seed,
                                  collections (JSON list), created_at, lssm_version,
                                  total_episodes, total_steps
    /episode_{i}/          attrs: id, total_steps, seed, collection
        observations/{stream}   (T+1, dim) float64, raw physical units
        actions                 (T, action_dim) float32
        rewards                 (T,) float64
        terminations            (T,) bool
        truncations             (T,) bool
        infos/{key}             (T+1,) optional, from reset and every step

Crash safety: the file at ``path`` is only ever replaced by an atomic rename of a complete,
closed HDF5 file, never modified in place. The writer keeps a shadow copy that lags one
commit behind (the previous committed file, kept through a hard link), appends the missing
episodes to it and renames it over ``path``; each episode is written twice and no copy of
the whole file is made. A process killed at any moment leaves ``path`` holding exactly the
episodes committed before the kill. The previous file is reused only if no other name holds
it (link count 1 after the rename) and no reader holds it open (HDF5's file lock); else the
writer starts the shadow from a fresh copy, so neither another hard link nor an open reader
ever sees a file change. A symbolic link is followed: its target is written.

A full disk: HDF5 cannot recover from a failed write, so disk for each commit is allocated
before HDF5 writes (``_reserve``); a failure there drops the shadow and stops the writer
with one ``DatasetError``. Reading validates every episode (``DatasetReader.episode``).
"""

from __future__ import annotations

import datetime as _dt
import errno
import fcntl
import glob
import json
import os
import shutil
from collections.abc import Iterable, Iterator, Mapping
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional

import h5py
import numpy as np

from lssm_cli._version import __version__
from lssm_cli.config.robot import RobotConfig
from lssm_cli.errors import DatasetError, NonFiniteDataError, OutputLockedError, UsageError
from lssm_cli.outputs import check_output, output_lock

FORMAT_NAME = "lssm-dataset"
FORMAT_VERSION = 1


@dataclass
class Episode:
    """One episode of T steps.

    Attributes:
        observations: stream name -> (T+1, dim) raw values, the reset observation first.
        actions: (T, action_dim) commands in physical units.
        rewards: (T,) rewards.
        terminations: (T,) True where the episode ended in a terminal state.
        truncations: (T,) True where the episode was cut off (time limit).
        infos: optional key -> (T+1,) scalars from reset and every step.
        measurements: optional stream name -> ((N,) arrival times, (N, dim) values): the
            stream at its native rate (``lssm_cli.data.multirate``), beside ``observations``
            (its per-step stacks, as the policy saw them).
        step_times: optional (T+1,) time of each observation, on the measurements' clock.
        seed: the seed the episode was reset with.
        id: the episode's index in its dataset (set when read back).
    """

    observations: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    infos: dict[str, np.ndarray] = field(default_factory=dict)
    measurements: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    step_times: Optional[np.ndarray] = None
    seed: Optional[int] = None
    id: Optional[int] = None
    collection: Optional[int] = None

    @property
    def num_steps(self) -> int:
        return int(len(self.actions))


@dataclass(frozen=True)
class DatasetHeader:
    """File-level metadata of a dataset."""

    path: Path
    format_version: int
    robot_config: RobotConfig
    env_id: str
    collection_policy: str
    collection_policy_params: dict[str, Any]
    seed: Optional[int]
    collections: list[dict[str, Any]]
    created_at: str
    lssm_version: str
    total_episodes: int
    total_steps: int


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _check_format(path: Path, f: h5py.File) -> int:
    if f.attrs.get("format") != FORMAT_NAME:
        raise DatasetError(f"{path}: not an lssm dataset (no '{FORMAT_NAME}' format attribute)")
    version = int(f.attrs.get("format_version", -1))
    if version > FORMAT_VERSION:
        raise DatasetError(
            f"{path}: dataset format version {version} is newer than this lssm reads "
            f"({FORMAT_VERSION}); upgrade lssm"
        )
    if version < 1:
        raise DatasetError(f"{path}: invalid dataset format version {version}")
    return version


def _open_read(path: str | Path) -> h5py.File:
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file")
    if path.is_dir():
        raise DatasetError(f"{path}: is a directory, not a dataset file")
    try:
        if not h5py.is_hdf5(path):
            raise DatasetError(f"{path}: not an HDF5 file, so not an lssm dataset")
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: cannot open: {e}") from None
    try:
        _check_format(path, f)
    except DatasetError:
        f.close()
        raise
    return f


def _decode(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _header(path: Path, f: h5py.File) -> DatasetHeader:
    a = f.attrs
    try:
        robot = RobotConfig.from_json(_decode(a["robot_config"]))
        seed = int(a["seed"]) if "seed" in a and int(a["seed"]) >= 0 else None
        header = DatasetHeader(
            path=path,
            format_version=int(a["format_version"]),
            robot_config=robot,
            env_id=_decode(a["env_id"]),
            collection_policy=_decode(a["collection_policy"]),
            collection_policy_params=json.loads(_decode(a["collection_policy_params"])),
            seed=seed,
            collections=json.loads(_decode(a["collections"])),
            created_at=_decode(a["created_at"]),
            lssm_version=_decode(a["lssm_version"]),
            total_episodes=int(a["total_episodes"]),
            total_steps=int(a["total_steps"]),
        )
    except (KeyError, ValueError, TypeError) as e:
        raise DatasetError(f"{path}: damaged dataset header: {e}") from None
    if header.total_episodes < 0 or header.total_steps < 0:
        raise DatasetError(f"{path}: damaged dataset header: total_episodes {header.total_episodes}, "
                           f"total_steps {header.total_steps}")
    held = sum(1 for k in f if k.startswith("episode_"))
    if held != header.total_episodes:
        raise DatasetError(f"{path}: damaged dataset: the header counts {header.total_episodes} episodes, "
                           f"the file holds {held}")
    return header


_NUMBERS, _FLAGS = "fiu", "biu"  # numpy dtype kinds accepted for values and for flags


def _array(g: h5py.Group, name: str, kinds: str, where: str, load: bool = True) -> np.ndarray | h5py.Dataset:
    """The dataset ``name`` of ``g`` read into memory (``load=False``: the h5py dataset
    itself, for its shape and dtype), refused unless its dtype kind is in ``kinds``."""
    d = g.get(name)
    if not isinstance(d, h5py.Dataset):
        raise DatasetError(f"{where}: {'no' if d is None else 'a group, not a'} '{name}' dataset")
    if d.dtype.kind not in kinds:
        expected = "booleans or integers" if kinds == _FLAGS else "numbers"
        raise DatasetError(f"{where}: '{name}' has dtype {d.dtype}, expected {expected}")
    return np.asarray(d[()]) if load else d


def _group(g: h5py.Group, name: str, where: str) -> h5py.Group:
    sub = g.get(name)
    if not isinstance(sub, h5py.Group):
        raise DatasetError(f"{where}: {'no' if sub is None else 'a dataset, not a'} '{name}' group")
    return sub


def _read_episode(g: h5py.Group, where: str, load: bool = True) -> Episode:
    """The episode in group ``g``, its members and dtypes checked against the format (shapes
    are ``_validate_episode``'s); ``load=False`` leaves its arrays as h5py datasets."""
    obs = _group(g, "observations", where)
    infos = {}
    if "infos" in g:
        inf = _group(g, "infos", where)
        infos = {k: _array(inf, k, "b" + _NUMBERS, where + "/infos", load) for k in inf}
    measurements = {}
    if "measurements" in g:
        meas = _group(g, "measurements", where)
        for k in meas:
            m = _group(meas, k, where + "/measurements")
            measurements[k] = tuple(_array(m, n, _NUMBERS, f"{where}/measurements/{k}", load) for n in ("time", "value"))
    seed = g.attrs.get("seed", -1)
    try:
        ident, collection = int(g.attrs["id"]), int(g.attrs.get("collection", 0))
    except (KeyError, TypeError, ValueError):
        raise DatasetError(f"{where}: no integer 'id' attribute") from None
    return Episode(
        observations={k: _array(obs, k, _NUMBERS, where + "/observations", load) for k in obs},
        actions=_array(g, "actions", _NUMBERS, where, load),
        rewards=_array(g, "rewards", _NUMBERS, where, load),
        terminations=_array(g, "terminations", _FLAGS, where, load),
        truncations=_array(g, "truncations", _FLAGS, where, load),
        infos=infos,
        measurements=measurements,
        step_times=_array(g, "step_times", _NUMBERS, where, load) if "step_times" in g else None,
        seed=int(seed) if int(seed) >= 0 else None,
        id=ident,
        collection=collection,
    )


def _check_finite(ep: Episode, where: str) -> None:
    """Refuse NaN or infinite values in the episode's observations, actions, rewards and
    measurements (one vectorised ``np.isfinite`` per array), naming field and step."""
    fields = [(f"observations/{k}", v) for k, v in ep.observations.items()]
    fields += [("actions", ep.actions), ("rewards", ep.rewards)]
    fields += [(f"measurements/{k}/{n}", a) for k, tv in ep.measurements.items() for n, a in zip(("time", "value"), tv)]
    if ep.step_times is not None:
        fields.append(("step_times", ep.step_times))
    for name, v in fields:
        ok = np.isfinite(v)
        if not ok.all():
            at = tuple(np.argwhere(~ok)[0])
            step = "measurement" if name.startswith("measurements") else "step"
            raise NonFiniteDataError(f"{where}: {name} holds {v[at]} at {step} {at[0]}", episode=int(ep.id or 0))


class DatasetReader:
    """Read-only access to a dataset file. Use as a context manager; close promptly."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._f = _open_read(self.path)
        self.header = _header(self.path, self._f)

    def __enter__(self) -> "DatasetReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._f.close()

    def __len__(self) -> int:
        return self.header.total_episodes

    def episode(self, i: int, load: bool = True) -> Episode:
        """Episode ``i``, validated against the format and the dataset's robot config
        (members, dtypes, lengths, shapes; finite values): a ``DatasetError`` naming the
        episode and field otherwise (``NonFiniteDataError`` for NaN or infinite values).
        ``load=False`` checks its structure only, reading no values (arrays stay h5py
        datasets, measurements' times excepted)."""
        name, where = f"episode_{i}", f"{self.path}: episode {i}"
        g = self._f.get(name)
        if not isinstance(g, h5py.Group):
            raise DatasetError(f"{self.path}: no episode {i} (it has {len(self)})")
        ep = _read_episode(g, where, load)
        if ep.id != i:
            raise DatasetError(f"{where}: its 'id' attribute says {ep.id}")
        steps = g.attrs.get("total_steps")
        try:
            _validate_episode(ep, self.header.robot_config, steps=None if steps is None else int(steps))
        except DatasetError as e:
            raise DatasetError(f"{where}: {e}") from None
        if load:
            _check_finite(ep, where)
        return ep

    def check_structure(self) -> None:
        """Every episode's members, dtypes, lengths and shapes (``episode(i, load=False)``)
        and the header's step count, without reading the recorded values."""
        self._check_total(sum(int(self.episode(i, load=False).num_steps) for i in range(len(self))))

    def _check_total(self, total: int) -> None:
        if total != self.header.total_steps:
            raise DatasetError(f"{self.path}: damaged dataset: the header counts {self.header.total_steps} steps, "
                               f"the episodes hold {total}")

    def episodes(self) -> Iterator[Episode]:
        """Every episode in order (see ``episode``); the steps must add up to the header's."""
        total = 0
        for i in range(len(self)):
            ep = self.episode(i)
            total += ep.num_steps
            yield ep
        self._check_total(total)


def read_header(path: str | Path) -> DatasetHeader:
    """Validate a dataset file and return its metadata."""
    with DatasetReader(path) as r:
        return r.header


def load_episodes(path: str | Path) -> list[Episode]:
    """Read every episode of a dataset into memory."""
    with DatasetReader(path) as r:
        return list(r.episodes())


def _validate_episode(ep: Episode, robot: RobotConfig, steps: Optional[int] = None) -> None:
    """Shapes of ``ep`` against the format and ``robot``; ``steps``: its T when recorded
    (a group's ``total_steps``), else the length of its actions."""
    t = ep.num_steps if steps is None else steps
    if t < 1:
        raise DatasetError(f"{t} steps; an episode needs at least one")
    for s in robot.streams:
        if s.name not in ep.observations:
            raise DatasetError(f"observations lack stream '{s.name}'")
        shape = np.shape(ep.observations[s.name])
        if shape != (t + 1, *robot.obs_shape(s)):
            raise DatasetError(f"observations/{s.name} have shape {shape}, expected {(t + 1, *robot.obs_shape(s))}")
        if s.name in ep.measurements:
            times, values = ep.measurements[s.name]
            if np.ndim(times) != 1 or np.shape(values) != (len(times), s.dim):
                raise DatasetError(f"measurements of '{s.name}': {np.shape(times)} times for values {np.shape(values)}")
            if np.any(np.diff(times) < 0):
                raise DatasetError(f"measurements of '{s.name}' are not in arrival order")
    if np.shape(ep.actions) != (t, robot.action_dim):
        raise DatasetError(f"actions have shape {np.shape(ep.actions)}, expected {(t, robot.action_dim)}")
    for name in ("rewards", "terminations", "truncations"):
        if np.shape(getattr(ep, name)) != (t,):
            raise DatasetError(f"{name} have shape {np.shape(getattr(ep, name))}, expected {(t,)}")
    for k, v in ep.infos.items():
        if np.shape(v)[:1] != (t + 1,):
            raise DatasetError(f"info '{k}' has {np.shape(v)[:1]} rows, expected {t + 1}")
    if ep.step_times is not None and np.shape(ep.step_times) != (t + 1,):
        raise DatasetError(f"step_times have shape {np.shape(ep.step_times)}, expected {(t + 1,)}")


def _write_episode(f: h5py.File, i: int, ep: Episode, collection: int) -> None:
    name = f"episode_{i}"
    if name in f:  # left by an interrupted write into this shadow copy
        del f[name]
    g = f.create_group(name)
    g.attrs["id"] = i
    g.attrs["total_steps"] = ep.num_steps
    g.attrs["seed"] = -1 if ep.seed is None else int(ep.seed)
    g.attrs["collection"] = collection
    obs = g.create_group("observations")
    for k, v in ep.observations.items():
        obs.create_dataset(k, data=np.asarray(v, dtype=np.float64))
    g.create_dataset("actions", data=np.asarray(ep.actions, dtype=np.float32))
    g.create_dataset("rewards", data=np.asarray(ep.rewards, dtype=np.float64))
    g.create_dataset("terminations", data=np.asarray(ep.terminations, dtype=bool))
    g.create_dataset("truncations", data=np.asarray(ep.truncations, dtype=bool))
    if ep.infos:
        infos = g.create_group("infos")
        for k, v in ep.infos.items():
            infos.create_dataset(k, data=np.asarray(v))
    if ep.measurements:
        meas = g.create_group("measurements")
        for k, (times, values) in ep.measurements.items():
            m = meas.create_group(k)
            m.create_dataset("time", data=np.asarray(times, dtype=np.float64))
            m.create_dataset("value", data=np.asarray(values, dtype=np.float64))
    if ep.step_times is not None:
        g.create_dataset("step_times", data=np.asarray(ep.step_times, dtype=np.float64))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


SEED_MAX = 2**63 - 1
"""The largest seed: seeds are stored as int64 attributes, -1 meaning none."""


def _check_seed(seed: Optional[int], what: str) -> None:
    if seed is not None and not 0 <= int(seed) <= SEED_MAX:
        raise UsageError(f"{what} {seed} is out of range: seeds are 0 to 2**63-1")


def _bytes_bound(episodes: Iterable[Episode], attrs_bytes: int) -> int:
    """An upper bound on the bytes HDF5 allocates writing ``episodes`` and rewriting file
    attributes of ``attrs_bytes``: values at 8 bytes (the widest stored dtype) twice over,
    4 KiB per HDF5 object, the attributes twice and 64 KiB (at least 2.5 times what HDF5
    takes; ``test_space_reserved_bounds_what_hdf5_writes``)."""
    values, objects = 0, 0
    for ep in episodes:
        arrays = [*ep.observations.values(), ep.actions, ep.rewards, ep.terminations, ep.truncations,
                  *ep.infos.values(), *(a for tv in ep.measurements.values() for a in tv)]
        if ep.step_times is not None:
            arrays.append(ep.step_times)
        values += sum(int(np.size(a)) for a in arrays)
        objects += len(arrays) + 4 + len(ep.measurements)
    return 16 * values + 4096 * objects + 2 * attrs_bytes + (64 << 10)


def _reserve(path: Path, nbytes: int) -> None:
    """Allocate ``nbytes`` of disk past the end of ``path`` before HDF5 writes there.

    HDF5 cannot recover from a failed write (closing such a file crashes h5py; h5py issue
    914), so a full disk or a file-size limit has to show here, as an ``OSError``, while
    nothing is open. HDF5 writes new objects into the reserved space and truncates the file
    to its end when it closes.
    """
    fd = os.open(path, os.O_RDWR)
    try:
        os.posix_fallocate(fd, os.fstat(fd).st_size, nbytes)
    except OSError as e:
        if e.errno not in (errno.EOPNOTSUPP, errno.ENOSYS):
            raise
    finally:
        os.close(fd)


def _held_open(path: Path) -> bool:
    """Whether an HDF5 reader holds ``path`` open (its file lock, an flock)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # releases the probe's lock
    return False


def _new_file_image(attrs: Mapping[str, Any]) -> bytes:
    """An empty dataset file with ``attrs``, built in memory (so a full disk fails in
    Python's own write, not inside HDF5)."""
    with h5py.File(f"lssm-new-dataset-{id(attrs)}", "w", driver="core", backing_store=False) as f:
        f.attrs.update(attrs)
        f.flush()
        return f.id.get_file_image()


Mode = Literal["create", "append", "overwrite"]


class DatasetWriter:
    """Adds episodes to a dataset file, committing each one atomically (see module doc).

    Args:
        path: the dataset file; a symbolic link is followed, the link itself left alone.
        robot_config: the robot the episodes come from (stored as JSON).
        env_id: the environment or robot the data was recorded on.
        policy: name of the collection policy; ``policy_params`` its parameters.
        seed: base seed of this collection run (None when not seeded; 0 to 2**63-1).
        mode: ``create`` refuses an existing file; ``append`` adds to it after checking
            that robot config and env match (and creates it when missing); ``overwrite``
            replaces it, the old file staying in place until the first episode commits.
        durable: fsync every commit, so a power loss (not only a killed process) keeps it.
        check_existing: when appending, check the structure of the episodes already there
            first (``DatasetReader.check_structure``: no values read), so a damaged file is
            refused rather than extended; a caller that has just read and validated the whole
            file (the learn-to-control loop) may skip it.

    A full disk (or a file-size limit) stops the writer with a ``DatasetError`` naming the
    errno; the dataset keeps its committed episodes and no shadow copy is left.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        robot_config: RobotConfig,
        env_id: str,
        policy: str,
        policy_params: Mapping[str, Any] | None = None,
        seed: Optional[int] = None,
        mode: Mode = "create",
        durable: bool = True,
        check_existing: bool = True,
    ):
        _check_seed(seed, "seed")
        self._check_existing = check_existing
        path = Path(path)
        self.path = Path(os.path.realpath(path)) if path.is_symlink() else path
        self.robot_config = robot_config
        self.durable = durable
        d = self.path.parent
        self._shadow = d / f".{self.path.name}.{os.getpid()}.shadow"
        self._spare = d / f".{self.path.name}.{os.getpid()}.spare"
        self._pending: list[tuple[int, Episode, int]] = []
        self._closed = False
        self._failed = False
        self._committed = 0  # episodes in the file at ``path``, as far as this writer knows
        check_writable(self.path, mode)
        self._lock = ExitStack()  # ``output_lock`` on the dataset, held until ``close``
        try:
            self._lock.enter_context(output_lock(self.path, reentrant=False))
        except OutputLockedError:
            raise DatasetError(f"{self.path}: another lssm process is writing this dataset") from None
        try:
            self._start(robot_config, env_id, policy, dict(policy_params or {}), seed, mode)
        except OSError as e:
            self._discard()
            self._release_lock()
            raise self._write_error(e) from None
        except BaseException:
            self._discard()
            self._release_lock()
            raise

    # -- setup ------------------------------------------------------------------------
    def _release_lock(self) -> None:
        self._lock.close()

    def _remove_stale(self) -> None:
        # Holding the lock, no other writer of this file is alive: shadows left by a
        # killed writer are garbage.
        pattern = f".{glob.escape(self.path.name)}.*[0-9].s[hp]a*"
        for p in self.path.parent.glob(pattern):
            if p.name.endswith((".shadow", ".spare")):
                p.unlink(missing_ok=True)

    def _start(self, robot, env_id, policy, params, seed, mode: Mode) -> None:
        self._remove_stale()
        run = {
            "policy": policy,
            "params": params,
            "seed": seed,
            "started_at": _now(),
            "lssm_version": __version__,
        }
        if mode == "append" and self.path.exists():
            with DatasetReader(self.path) as r:
                header = r.header
                if self._check_existing:
                    try:
                        r.check_structure()
                    except DatasetError as e:
                        raise DatasetError(f"cannot append: {e}") from None
            if header.env_id != env_id:
                raise UsageError(
                    f"{self.path}: cannot append: dataset env is {header.env_id!r}, not {env_id!r}"
                )
            if header.robot_config != robot:
                raise UsageError(
                    f"{self.path}: cannot append: robot config differs from the dataset's "
                    f"(compare with 'lssm info {self.path}')"
                )
            shutil.copyfile(self.path, self._shadow)
            self._next_id = self._committed = header.total_episodes
            self._total_steps = header.total_steps
            self._collections = header.collections + [dict(run, first_episode=self._next_id)]
        else:
            self._next_id = 0
            self._total_steps = 0
            self._collections = [dict(run, first_episode=0)]
            self._shadow.write_bytes(_new_file_image({
                "format": FORMAT_NAME,
                "format_version": FORMAT_VERSION,
                "robot_config": robot.to_json(),
                "env_id": env_id,
                "collection_policy": policy,
                "collection_policy_params": json.dumps(params, sort_keys=True),
                "seed": -1 if seed is None else int(seed),
                "created_at": run["started_at"],
                "lssm_version": run["lssm_version"],
            }))
        # The file at `path` is this writer's last commit from here on only when appending;
        # an overwritten file must never become the shadow.
        self._path_is_ours = mode == "append" and self._next_id > 0
        self._collection = len(self._collections) - 1
        self._collections[-1]["episodes"] = 0

    # -- writing ----------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        """Episodes in the dataset, committed ones included."""
        return self._next_id

    def add(self, episode: Episode) -> int:
        """Validate, write and atomically commit one episode; returns its id."""
        if self._closed or self._failed:
            raise DatasetError(f"{self.path}: writer is {'closed' if self._closed else 'stopped by an error'}")
        _validate_episode(episode, self.robot_config)
        _check_seed(episode.seed, "episode seed")
        i = self._next_id
        self._pending.append((i, episode, self._collection))
        self._collections[-1]["episodes"] += 1
        self._total_steps += episode.num_steps
        self._next_id += 1
        try:
            self._commit()
        except OSError as e:  # a full disk, a file-size limit, an I/O error
            self._discard()
            raise self._write_error(e) from None
        except BaseException:
            self._discard()
            raise
        return i

    def _write_error(self, e: OSError) -> DatasetError:
        words = e.strerror or str(e)
        kept = f"it keeps its {self._committed} committed episodes" if self._committed else "nothing was committed"
        return DatasetError(f"{self.path}: {words[:1].lower() + words[1:]}; {kept}")

    def _discard(self) -> None:
        """After a failed write: drop the shadow copy (never flushed), stop the writer."""
        self._failed = True
        for p in (self._shadow, self._spare):
            p.unlink(missing_ok=True)

    def _write_shadow(self) -> None:
        if _held_open(self._shadow):
            # A reader still holds the previous commit open (HDF5 file lock): leave it
            # to the reader and start the shadow afresh from the committed file.
            self._shadow.unlink(missing_ok=True)
            shutil.copyfile(self.path, self._shadow)
            self._pending = self._pending[-1:]
        collections = json.dumps(self._collections, sort_keys=True)
        _reserve(self._shadow, _bytes_bound((ep for _, ep, _ in self._pending), len(collections)))
        with h5py.File(self._shadow, "a") as f:
            for i, ep, c in self._pending:
                _write_episode(f, i, ep, c)
            f.attrs["total_episodes"] = self._next_id
            f.attrs["total_steps"] = self._total_steps
            f.attrs["collections"] = collections
        if self.durable:
            with open(self._shadow, "rb+") as fh:
                os.fsync(fh.fileno())

    def _commit(self) -> None:
        self._write_shadow()
        linked = False
        if self._path_is_ours:
            try:
                os.link(self.path, self._spare)
                linked = True
            except OSError:
                linked = False
        os.replace(self._shadow, self.path)
        self._committed = self._next_id
        if self.durable:
            _fsync_dir(self.path.parent)
        self._path_is_ours = True
        last = self._pending[-1]
        # The previous commit becomes the next shadow only if no other name holds its inode
        # (`ln d.h5 backup.h5`): with the commit renamed over `path`, the spare must be its
        # only link. No name can be added to it afterwards but through the spare.
        if linked and os.stat(self._spare).st_nlink == 1:
            os.replace(self._spare, self._shadow)
            self._pending = [last]
        else:
            if linked:
                self._spare.unlink()
            shutil.copyfile(self.path, self._shadow)
            self._pending = []

    def close(self) -> None:
        """Remove the shadow copy and release the lock; committed episodes stay."""
        if self._closed:
            return
        self._closed = True
        for p in (self._shadow, self._spare):
            p.unlink(missing_ok=True)
        self._release_lock()

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_writable(path: Path, mode: Mode) -> None:
    """Raise a usage error if ``mode`` cannot write ``path``; creates and changes nothing."""
    if mode not in ("create", "append", "overwrite"):
        raise UsageError(f"unknown write mode {mode!r}")
    check_output(path, (), "update" if mode == "append" else mode, what="dataset", hint="pass --append or --overwrite")
