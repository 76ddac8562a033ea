import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from lssm_cli.data import FORMAT_VERSION, DatasetReader, DatasetWriter, load_episodes, read_header
from lssm_cli.errors import DatasetError, DatasetExistsError, UsageError


def _writer(path, robot, mode="create", **kw):
    kw.setdefault("seed", 7)
    return DatasetWriter(path, robot_config=robot, env_id="lssm/PandaReach-v0", policy="random", mode=mode, **kw)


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


def _kill_at_random(code, rng, low, high):
    """Run the writer ``code`` and SIGKILL it between ``low`` and ``high`` seconds after it is ready."""
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, env=_env())
    assert p.stdout.readline().strip() == b"ready"
    time.sleep(float(rng.uniform(low, high)))
    p.send_signal(signal.SIGKILL)
    p.wait()


@pytest.mark.slow
def test_sigkill_at_random_moments_leaves_a_readable_file(tmp_path):
    """Kill a writer at 10 random moments; every time the file opens with whole episodes."""
    path = tmp_path / "d.h5"
    code = WRITER_LOOP.format(path=str(path))
    rng = np.random.default_rng(0)
    last = 0
    for trial in range(10):
        _kill_at_random(code, rng, 0.0, 0.1)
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


# -- links: an append writes only inodes no other name holds ------------------------------

def _digest(path):
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_append_leaves_a_hard_link_alone(tmp_path, panda_config, make_episode):
    rng = np.random.default_rng(4)
    path, backup = tmp_path / "d.h5", tmp_path / "backup.h5"
    with _writer(path, panda_config) as w:
        for _ in range(3):
            w.add(make_episode(panda_config, 4, rng))
    os.link(path, backup)
    before = _digest(backup)
    with _writer(path, panda_config, mode="append") as w:
        for _ in range(4):  # every commit after the first would write into a recycled inode
            w.add(make_episode(panda_config, 4, rng))
    assert _digest(backup) == before and read_header(backup).total_episodes == 3
    assert read_header(path).total_episodes == 7 and len(load_episodes(path)) == 7
    assert os.stat(backup).st_nlink == 1 and os.stat(path).st_nlink == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["backup.h5", "d.h5"]


def test_sigkill_mid_append_leaves_a_hard_link_alone(tmp_path):
    """Kill appending writers at random moments: the hard-linked backup never changes."""
    path, backup = tmp_path / "d.h5", tmp_path / "backup.h5"
    code = WRITER_LOOP.format(path=str(path))
    rng = np.random.default_rng(1)
    before = None
    for trial in range(5):
        _kill_at_random(code, rng, 0.05, 0.2)
        if before is None and path.exists():  # the first run made the dataset: link it
            os.link(path, backup)
            before, episodes = _digest(backup), read_header(backup).total_episodes
        elif before is not None:
            assert _digest(backup) == before, f"trial {trial}: the backup changed"
            assert read_header(path).total_episodes > episodes
    assert before is not None
    with DatasetWriter(path, robot_config=read_header(path).robot_config, env_id="e", policy="random", mode="append"):
        pass  # removes the killed writers' shadows
    assert _digest(backup) == before and os.stat(backup).st_nlink == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["backup.h5", "d.h5"]


@pytest.mark.parametrize("mode", ["append", "overwrite"])
def test_writing_through_a_symlink_writes_its_target(tmp_path, panda_config, make_episode, mode):
    rng = np.random.default_rng(5)
    (tmp_path / "real").mkdir()
    target, link = tmp_path / "real" / "d.h5", tmp_path / "d.h5"
    with _writer(target, panda_config) as w:
        w.add(make_episode(panda_config, 3, rng))
    link.symlink_to(Path("real") / "d.h5")
    with _writer(link, panda_config, mode=mode) as w:
        for _ in range(3):
            w.add(make_episode(panda_config, 3, rng))
    assert link.is_symlink() and link.resolve() == target.resolve()
    assert read_header(target).total_episodes == (4 if mode == "append" else 3)
    assert [p.name for p in tmp_path.iterdir() if p.name != "real"] == ["d.h5"]
    assert [p.name for p in (tmp_path / "real").iterdir()] == ["d.h5"]


def test_seed_must_fit_the_format(tmp_path, panda_config):
    with pytest.raises(UsageError, match="out of range"):
        _writer(tmp_path / "d.h5", panda_config, seed=2**64)
    assert not list(tmp_path.iterdir())


