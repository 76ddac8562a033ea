"""Shared CLI plumbing: one-line errors, JSON output, quiet-when-piped progress."""

from __future__ import annotations

import functools
import json
import os
import signal
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from lssm_cli.errors import LssmError, UsageError

F = TypeVar("F", bound=Callable[..., Any])

stderr = Console(stderr=True, highlight=False)


def fail(message: str, code: int) -> None:
    """Print ``error: message`` on one line to stderr and exit with ``code``."""
    first = " ".join(str(message).split())
    typer.echo(f"error: {first}", err=True)
    raise typer.Exit(code)


class _Terminated(Exception):
    pass


def _on_sigterm(signum, frame):  # noqa: ARG001
    raise _Terminated()


def handle_errors(fn: F) -> F:
    """Turn library errors into one-line messages and exit codes (2 usage, 1 failure).

    SIGTERM and Ctrl-C stop the command cleanly (data already committed stays). Set
    ``LSSM_DEBUG=1`` to see tracebacks of unexpected errors.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        previous = signal.getsignal(signal.SIGTERM)
        try:
            signal.signal(signal.SIGTERM, _on_sigterm)
        except ValueError:  # not the main thread
            previous = None
        try:
            return fn(*args, **kwargs)
        except LssmError as e:
            fail(str(e), e.exit_code)
        except (KeyboardInterrupt, _Terminated):
            fail("interrupted; everything committed before the interrupt is kept", 130)
        except typer.Exit:
            raise
        except Exception as e:  # noqa: BLE001
            if os.environ.get("LSSM_DEBUG"):
                raise
            fail(f"internal error: {type(e).__name__}: {e} (rerun with LSSM_DEBUG=1 for a traceback)", 1)
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)

    return wrapper  # type: ignore[return-value]


def print_json(data: Any) -> None:
    """Machine output: one JSON document on stdout."""
    sys.stdout.write(json.dumps(data, indent=2, sort_keys=False, default=_json_default) + "\n")
    sys.stdout.flush()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def progress(quiet: bool = False) -> Progress:
    """A rich progress bar on stderr, disabled when stderr is not a terminal."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=stderr,
        disable=quiet or not sys.stderr.isatty(),
        transient=False,
    )


def parse_values(items: list[str] | None, what: str) -> dict[str, Any]:
    """``parse_assignments`` with values parsed as JSON where they parse (``3``, ``[32, 32]``,
    ``true``), kept as strings otherwise."""
    out: dict[str, Any] = {}
    for key, raw in parse_assignments(items, what).items():
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def parse_assignments(items: list[str] | None, what: str) -> dict[str, str]:
    """``["k=v", ...]`` to a dict; a malformed item is a usage error."""
    out: dict[str, str] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"{what} must look like KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out
