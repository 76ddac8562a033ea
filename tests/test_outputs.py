"""Output checks, output locks and the metrics log (``lssm_cli/outputs.py``)."""

import json
import os

import pytest

from lssm_cli.errors import OutputExistsError, OutputLockedError, UsageError
from lssm_cli.outputs import MetricsLog, check_output, lock_file, output_lock, write_atomic


def test_an_output_that_is_an_input_is_refused_through_links_whatever_the_mode(tmp_path):
    data = tmp_path / "d.h5"
    data.write_bytes(b"data")
    os.link(data, tmp_path / "hard.h5")
    (tmp_path / "soft.h5").symlink_to(data)
    for out in (data, tmp_path / "hard.h5", tmp_path / "soft.h5"):
        for mode in ("create", "overwrite", "update"):
            with pytest.raises(UsageError, match="is also an input of this command"):
                check_output(out, [None, data], mode)
    assert data.read_bytes() == b"data"
    check_output(tmp_path / "other.h5", [data], "create")  # another name is fine


def test_a_directory_to_overwrite_may_not_hold_an_input(tmp_path):
    folder = tmp_path / "export"
    folder.mkdir()
    (folder / "d.h5").write_bytes(b"data")
    with pytest.raises(UsageError, match="holds an input"):
        check_output(folder, [folder / "d.h5"], "overwrite", directory=True)
    check_output(folder, [folder / "d.h5"], "update", directory=True)  # a run folder may


def test_kinds_of_outputs_refused_up_front(tmp_path):
    (tmp_path / "f").write_text("x")
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(OutputExistsError, match="already exists; pass --resume"):
        check_output(tmp_path / "f", hint="pass --resume")
    with pytest.raises(UsageError, match="is a directory; give a file name for the checkpoint"):
        check_output(tmp_path, what="checkpoint")
    with pytest.raises(UsageError, match="not a regular file"):
        check_output(tmp_path / "fifo", mode="overwrite")
    with pytest.raises(UsageError, match="is a file, not a directory"):
        check_output(tmp_path / "f", mode="update", directory=True)
    with pytest.raises(UsageError, match="does not exist"):
        check_output(tmp_path / "a" / "b" / "plots", mode="update", directory=True)
    check_output(tmp_path / "a" / "b" / "plots", mode="update", directory=True, parents=True)
    assert not (tmp_path / "a").exists()  # checks create nothing


def test_the_lock_refuses_a_second_process_and_is_removed_on_release(tmp_path, lock_holder):
    out = tmp_path / "m.ckpt"
    holder = lock_holder(out)
    with pytest.raises(OutputLockedError, match=f"another lssm process is writing {out}"):
        with output_lock(out):
            pass
    assert lock_file(out).exists()
    holder.kill()  # SIGKILL: the kernel drops the lock, the stale file blocks nothing
    holder.wait()
    with output_lock(out):
        with output_lock(out):  # nested in one process: free
            assert lock_file(out).exists()
        assert lock_file(out).exists()
    assert not lock_file(out).exists()


def test_the_lock_follows_symlinks(tmp_path, lock_holder):
    (tmp_path / "real.ckpt").write_bytes(b"")
    (tmp_path / "link.ckpt").symlink_to(tmp_path / "real.ckpt")
    lock_holder(tmp_path / "real.ckpt")
    with pytest.raises(OutputLockedError):
        with output_lock(tmp_path / "link.ckpt"):
            pass


def test_metrics_log_drops_only_the_records_asked_for(tmp_path):
    log = MetricsLog(tmp_path / "metrics.jsonl")
    for step in (5, 10, 15):
        log.append({"checkpoint": "m.ckpt", "step": step})
        log.append({"checkpoint": "p.ckpt", "step": step})
    log.append({"cycle": 0, "env_steps": 100})
    with open(log.path, "a") as f:
        f.write("not a record\n")  # stays
    before = os.stat(log.path).st_ino
    assert log.drop_steps_after("m.ckpt", 15) == 0 and os.stat(log.path).st_ino == before  # nothing rewritten
    with open(log.path, "a") as f:
        f.write('{"checkpoint": "m.ckpt", "st')  # cut by a kill
    assert log.drop_steps_after("m.ckpt", 5) == 3
    lines = log.path.read_text().splitlines()
    records = [json.loads(x) for x in lines[:-1]]
    assert [(r.get("checkpoint"), r.get("step")) for r in records] == [
        ("m.ckpt", 5), ("p.ckpt", 5), ("p.ckpt", 10), ("p.ckpt", 15), (None, None)]
    assert lines[-1] == "not a record"
    with open(log.path, "a") as f:
        f.write('{"checkpoint": "m.ckpt", "st')  # cut again
    log.append({"checkpoint": "m.ckpt", "step": 10})  # on a line of its own
    assert json.loads(log.path.read_text().splitlines()[-1]) == {"checkpoint": "m.ckpt", "step": 10}
    assert not list(tmp_path.glob(".*"))  # no temporary or lock file left


def test_write_atomic_replaces_the_target_of_a_link_and_leaves_no_temporary(tmp_path):
    from lssm_cli.outputs import write_atomic

    target = tmp_path / "page.html"
    target.write_text("old")
    (tmp_path / "link.html").symlink_to(target)
    write_atomic(tmp_path / "link.html", "new")
    assert target.read_text() == "new" and (tmp_path / "link.html").is_symlink()
    write_atomic(tmp_path / "bytes.bin", b"\x00\x01")
    assert (tmp_path / "bytes.bin").read_bytes() == b"\x00\x01"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bytes.bin", "link.html", "page.html"]


def test_metrics_log_records_skip_lines_that_are_not_records(tmp_path):
    log = MetricsLog(tmp_path / "metrics.jsonl")
    assert log.records() == []
    log.append({"step": 1})
    with open(log.path, "a") as f:
        f.write('[1, 2]\nnot json\n{"step": 2')  # not a record, garbage, a line cut by a kill
    log.append({"step": 3})
    assert log.records() == [{"step": 1}, {"step": 3}]


def test_a_dead_writers_temporary_is_removed_by_the_next_save_a_live_ones_kept(tmp_path):
    """A run SIGKILLed mid-save leaves ``.NAME.PID.tmp``; the next atomic write of NAME (any
    of write_atomic, checkpoints, exploration runs) removes it when PID no longer runs."""
    import subprocess
    import sys

    from lssm_cli.explore.grid import load_grid
    from lssm_cli.explore.run import ExplorationRun, ExploreConfig
    from tests.conftest import EXAMPLES

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    for name in ("state.json", "e.h5"):
        (tmp_path / f".{name}.{pid}.tmp").write_bytes(b"half")
        (tmp_path / f".{name}.{os.getppid()}.tmp").write_bytes(b"a live writer's")
    write_atomic(tmp_path / "state.json", "{}")
    run = ExplorationRun(load_grid(EXAMPLES / "grids" / "empty-room.txt"), ExploreConfig(criterion="novelty", steps=3, seed=0))
    run.advance()
    run.save(tmp_path / "e.h5")
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted(["state.json", "e.h5", f".state.json.{os.getppid()}.tmp", f".e.h5.{os.getppid()}.tmp"])