# -- a full disk: one error, committed episodes kept, nothing left -------------------------

def test_full_disk_stops_the_writer_cleanly(tmp_path, panda_config, make_episode, monkeypatch):
    import errno

    from lssm_cli.data import store

    rng = np.random.default_rng(6)
    path = tmp_path / "d.h5"
    w = _writer(path, panda_config)
    w.add(make_episode(panda_config, 3, rng))

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(store.os, "posix_fallocate", full)
    with pytest.raises(DatasetError, match=r"d\.h5: no space left on device; it keeps its 1 committed episodes"):
        w.add(make_episode(panda_config, 3, rng))
    with pytest.raises(DatasetError, match="stopped by an error"):
        w.add(make_episode(panda_config, 3, rng))
    w.close()
    assert read_header(path).total_episodes == 1 and len(load_episodes(path)) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["d.h5"]


FSIZE_WRITER = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
import numpy as np
from lssm_cli.config import builtin_robot_config
from lssm_cli.data import DatasetWriter, Episode
from lssm_cli.errors import DatasetError
robot = builtin_robot_config("panda-sim")
rng = np.random.default_rng(0)
with DatasetWriter({path!r}, robot_config=robot, env_id="e", policy="random", mode="append") as w:
    try:
        for _ in range(1000):
            t = 50
            done = np.zeros(t, bool)
            done[-1] = True
            w.add(Episode(observations={{s.name: rng.standard_normal((t + 1, s.dim)) for s in robot.streams}},
                          actions=rng.uniform(-0.6, 0.6, (t, 7)), rewards=-rng.random(t),
                          terminations=np.zeros(t, bool), truncations=done))
    except DatasetError as e:
        print(w.num_episodes - 1, e)
