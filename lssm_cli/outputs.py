"""Where commands write: checks on output paths, one lock per output, the metrics log.

Every command checks each output with ``check_output`` before reading or computing
anything, holds ``output_lock`` on it from before its first read to its last write, and
appends metrics through ``MetricsLog``. The library raises; the CLI prints.
"""

from __future__ import annotations

import fcntl
import functools
import glob
import inspect
import json
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal, Optional, TypeVar

from lssm_cli.errors import LssmError, OutputExistsError, OutputLockedError, UsageError

F = TypeVar("F", bound=Callable[..., Any])

Mode = Literal["create", "overwrite", "update"]
"""``create``: an existing output is refused; ``overwrite``: it is replaced; ``update``: it
is read and extended (``--append``, ``--resume``, a run folder), created when missing."""


def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether ``a`` and ``b`` name one file (device and inode); False where either is missing."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _inside(inner: Path, folder: Path) -> bool:
    return Path(os.path.realpath(inner)).is_relative_to(os.path.realpath(folder))


def check_output(
    path: str | Path,
    inputs: Iterable[Optional[str | Path]] = (),
    mode: Mode = "create",
    *,
    what: str = "file",
    hint: str = "pass --overwrite",
    directory: bool = False,
    parents: bool = False,
) -> Path:
    """Usage errors for an output before any work is done; creates and changes nothing.

    Refused whatever ``mode`` says: an output that is one of ``inputs`` (the same file, by
    device and inode, so hard links and symlinks count), and a ``directory`` output to
    be overwritten that holds an input. Then: a file output that is a directory or not a
    regular file, a directory output that is not a directory, a missing or unwritable
    parent directory, an existing output with ``mode="create"`` (``OutputExistsError``,
    the message ending in ``hint``) and an unwritable file with ``mode="overwrite"``.

    Args:
        path: the output.
        inputs: the files and directories the command reads (None entries are skipped).
        mode: see ``Mode``.
        what: what the output is, for messages (``checkpoint``, ``dataset``).
        hint: how to get past an existing output, for messages.
        directory: the output is a directory (a run folder, plots, an export).
        parents: missing parent directories will be created: the nearest existing one
            must be a writable directory.
    """
    path = Path(path)
    for inp in (Path(p) for p in inputs if p is not None):
        if same_file(path, inp):
            raise UsageError(f"{path}: is also an input of this command ({inp}); write the output elsewhere")
        if directory and mode == "overwrite" and path.is_dir() and inp.exists() and _inside(inp, path):
            raise UsageError(f"{path}: holds an input of this command ({inp}); write the output elsewhere")
    if directory:
        if path.exists() and not path.is_dir():
            raise UsageError(f"{path}: is a file, not a directory" if path.is_file() else f"{path}: exists and is not a directory")
    elif path.is_dir():
        raise UsageError(f"{path}: is a directory; give a file name for the {what}")
    elif path.exists() and not path.is_file():
        raise UsageError(f"{path}: not a regular file; give a file name for the {what}")
    parent = path.parent if str(path.parent) else Path(".")
    while parents and not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"{path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"{path}: directory {parent} is not writable")
    if path.exists():
        if mode == "create":
            raise OutputExistsError(f"{path}: already exists; {hint}")
        if mode == "overwrite" and not directory and not os.access(path, os.W_OK):
            raise UsageError(f"{path}: file is not writable")
    return path


_held: dict[str, list[int]] = {}  # real path -> [lock fd, nesting depth] of the locks this process holds


def lock_file(path: str | Path) -> Path:
    """The sidecar file ``output_lock`` locks: ``.NAME.lock`` beside the output's real path."""
    real = Path(os.path.realpath(path))
    return real.parent / f".{real.name}.lock"


@contextmanager
def output_lock(path: str | Path, wait: bool = False, reentrant: bool = True) -> Iterator[None]:
    """Hold an exclusive lock on the output ``path`` (``flock`` on ``lock_file(path)``).

    A second process asking for it fails at once with ``OutputLockedError`` ("another lssm
    process is writing PATH"), or with ``wait`` blocks until it is free. Nested calls in one
    process for the same output are free, unless ``reentrant`` is False (a writer that must
    be the only one, in this process too: it is refused like a second process). The lock file is removed on release; one left by
    a killed process blocks nothing (the kernel drops the lock with the process).
    """
    key = os.path.realpath(path)
    if key in _held and not reentrant:
        raise OutputLockedError(f"another lssm process is writing {path}")
    if key in _held:
        _held[key][1] += 1
        try:
            yield
        finally:
            _held[key][1] -= 1
        return
    lockfile = lock_file(path)
    fd = _acquire(lockfile, Path(path), wait)
    _held[key] = [fd, 1]
    try:
        yield
    finally:
        del _held[key]
        try:
            lockfile.unlink(missing_ok=True)
        finally:
            os.close(fd)


