"""The ``lssm`` Typer app: one subcommand per pipeline stage."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional, get_args

import typer
from typer.core import TyperCommand, TyperGroup

from lssm_cli import __version__

# Typer re-exports click's BadParameter (vendored click in typer >= 0.2x, click before):
# its bases are the UsageError and ClickException classes the parser raises.
_UsageError = typer.BadParameter.__mro__[1]
_ClickException = _UsageError.__mro__[1]


_METAVARS = {int: "INTEGER", float: "FLOAT", str: "TEXT", Path: "PATH", bool: "BOOLEAN"}


def plain_metavar(param) -> Optional[str]:
    """click's names for a parameter's values in --help (INTEGER, PATH, TEXT, ``...`` when
    repeatable; nothing for flags) where typer would print Python type names (``<int
    range>``, ``<list[str]>``, ``<bool>``); None where the parameter says it itself."""
    desc = getattr(param, "type_descriptor", None)  # typer >= 0.2x; older typer prints click's names
    if desc is None:
        return None
    if getattr(param, "is_bool_flag", False):
        return ""
    element = get_args(desc.annotation)[0] if desc.is_list else desc.annotation
    name = _METAVARS.get(element)
    if name is None:
        return None
    return name + ("..." if desc.is_list else "")


class _PlainMetavarsMixin:
    """--help names value types as click does (see ``plain_metavar``)."""

    def get_params(self, ctx):
        params = super().get_params(ctx)  # with --help, which self.params lacks
        for param in params:
            label = plain_metavar(param)
            if label is None or param.metavar is not None:
                continue
            if param.param_type_name == "option":
                param.metavar = label
            else:  # an argument's metavar is its name in the usage line: keep it, set the type
                param.display_type_rich = lambda ctx, label=label: label
        return params


class _PlainMetavars(_PlainMetavarsMixin, TyperCommand):
    """A subcommand with click's metavars."""


class _OneLineErrors(_PlainMetavarsMixin, TyperGroup):
    """Usage errors print as a single ``error:`` line (exit code 2), never a usage dump."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            rv = super().main(
                args=args, prog_name=prog_name, complete_var=complete_var, standalone_mode=False, **extra
            )
        except _UsageError as e:
            ctx = getattr(e, "ctx", None)
            cmd = ctx.command_path if ctx is not None else "lssm"
            msg = " ".join(e.format_message().split())
            if not msg and ctx is not None:  # no arguments at all: show the help
                typer.echo(ctx.get_help(), err=True)
                sys.exit(2)
            typer.echo(f"error: {msg} (see '{cmd} --help')", err=True)
            sys.exit(2)
        except _ClickException as e:
            typer.echo(f"error: {' '.join(e.format_message().split())}", err=True)
            sys.exit(e.exit_code)
        except typer.Abort:
            typer.echo("error: aborted", err=True)
            sys.exit(130)
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(
    cls=_OneLineErrors,
    name="lssm",
    help=(
        "Learn to control a robot from its own sensor logs with latent state-space models "
        "(Becker-Ehmck, 2022). Data on stdout (--json for machines), messages and progress "
        "on stderr; exit code 0 success, 1 failure, 2 usage error."
    ),
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"lssm {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Optional[bool] = typer.Option(
        None, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """Learn to control a robot from its own sensor logs."""
    from lssm_cli.models import native

    native.on_build(_say)  # a first-use build says so, terminal or not


def _say(message: str) -> None:
    from lssm_cli.cli.common import stderr

    stderr.print(message)


from lssm_cli.cli import collect as _collect  # noqa: E402
from lssm_cli.cli import evaluate as _evaluate  # noqa: E402
from lssm_cli.cli import explore as _explore  # noqa: E402
from lssm_cli.cli import export as _export  # noqa: E402
from lssm_cli.cli import export_policy as _export_policy  # noqa: E402
from lssm_cli.cli import fit_model as _fit_model  # noqa: E402
from lssm_cli.cli import fit_policy as _fit_policy  # noqa: E402
from lssm_cli.cli import import_log as _import_log  # noqa: E402
from lssm_cli.cli import info as _info  # noqa: E402
from lssm_cli.cli import report as _report  # noqa: E402
from lssm_cli.cli import train as _train  # noqa: E402
from lssm_cli.cli import sweep as _sweep  # noqa: E402

app.command("collect", cls=_PlainMetavars)(_collect.collect)
app.command("fit-model", cls=_PlainMetavars)(_fit_model.fit_model)
app.command("fit-policy", cls=_PlainMetavars)(_fit_policy.fit_policy)
app.command("evaluate", cls=_PlainMetavars)(_evaluate.evaluate)
app.command("explore", cls=_PlainMetavars)(_explore.explore)
app.command("train", cls=_PlainMetavars)(_train.train)
app.command("info", cls=_PlainMetavars)(_info.info)
app.command("export-minari", cls=_PlainMetavars)(_export.export_minari)
app.command("import", cls=_PlainMetavars)(_import_log.import_log)
app.command("report", cls=_PlainMetavars)(_report.report)
app.command("export", cls=_PlainMetavars)(_export_policy.export)
app.command("sweep", cls=_PlainMetavars)(_sweep.sweep)


def run() -> None:
    """Console-script entry point."""
    app()
