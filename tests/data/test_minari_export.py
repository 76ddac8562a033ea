"""export_minari: the directory it writes loads with minari.MinariDataset and keeps the data."""

from __future__ import annotations

import json
import sys

import gymnasium as gym
import numpy as np
import pytest

minari = pytest.importorskip("minari")

from lssm_cli.config import RobotConfig, builtin_robot_config  # noqa: E402
from lssm_cli.data.minari_export import default_dataset_id, export_minari  # noqa: E402
from lssm_cli.data.store import DatasetWriter, Episode, load_episodes  # noqa: E402
from lssm_cli.errors import MissingExtraError, UsageError  # noqa: E402

ENV_ID = "lssm/PandaReach-v0"


def _episode(robot: RobotConfig, rng: np.random.Generator, t: int, *, terminated: bool,
             seed, infos: bool) -> Episode:
    term = np.zeros(t, dtype=bool)
    trunc = np.zeros(t, dtype=bool)
    (term if terminated else trunc)[-1] = True
    return Episode(
        observations={s.name: rng.normal(size=(t + 1, s.dim)) for s in robot.streams},
        actions=rng.uniform(robot.action_low, robot.action_high, size=(t, robot.action_dim)),
        rewards=rng.normal(size=t),
        terminations=term,
        truncations=trunc,
        infos=(
            {"distance": rng.uniform(size=t + 1), "success": np.arange(t + 1) == t} if infos else {}
        ),
        seed=seed,
    )


@pytest.fixture
def robot() -> RobotConfig:
    return builtin_robot_config("panda-sim")


@pytest.fixture
def source(tmp_path, robot):
    path = tmp_path / "reach_random.h5"
    rng = np.random.default_rng(0)
    with DatasetWriter(path, robot_config=robot, env_id=ENV_ID, policy="random",
                       policy_params={"scale": 0.5}, seed=7, durable=False) as w:
        w.add(_episode(robot, rng, 5, terminated=False, seed=7, infos=False))
        w.add(_episode(robot, rng, 3, terminated=True, seed=8, infos=True))
        w.add(_episode(robot, rng, 4, terminated=False, seed=None, infos=False))
    return path


def test_roundtrip_through_minari(tmp_path, source, robot):
    out = export_minari(source, tmp_path / "minari")
    assert out == tmp_path / "minari"
    assert sorted(p.name for p in out.iterdir()) == ["main_data.hdf5", "metadata.json"]

    ds = minari.MinariDataset(out)
    originals = load_episodes(source)
    assert ds.total_episodes == len(ds) == 3
    assert ds.total_steps == 12
    assert ds.id == "lssm/PandaReach/reach_random-v0"
    assert ds.spec.dataset_name == "reach_random" and ds.spec.version == 0

    obs_space = ds.observation_space
    assert isinstance(obs_space, gym.spaces.Dict)
    assert set(obs_space.spaces) == {s.name for s in robot.streams}
    for s in robot.streams:
        box = obs_space[s.name]
        assert box.shape == (s.dim,) and box.dtype == np.float64
        assert np.all(np.isneginf(box.low)) and np.all(np.isposinf(box.high))
    act = ds.action_space
    assert isinstance(act, gym.spaces.Box) and act.dtype == np.float32
    np.testing.assert_array_equal(act.low, np.float32(robot.action_low))
    np.testing.assert_array_equal(act.high, np.float32(robot.action_high))

    for ep, orig in zip(ds.iterate_episodes(), originals, strict=True):
        assert ep.id == orig.id
        assert set(ep.observations) == set(orig.observations)
        for k, v in orig.observations.items():
            assert ep.observations[k].dtype == np.float64
            np.testing.assert_array_equal(ep.observations[k], v)
            assert obs_space[k].contains(ep.observations[k][0])
        np.testing.assert_array_equal(ep.actions, orig.actions)
        assert ep.actions.dtype == np.float32
        np.testing.assert_array_equal(ep.rewards, orig.rewards)
        np.testing.assert_array_equal(ep.terminations, orig.terminations)
        np.testing.assert_array_equal(ep.truncations, orig.truncations)
        if orig.infos:
            assert set(ep.infos) == set(orig.infos)
            for k, v in orig.infos.items():
                np.testing.assert_array_equal(ep.infos[k], v)
        else:
            assert not ep.infos
    assert ds[1].terminations[-1] and not ds[1].truncations.any()

    meta = list(ds.storage.get_episode_metadata(range(3)))
    assert [m.get("seed") for m in meta] == [7, 8, None]
    assert [m["total_steps"] for m in meta] == [5, 3, 4]


