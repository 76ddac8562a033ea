import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest

from lssm_cli.data import FORMAT_VERSION, DatasetReader, DatasetWriter, load_episodes, read_header
from lssm_cli.errors import DatasetError, DatasetExistsError, UsageError


def _writer(path, robot, mode="create", **kw):
    return DatasetWriter(path, robot_config=robot, env_id="lssm/PandaReach-v0", policy="random", seed=7, mode=mode, **kw)


def _same(a, b):
    assert a.observations.keys() == b.observations.keys()
    for k in a.observations:
        np.testing.assert_array_equal(a.observations[k], b.observations[k])
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.rewards, b.rewards)
    np.testing.assert_array_equal(a.terminations, b.terminations)
    np.testing.assert_array_equal(a.truncations, b.truncations)
    for k in a.infos:
        np.testing.assert_array_equal(a.infos[k], b.infos[k])


def test_write_and_read_back_minari_layout(tmp_path, panda_config, make_episode):
    rng = np.random.default_rng(0)
    eps = [make_episode(panda_config, t, rng, terminated=(t == 3), seed=100 + t) for t in (5, 3, 8)]
    path = tmp_path / "d.h5"
    with _writer(path, panda_config) as w:
        assert [w.add(e) for e in eps] == [0, 1, 2]
    back = load_episodes(path)
    assert [e.id for e in back] == [0, 1, 2]
    for a, b in zip(eps, back):
        _same(a, b)
        assert b.seed == a.seed
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == "lssm-dataset" and f.attrs["format_version"] == FORMAT_VERSION
        assert json.loads(f.attrs["robot_config"])["name"] == "panda-sim"
        g = f["episode_1"]
        assert g.attrs["id"] == 1 and g.attrs["total_steps"] == 3
        assert g["observations"]["joint_angles"].shape == (4, 7)
        assert g["actions"].shape == (3, 7) and g["rewards"].shape == (3,)
        assert g["terminations"][-1] and not g["truncations"][-1]
        assert g["infos"]["position_error"].shape == (4,)
    h = read_header(path)
    assert h.total_episodes == 3 and h.total_steps == 16 and h.seed == 7
    assert h.robot_config == panda_config and h.env_id == "lssm/PandaReach-v0"
    assert h.collections[0]["episodes"] == 3 and h.collections[0]["first_episode"] == 0
    assert not [p for p in tmp_path.iterdir() if p.name != "d.h5"], "writer left files behind"


def test_refuses_existing_file_without_flag(tmp_path, panda_config, make_episode):
    path = tmp_path / "d.h5"
    with _writer(path, panda_config) as w:
        w.add(make_episode(panda_config, 2, np.random.default_rng(0)))
    before = path.read_bytes()
    with pytest.raises(DatasetExistsError, match="--append or --overwrite"):
        _writer(path, panda_config)
    assert path.read_bytes() == before


def test_append_continues_numbering_and_records_runs(tmp_path, panda_config, make_episode):
    rng = np.random.default_rng(1)
    path = tmp_path / "d.h5"
    with _writer(path, panda_config) as w:
        w.add(make_episode(panda_config, 2, rng))
    with _writer(path, panda_config, mode="append") as w:
        assert w.add(make_episode(panda_config, 4, rng)) == 1
        assert w.add(make_episode(panda_config, 3, rng)) == 2
    h = read_header(path)
    assert h.total_episodes == 3 and h.total_steps == 9
    assert [(c["first_episode"], c["episodes"]) for c in h.collections] == [(0, 1), (1, 2)]
    assert [e.collection for e in load_episodes(path)] == [0, 1, 1]


def test_append_checks_env_and_robot(tmp_path, panda_config, make_episode):
    path = tmp_path / "d.h5"
    with _writer(path, panda_config) as w:
        w.add(make_episode(panda_config, 2, np.random.default_rng(0)))
    with pytest.raises(UsageError, match="env is"):
        DatasetWriter(path, robot_config=panda_config, env_id="other", policy="random", mode="append")
    other = panda_config.model_copy(update={"control_period": 0.05})
    with pytest.raises(UsageError, match="robot config differs"):
        _writer(path, other, mode="append")
    assert read_header(path).total_episodes == 1


def test_overwrite_keeps_old_file_until_first_commit(tmp_path, panda_config, make_episode):
    rng = np.random.default_rng(2)
    path = tmp_path / "d.h5"
    with _writer(path, panda_config) as w:
        for _ in range(3):
            w.add(make_episode(panda_config, 2, rng))
    w = _writer(path, panda_config, mode="overwrite")
    assert read_header(path).total_episodes == 3  # nothing committed yet
    w.add(make_episode(panda_config, 5, rng))
    assert read_header(path).total_episodes == 1
    w.add(make_episode(panda_config, 5, rng))
    w.close()
    h = read_header(path)
    assert h.total_episodes == 2 and h.total_steps == 10


