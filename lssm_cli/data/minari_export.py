"""Export an lssm dataset as a Minari dataset directory (``lssm export-minari``).

Layout produced (Minari's ``hdf5`` data format, written through Minari's own storage API)::

    out_dir/
        metadata.json     dataset_id, minari_version, data_format "hdf5", total_episodes,
                          total_steps, observation_space, action_space (Minari-serialised),
                          env_spec (when the env id is a registered, serialisable gymnasium
                          env), algorithm_name, description, dataset_size, and an ``lssm``
                          entry: source path, robot config, env id, collection info.
        main_data.hdf5    /episode_{i}/  attrs: id, total_steps, seed (when known), collection
                              observations/{stream}  (T+1, dim) float64, raw physical units
                              actions (T, action_dim) float32, rewards (T,) float64,
                              terminations (T,) bool, truncations (T,) bool,
                              infos/{key} (T+1,)  (only for episodes that have infos)

``out_dir`` is what ``minari.MinariDataset(out_dir)`` opens; to reach it through
``minari.load_dataset(dataset_id)`` place it at ``$MINARI_DATASETS_PATH/<dataset_id>/data``.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Optional

import gymnasium as gym
import numpy as np

from lssm_cli._version import __version__
from lssm_cli.data.store import DatasetHeader, DatasetReader
from lssm_cli.errors import MissingExtraError, UsageError
from lssm_cli.outputs import check_output



def export_minari(
    dataset: str | Path,
    out_dir: str | Path,
    *,
    dataset_id: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Write the lssm dataset file ``dataset`` as the Minari dataset directory ``out_dir``.

    ``out_dir`` gets ``metadata.json`` and ``main_data.hdf5`` (layout in the module doc);
    observations are a ``Dict`` of float64 ``Box``es, one per stream, unbounded; actions a
    float32 ``Box`` with the robot's limits. ``dataset_id`` defaults to
    ``lssm/<env name>/<file stem>-v0``. An existing non-empty ``out_dir`` is refused unless
    ``overwrite``, which replaces only a directory holding a Minari dataset. The directory
    is built beside ``out_dir`` and renamed into place, so a failure leaves nothing behind.
    Returns ``out_dir``.
    """
    try:
        import minari
        from minari.data_collector import EpisodeBuffer
        from minari.dataset.minari_dataset import parse_dataset_id
        from minari.dataset.minari_storage import METADATA_FILE_NAME, MinariStorage
    except ImportError:
        raise MissingExtraError("lssm export-minari", "minari") from None
    try:  # minari's hdf5 backend needs h5py and (undeclared in minari 0.5.4) Pillow
        import minari.dataset._storages.hdf5_storage  # noqa: F401
    except ImportError as e:
        raise MissingExtraError("lssm export-minari", "minari", f"minari's hdf5 storage cannot load: {e}") from None

    source = Path(dataset)
    out = Path(out_dir).absolute()  # minari joins a relative temp path twice
    replace_existing = _check_out_dir(out, source, overwrite, METADATA_FILE_NAME)

    with DatasetReader(source) as reader:
        header = reader.header
        if dataset_id is None:
            dataset_id = default_dataset_id(header.env_id, source)
        try:
            _, _, version = parse_dataset_id(dataset_id)
        except (ValueError, TypeError):
            version = None
        if version is None:  # minari.parse_dataset_id crashes later on ids without -vN
            raise UsageError(
                f"invalid Minari dataset id {dataset_id!r}: use the form "
                "'namespace/name-v0' (namespace optional, version required)"
            )

        robot = header.robot_config
        observation_space = gym.spaces.Dict(
            {
                s.name: gym.spaces.Box(-np.inf, np.inf, shape=(s.dim,), dtype=np.float64)
                for s in robot.streams
            }
        )
        action_space = gym.spaces.Box(
            low=np.asarray(robot.action_low, dtype=np.float32),
            high=np.asarray(robot.action_high, dtype=np.float32),
            dtype=np.float32,
        )
        env_spec = _env_spec(gym, header.env_id)

        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
        try:
            storage = MinariStorage.new(
                tmp,
                observation_space=observation_space,
                action_space=action_space,
                env_spec=env_spec,
                data_format="hdf5",
            )
            storage.update_metadata(_metadata(header, source, dataset_id, env_spec, minari))
            collections: list[int] = []
            storage.update_episodes(_buffers(reader, EpisodeBuffer, collections))
            if collections:  # lssm's collection-run index, as an extra episode attribute
                storage.update_episode_metadata(
                    [{"collection": c} for c in collections], range(len(collections))
                )
            _install(tmp, out, replace_existing)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return out


