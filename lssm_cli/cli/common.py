"""Shared CLI plumbing: one-line errors, JSON output, quiet-when-piped progress."""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from enum import Enum
from typing import Any, TypeVar

import annotated_types
import numpy as np
import typer
import yaml
from pydantic.fields import FieldInfo
from rich.console import Console, ConsoleDimensions
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from lssm_cli.data.store import SEED_MAX  # noqa: F401  (re-exported for the commands' --seed bounds)
from lssm_cli.errors import LssmError

F = TypeVar("F", bound=Callable[..., Any])

UNWRAPPED_WIDTH = 100_000

"""Largest --seed: numpy, torch and HDF5 attributes all take it (a larger one overflows)."""

COUNT_MAX = 10**9
"""Largest --episodes / --steps / --env-steps: far beyond any budget, short of overflows."""


class PlainWhenPiped(Console):
    """A rich Console that wraps and truncates only on a terminal: written to a pipe or a
    file, every line comes out whole (text soft-wrapped, tables at their natural width)."""

    @property
    def size(self) -> ConsoleDimensions:
        if self.is_terminal:
            return super().size
        return ConsoleDimensions(UNWRAPPED_WIDTH, super().size.height)

    def print(self, *objects: Any, **kwargs: Any) -> None:
        if not self.is_terminal:
            kwargs.setdefault("soft_wrap", True)
        super().print(*objects, **kwargs)


def console(stderr: bool = False) -> Console:
    """The Console for stdout (data) or stderr (messages); see ``PlainWhenPiped``."""
    return PlainWhenPiped(stderr=stderr, highlight=not stderr)


stderr = console(stderr=True)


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
    """Machine output: one JSON document on stdout; NaN and infinities become ``null`` (JSON
    has no such numbers)."""
    text = json.dumps(_finite(data), indent=2, sort_keys=False, default=_json_default, allow_nan=False)
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def _finite(o: Any) -> Any:
    """``o`` with numpy values as Python ones and non-finite floats as None, recursively."""
    if isinstance(o, (np.generic, np.ndarray)):
        o = o.tolist()
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def _json_default(o: Any) -> Any:
    return str(o)


class BadSample(str, Enum):
    """What to do with dataset episodes holding NaN or infinite values."""

    error = "error"
    drop = "drop"


def on_bad_sample_option() -> Any:
    """``--on-bad-sample`` for commands that read datasets to train or evaluate on."""
    return typer.Option(
        BadSample.error, "--on-bad-sample", case_sensitive=False,
        help="Episodes holding NaN or infinite values: error (stop, naming episode, field and step) "
             "or drop (leave them out; the count goes to stderr and the --json output).",
    )


def report_dropped(dropped: int) -> None:
    """Say on stderr how many episodes ``--on-bad-sample drop`` left out."""
    if dropped:
        stderr.print(f"dropped {dropped} episode{'s' if dropped != 1 else ''} holding NaN or infinite values")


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


def report_plots(paths: list[str]) -> None:
    """Say on stderr which plot files were written, one per line."""
    if not paths:
        stderr.print("wrote no plots (nothing to draw)")
        return
    stderr.print(f"wrote {len(paths)} plot{'s' if len(paths) != 1 else ''}:" + "".join(f"\n  {p}" for p in paths))


class StepRate:
    """Steps per second since the first step reported, so setup (reading data, a first-use
    build) stays out of it: ``rate(step)`` records ``step`` and gives e.g. ``"52.3 steps/s"``
    ("" before a second step)."""

    def __init__(self) -> None:
        self.first: tuple[float, int] | None = None

    def __call__(self, step: int) -> str:
        now = time.perf_counter()
        if self.first is None:
            self.first = (now, step)
        t, s = self.first
        return f"{(step - s) / max(now - t, 1e-9):.1f} steps/s" if step > s else ""


def set_option(examples: str) -> Any:
    """``--set section.field=value``, the one override syntax of every command."""
    return typer.Option(
        None, "--set", metavar="SECTION.FIELD=VALUE",
        help=f"Override a setting, repeatable: {examples}. Lists and dicts as JSON ([64, 64]); "
             "--print-config shows every setting.",
    )


def print_config_option() -> Any:
    """``--print-config``: show the resolved settings and exit without running."""
    return typer.Option(
        False, "--print-config", help="Print the resolved settings (YAML; JSON with --json) and exit without running."
    )


def field_option(field: FieldInfo, *decls: str, note: str = "", **kwargs: Any) -> Any:
    """A Typer option for a config field: its help is the field's description (and
    ``note``), the default shown is the field's, and its bounds are the field's. The value
    is None when the option is not given (a flag: the field's default), so that a config
    file or preset keeps its own."""
    help_text = field.description + (f" {note}" if note else "")
    if field.annotation is bool:
        return typer.Option(field.default, *decls, help=help_text, **kwargs)
    for m in field.metadata:
        if isinstance(m, annotated_types.Ge):
            kwargs.setdefault("min", m.ge)
        if isinstance(m, annotated_types.Le):
            kwargs.setdefault("max", m.le)
    kwargs.setdefault("show_default", False if field.default is None else str(field.default))
    return typer.Option(None, *decls, help=help_text, **kwargs)


def warn(message: str) -> None:
    """``warning: message`` on one line to stderr (deprecated spellings)."""
    typer.echo(f"warning: {' '.join(str(message).split())}", err=True)


def print_config(settings: dict[str, Any], json_out: bool = False) -> None:
    """Resolved settings on stdout: YAML, or JSON with ``json_out``."""
    if json_out:
        print_json(settings)
        return
    sys.stdout.write(yaml.safe_dump(_finite(settings), sort_keys=False, default_flow_style=False))
    sys.stdout.flush()