def test_not_a_dataset_and_newer_version(tmp_path):
    p = tmp_path / "plain.h5"
    with h5py.File(p, "w") as f:
        f["x"] = 1
    with pytest.raises(DatasetError, match="not an lssm dataset"):
        read_header(p)
    t = tmp_path / "text.h5"
    t.write_text("hello")
    with pytest.raises(DatasetError, match="not an HDF5 file"):
        read_header(t)
    with h5py.File(p, "a") as f:
        f.attrs["format"] = "lssm-dataset"
        f.attrs["format_version"] = FORMAT_VERSION + 1
    with pytest.raises(DatasetError, match="newer than this lssm reads"):
        read_header(p)
    with pytest.raises(DatasetError, match="no such file"):
        read_header(tmp_path / "missing.h5")


def test_rejects_malformed_episode(tmp_path, panda_config, make_episode):
    ep = make_episode(panda_config, 3, np.random.default_rng(0))
    ep.actions = ep.actions[:, :6]
    with _writer(tmp_path / "d.h5", panda_config) as w, pytest.raises(DatasetError, match="actions have shape"):
        w.add(ep)
    assert not (tmp_path / "d.h5").exists()


def test_second_writer_is_refused(tmp_path, panda_config):
    with _writer(tmp_path / "d.h5", panda_config):
        with pytest.raises(DatasetError, match="another lssm process"):
            _writer(tmp_path / "d.h5", panda_config, mode="append")


def test_open_reader_never_sees_the_file_change(tmp_path, panda_config, make_episode):
    """A reader holding a committed file keeps a consistent view while the writer goes on."""
    rng = np.random.default_rng(3)
    path = tmp_path / "d.h5"
    w = _writer(path, panda_config)
    w.add(make_episode(panda_config, 2, rng))
    code = textwrap.dedent(
        f"""
        import sys, time
        from lssm_cli.data import DatasetReader
        with DatasetReader({str(path)!r}) as r:
            print(len(r), flush=True)
            sys.stdin.readline()
            print(len(r), len(list(r.episodes())), flush=True)
        """
    )
    reader = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=_env())
    assert reader.stdout.readline().strip() == "1"
    for _ in range(4):  # the reader's inode would be reused as the shadow without the lock
        w.add(make_episode(panda_config, 2, rng))
    reader.stdin.write("\n")
    reader.stdin.flush()
    assert reader.stdout.readline().split() == ["1", "1"]
    reader.wait(10)
    w.close()
    assert read_header(path).total_episodes == 5
    assert len(load_episodes(path)) == 5


def _env():
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    return env


WRITER_LOOP = """
import numpy as np
from lssm_cli.config import builtin_robot_config
from lssm_cli.data import DatasetWriter, Episode
robot = builtin_robot_config("panda-sim")
rng = np.random.default_rng(0)
w = DatasetWriter({path!r}, robot_config=robot, env_id="e", policy="random", mode="append", durable=False)
print("ready", flush=True)
while True:
    t = int(rng.integers(1, 60))
    done = np.zeros(t, bool)
    done[-1] = True
    w.add(Episode(
        observations={{s.name: rng.standard_normal((t + 1, s.dim)) for s in robot.streams}},
        actions=rng.uniform(-0.6, 0.6, (t, 7)), rewards=-rng.random(t),
        terminations=np.zeros(t, bool), truncations=done,
    ))
"""


def test_sigkill_at_random_moments_leaves_a_readable_file(tmp_path):
    """Kill a writer at 10 random moments; every time the file opens with whole episodes."""
    path = tmp_path / "d.h5"
    code = WRITER_LOOP.format(path=str(path))
    rng = np.random.default_rng(0)
    last = 0
    for trial in range(10):
        p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, env=_env())
        assert p.stdout.readline().strip() == b"ready"
        time.sleep(float(rng.uniform(0.0, 0.1)))
        p.send_signal(signal.SIGKILL)
        p.wait()
        if not path.exists():
            continue
        with DatasetReader(path) as r:
            n = len(r)
            assert n >= last
            total = 0
            for i, ep in enumerate(r.episodes()):
                assert ep.id == i
                t = ep.num_steps
                assert all(v.shape[0] == t + 1 for v in ep.observations.values())
                assert ep.rewards.shape == (t,) and (ep.terminations | ep.truncations)[-1]
                total += t
            assert total == r.header.total_steps
        last = n
    assert last > 0