def locks_output(argument: str, when: Callable[[], bool] | None = None) -> Callable[[F], F]:
    """Decorator: the function runs holding ``output_lock`` on its parameter ``argument``
    (a path), from before its first read to its last write; with ``when``, only where
    ``when()`` is true (the process that writes, e.g. rank 0 of a distributed fit)."""

    def decorate(fn: F) -> F:
        signature = inspect.signature(fn)

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            if when is not None and not when():
                return fn(*args, **kwargs)
            with output_lock(signature.bind(*args, **kwargs).arguments[argument]):
                return fn(*args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return decorate


def _acquire(lockfile: Path, path: Path, wait: bool) -> int:
    while True:
        try:
            fd = os.open(lockfile, os.O_CREAT | os.O_RDWR, 0o644)
        except OSError as e:
            raise LssmError(f"{path}: cannot write here: {e.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputLockedError(f"another lssm process is writing {path}") from None
        # The holder before us unlinks the file on release: a lock on an unlinked (or
        # replaced) file guards nothing, so lock whatever is at the name now.
        try:
            st, now = os.fstat(fd), os.stat(lockfile)
            if (st.st_dev, st.st_ino) == (now.st_dev, now.st_ino):
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)


class MetricsLog:
    """``metrics.jsonl``: one JSON record per line, appended, shared by the writers of a
    folder (each record names its ``checkpoint``; ``lssm train``'s cycle records carry
    ``cycle``). Appends and rewrites hold ``output_lock(path, wait=True)``."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def append(self, record: dict[str, Any]) -> None:
        """Add ``record`` as one line (after a newline, if a killed writer left a cut line)."""
        line = json.dumps(record) + "\n"
        with output_lock(self.path, wait=True), open(self.path, "ab+") as f:  # writes go to the end
            end = f.seek(0, os.SEEK_END)
            if end:
                f.seek(end - 1)
                line = line if f.read(1) == b"\n" else "\n" + line
            f.write(line.encode())

    def records(self) -> list[dict[str, Any]]:
        """The records of the file, oldest first (lines that are not records, such as one cut
        by a killed writer, skipped); none when the file is missing."""
        try:
            lines = self.path.read_text().splitlines()
        except FileNotFoundError:
            return []
        out = []
        for line in lines:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(record, dict):
                out.append(record)
        return out

    def drop(self, stale: Callable[[dict[str, Any]], bool]) -> int:
        """Remove the records for which ``stale`` is true and a last line cut by a killed
        writer (other lines that are not records stay), by an atomic rename of the
        rewritten file; returns how many lines went."""
        with output_lock(self.path, wait=True):
            try:
                lines = self.path.read_text().splitlines(keepends=True)
            except FileNotFoundError:
                return 0
            keep = [ln for ln in lines if not _is_stale(ln, stale)]
            if keep and not keep[-1].endswith("\n"):  # appends hold the lock: its writer is dead
                keep.pop()
            if len(keep) == len(lines):
                return 0
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            try:
                tmp.write_text("".join(keep))
                os.replace(tmp, self.path)
            finally:
                tmp.unlink(missing_ok=True)
            return len(lines) - len(keep)

    def drop_steps_after(self, checkpoint: str, step: int) -> int:
        """Drop the records of ``checkpoint`` (a file name) logged after ``step``: a fit
        that starts (or resumes) at ``step`` logs them again."""
        return self.drop(lambda r: r.get("checkpoint") == checkpoint and isinstance(r.get("step"), int) and r["step"] > step)


def _is_stale(line: str, stale: Callable[[dict[str, Any]], bool]) -> bool:
    try:
        record = json.loads(line)
    except json.JSONDecodeError:
        return False
    return isinstance(record, dict) and stale(record)


def remove_stale_temps(path: Path) -> None:
    """Delete temporary files of writers of ``path`` that no longer run (killed mid-save)."""
    for p in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        pid = p.name[len(path.name) + 2 : -4]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            p.unlink(missing_ok=True)
        except PermissionError:
            pass


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` atomically: a temporary file beside it, fsync, then a rename
    over it, so a kill at any moment leaves the previous file or the new one (a symlink at
    ``path`` stays; its target is replaced)."""
    path = Path(os.path.realpath(path))
    remove_stale_temps(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