"""


def test_file_size_limit_stops_the_writer_cleanly(tmp_path):
    """Under RLIMIT_FSIZE (SIGXFSZ ignored) HDF5 must never see a failed write: h5py
    crashes closing such a file (it segfaulted, leaving the shadow and the lock)."""
    path = tmp_path / "d.h5"
    for limit in (400_000, 900_000):  # a fresh dataset, then an append to it
        r = subprocess.run([sys.executable, "-c", FSIZE_WRITER.format(path=str(path), limit=limit)],
                           env=_env(), capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and r.stderr == "", r.stderr[-2000:]
        committed, message = r.stdout.strip().split(" ", 1)
        assert "file too large; it keeps its" in message
        assert read_header(path).total_episodes == int(committed) > 0
        assert len(load_episodes(path)) == int(committed)
        assert [p.name for p in tmp_path.iterdir()] == ["d.h5"]


def test_space_reserved_bounds_what_hdf5_writes(tmp_path, panda_config, make_episode, monkeypatch):
    """The reservation made before each commit holds 2.5 times what HDF5 allocates."""
    from lssm_cli.data import store

    reserved = []
    real = store._reserve
    monkeypatch.setattr(store, "_reserve", lambda p, n: (reserved.append((p.stat().st_size, n)), real(p, n)))
    rng = np.random.default_rng(7)
    path = tmp_path / "d.h5"
    with _writer(path, panda_config, durable=False) as w:
        for t in (1, 1, 2, 200, 50, 1, 400):
            ep = make_episode(panda_config, t, rng)
            ep.infos.update({f"k{j}": rng.random(t + 1) for j in range(20)})
            w.add(ep)
            start, n = reserved[-1]
            assert path.stat().st_size - start <= n / 2.5


# -- reading validates every episode against the format -----------------------------------

def _replace(g, name, data):
    del g[name]
    g[name] = data


CORRUPTIONS = {
    # name: (change to episode_1 of a 3-episode file of 5-step episodes, expected message)
    "short actions": (lambda g: _replace(g, "actions", g["actions"][:3]), r"episode 1: actions have shape \(3, 7\), expected \(5, 7\)"),
    "long rewards": (lambda g: _replace(g, "rewards", np.zeros(9)), r"episode 1: rewards have shape \(9,\), expected \(5,\)"),
    "short stream": (lambda g: _replace(g["observations"], "joint_angles", np.zeros((4, 7))), r"episode 1: observations/joint_angles have shape"),
    "wide stream": (lambda g: _replace(g["observations"], "joint_angles", np.zeros((6, 5))), r"episode 1: observations/joint_angles have shape \(6, 5\)"),
    "no actions": (lambda g: g.__delitem__("actions"), r"episode 1: no 'actions' dataset"),
    "no observations": (lambda g: g.__delitem__("observations"), r"episode 1: no 'observations' group"),
    "no stream": (lambda g: g["observations"].__delitem__("joint_angles"), r"episode 1: observations lack stream 'joint_angles'"),
    "string rewards": (lambda g: _replace(g, "rewards", np.array([b"x"] * 5)), r"episode 1: 'rewards' has dtype \|S1, expected numbers"),
    "compound actions": (lambda g: _replace(g, "actions", np.zeros(5, dtype=[("a", "f4"), ("b", "f4")])), r"episode 1: 'actions' has dtype"),
    "float flags": (lambda g: _replace(g, "truncations", np.zeros(5)), r"episode 1: 'truncations' has dtype float64, expected booleans"),
    "group as dataset": (lambda g: (g.__delitem__("rewards"), g.create_group("rewards")), r"episode 1: a group, not a 'rewards' dataset"),
    "wrong id": (lambda g: g.attrs.__setitem__("id", 7), r"episode 1: its 'id' attribute says 7"),
    "zero steps": (lambda g: [_replace(g, k, g[k][:0]) for k in ("actions", "rewards", "terminations", "truncations")]
                   + [_replace(g["observations"], k, g["observations"][k][:1]) for k in list(g["observations"])]
                   + [_replace(g["infos"], k, g["infos"][k][:1]) for k in list(g["infos"])]
                   + [g.attrs.__setitem__("total_steps", 0)], r"episode 1: 0 steps; an episode needs at least one"),
    "nan observation": (lambda g: g["observations"]["joint_angles"].__setitem__((3, 2), np.nan), r"episode 1: observations/joint_angles holds nan at step 3"),
    "inf reward": (lambda g: g["rewards"].__setitem__(4, -np.inf), r"episode 1: rewards holds -inf at step 4"),
    "nan action": (lambda g: g["actions"].__setitem__((0, 6), np.nan), r"episode 1: actions holds nan at step 0"),
}


def _changed_dataset(tmp_path, robot, make_episode, change):
    """A dataset of 3 episodes of 5 steps, then ``change(file)`` made to it in place."""
    path = tmp_path / "d.h5"
    rng = np.random.default_rng(8)
    with _writer(path, robot) as w:
        for _ in range(3):
            w.add(make_episode(robot, 5, rng))
    with h5py.File(path, "a") as f:
        change(f)
    return path


@pytest.mark.parametrize("case", list(CORRUPTIONS))
def test_reading_refuses_an_episode_off_the_format(tmp_path, panda_config, make_episode, case):
    from lssm_cli.errors import NonFiniteDataError

    change, message = CORRUPTIONS[case]
    path = _changed_dataset(tmp_path, panda_config, make_episode, lambda f: change(f["episode_1"]))
    read_header(path)  # the header alone stays readable
    with DatasetReader(path) as r:
        r.episode(0)
        with pytest.raises(DatasetError, match=message) as e:
            r.episode(1)
    assert isinstance(e.value, NonFiniteDataError) == ("nan" in case or "inf" in case)
    with pytest.raises(DatasetError, match=message):
        load_episodes(path)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda f: f.attrs.__setitem__("total_episodes", -1), "total_episodes -1"),
        (lambda f: f.attrs.__setitem__("total_episodes", 5), "the header counts 5 episodes, the file holds 3"),
        (lambda f: f.__delitem__("episode_2"), "the header counts 3 episodes, the file holds 2"),
        (lambda f: f.attrs.__delitem__("total_steps"), "damaged dataset header"),
        (lambda f: f.attrs.__setitem__("total_steps", 14), None),  # found once the episodes are read
    ],
)
def test_reading_refuses_a_header_that_does_not_match(tmp_path, panda_config, make_episode, change, message):
    path = _changed_dataset(tmp_path, panda_config, make_episode, change)
    if message is None:
        assert read_header(path).total_steps == 14
        with pytest.raises(DatasetError, match="the header counts 14 steps, the episodes hold 15"):
            load_episodes(path)
    else:
        with pytest.raises(DatasetError, match=message):
            read_header(path)