def exported_summary(out_dir: str | Path) -> dict[str, Any]:
    """What an exported directory holds, from its ``metadata.json``: ``dir``, ``id``,
    ``episodes``, ``steps``."""
    out = Path(out_dir)
    meta = json.loads((out / "metadata.json").read_text())
    return {"dir": str(out), "id": meta["dataset_id"], "episodes": int(meta["total_episodes"]),
            "steps": int(meta["total_steps"])}


def default_dataset_id(env_id: str, source: str | Path) -> str:
    """``lssm/<env name>/<file stem>-v0``, the env name without gymnasium namespace/version."""
    name = env_id
    m = re.fullmatch(r"(?:[\w:.-]+/)?([\w:.-]+?)(?:-v\d+)?", env_id)
    if m:
        name = m.group(1)
    env = _slug(name)
    stem = _slug(Path(source).stem) or "dataset"
    return f"lssm/{env}/{stem}-v0" if env else f"lssm/{stem}-v0"


def _slug(text: str) -> str:
    return re.sub(r"[^\w-]+", "_", text).strip("_-")


def _check_out_dir(out: Path, source: Path, overwrite: bool, metadata_name: str) -> bool:
    """Refuse unusable targets; True when an existing directory is to be replaced."""
    # "overwrite" whatever --overwrite says: refuses a directory holding the source too
    check_output(out, [source], "overwrite", directory=True)
    if not (out.exists() or out.is_symlink()):
        return False
    if out.is_symlink() or not out.is_dir():
        raise UsageError(f"{out}: exists and is not a directory")
    if not any(out.iterdir()):
        return True
    if not overwrite:
        raise UsageError(f"{out}: directory exists and is not empty; pass --overwrite")
    if not (out / metadata_name).is_file():
        raise UsageError(
            f"{out}: not a Minari dataset directory (no {metadata_name}); "
            "refusing to overwrite it"
        )
    return True


def _install(tmp: Path, out: Path, replace_existing: bool) -> None:
    """Move the finished directory ``tmp`` to ``out``, replacing what is there."""
    os.chmod(tmp, 0o755)  # mkdtemp makes it 0700
    if not replace_existing:
        os.rename(tmp, out)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
    os.rmdir(old)
    os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _env_spec(gym: Any, env_id: str) -> Optional[Any]:
    """The registered gymnasium spec of ``env_id`` if it survives Minari's JSON round trip."""
    spec = gym.envs.registration.registry.get(env_id)
    if spec is None:
        return None
    try:
        gym.envs.registration.EnvSpec.from_json(spec.to_json())
    except Exception:  # callables or other non-JSON kwargs: minari would crash or drop it
        return None
    return spec


def _metadata(header: DatasetHeader, source: Path, dataset_id: str, env_spec, minari) -> dict:
    robot = header.robot_config
    meta: dict[str, Any] = {
        "dataset_id": dataset_id,
        "minari_version": minari.__version__,
        "algorithm_name": header.collection_policy,
        "description": (
            f"Exported by lssm {header.lssm_version} from {source.name}: robot "
            f"'{robot.name}' on env '{header.env_id}', {header.total_episodes} "
            f"episode{'' if header.total_episodes == 1 else 's'} "
            f"collected with the '{header.collection_policy}' policy. Observations are "
            f"raw sensor streams in physical units ({', '.join(s.name for s in robot.streams)}); "
            f"actions are commands in physical units ({', '.join(a.name for a in robot.actions)})."
        ),
        "lssm": {
            "source": str(source.resolve()),
            "format_version": header.format_version,
            "env_id": header.env_id,
            "robot_config": json.loads(robot.to_json()),
            "stream_order": [s.name for s in robot.streams],
            "collection_policy": header.collection_policy,
            "collection_policy_params": header.collection_policy_params,
            "seed": header.seed,
            "collections": header.collections,
            "created_at": header.created_at,
            "lssm_version": header.lssm_version,
            "exported_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        },
    }
    if env_spec is not None:
        meta["requirements"] = [f"lssm>={__version__}"]
    return meta


def _buffers(reader: DatasetReader, episode_buffer: Any, collections: list[int]) -> Iterator[Any]:
    """Minari episode buffers, read one episode at a time; appends each one's collection."""
    for i in range(len(reader)):
        ep = reader.episode(i)
        collections.append(int(ep.collection or 0))
        yield episode_buffer(
            id=i,
            seed=None if ep.seed is None else int(ep.seed),
            observations={k: np.asarray(v, dtype=np.float64) for k, v in ep.observations.items()},
            actions=np.asarray(ep.actions, dtype=np.float32),
            rewards=np.asarray(ep.rewards, dtype=np.float64),
            terminations=np.asarray(ep.terminations, dtype=bool),
            truncations=np.asarray(ep.truncations, dtype=bool),
            infos={k: np.asarray(v) for k, v in ep.infos.items()} or None,
        )