def test_metadata(tmp_path, source, robot):
    out = export_minari(source, tmp_path / "m", dataset_id="me/reach-v3")
    raw = json.loads((out / "metadata.json").read_text())
    assert raw["dataset_id"] == "me/reach-v3"
    assert raw["minari_version"] == minari.__version__
    assert raw["data_format"] == "hdf5"
    assert (raw["total_episodes"], raw["total_steps"]) == (3, 12)
    assert raw["algorithm_name"] == "random"
    assert "panda-sim" in raw["description"]
    lssm = raw["lssm"]
    assert RobotConfig.model_validate(lssm["robot_config"]) == robot
    assert lssm["source"] == str(source.resolve())
    assert lssm["env_id"] == ENV_ID
    assert lssm["stream_order"] == [s.name for s in robot.streams]
    assert lssm["collection_policy_params"] == {"scale": 0.5}
    ds = minari.MinariDataset(out)
    assert ds.id == "me/reach-v3"
    registered = gym.registry.get(ENV_ID)  # registered by lssm_cli.envs once that exists
    assert (ds.env_spec is None) == (registered is None)
    if registered is not None:
        assert ds.env_spec.id == ENV_ID


def test_default_dataset_id():
    got = default_dataset_id("lssm/PandaReach-v0", "/x/reach random.h5")
    assert got == "lssm/PandaReach/reach_random-v0"
    assert default_dataset_id("panda-real", "log.2024.h5") == "lssm/panda-real/log_2024-v0"
    from minari.dataset.minari_dataset import parse_dataset_id

    assert parse_dataset_id(default_dataset_id("a:b/c.d-v2", "e")) == ("lssm/c_d", "e", 0)


@pytest.mark.parametrize("bad", ["no version", "lssm/reach", "a/b/-v"])
def test_invalid_dataset_id(tmp_path, source, bad):
    with pytest.raises(UsageError, match="dataset id"):
        export_minari(source, tmp_path / "m", dataset_id=bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["reach_random.h5"]


def test_existing_directory(tmp_path, source):
    out = tmp_path / "m"
    out.mkdir()
    export_minari(source, out)  # an empty directory is taken
    with pytest.raises(UsageError, match="not empty"):
        export_minari(source, out, dataset_id="lssm/second-v1")
    assert minari.MinariDataset(out).id == "lssm/PandaReach/reach_random-v0"

    export_minari(source, out, dataset_id="lssm/second-v1", overwrite=True)
    assert minari.MinariDataset(out).id == "lssm/second-v1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m", "reach_random.h5"]

    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(UsageError, match="not a Minari dataset"):
        export_minari(source, other, overwrite=True)
    assert (other / "keep.txt").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="not a directory"):
        export_minari(source, tmp_path / "file", overwrite=True)
    with pytest.raises(UsageError, match="does not exist"):
        export_minari(source, tmp_path / "missing" / "m")


def test_failure_leaves_nothing_behind(tmp_path, source, monkeypatch):
    from minari.dataset._storages.hdf5_storage import HDF5Storage

    out = tmp_path / "m"
    export_minari(source, out)

    def boom(self, episodes):
        next(iter(episodes))
        raise RuntimeError("disk full")

    monkeypatch.setattr(HDF5Storage, "update_episodes", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        export_minari(source, tmp_path / "new")
    with pytest.raises(RuntimeError, match="disk full"):
        export_minari(source, out, dataset_id="lssm/other-v0", overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m", "reach_random.h5"]
    assert minari.MinariDataset(out).id == "lssm/PandaReach/reach_random-v0"


def test_registered_env_spec_is_kept(tmp_path, robot):
    env_id = "lssm_test/MinariExportDummy-v0"
    gym.register(env_id, entry_point="gymnasium.envs.classic_control:CartPoleEnv",
                 max_episode_steps=20)
    try:
        path = tmp_path / "d.h5"
        with DatasetWriter(path, robot_config=robot, env_id=env_id, policy="random",
                           durable=False) as w:
            rng = np.random.default_rng(1)
            w.add(_episode(robot, rng, 2, terminated=True, seed=0, infos=False))
        ds = minari.MinariDataset(export_minari(path, tmp_path / "m"))
        assert ds.id == "lssm/MinariExportDummy/d-v0"
        assert ds.env_spec.id == env_id and ds.env_spec.max_episode_steps == 20
        assert ds.storage.metadata["requirements"][0].startswith("lssm>=")
    finally:
        gym.registry.pop(env_id, None)


def test_minari_missing(tmp_path, source, monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'lssm\[minari\]'"):
        export_minari(source, tmp_path / "m")
    assert not (tmp_path / "m").exists()
