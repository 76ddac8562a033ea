"""The ``lssm`` Typer app: one subcommand per pipeline stage."""

from __future__ import annotations

import sys
from typing import Optional

import typer
from typer.core import TyperGroup

from lssm_cli import __version__

# Typer re-exports click's BadParameter (vendored click in typer >= 0.2x, click before):
# its bases are the UsageError and ClickException classes the parser raises.
_UsageError = typer.BadParameter.__mro__[1]
_ClickException = _UsageError.__mro__[1]


class _OneLineErrors(TyperGroup):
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
from lssm_cli.cli import fit_model as _fit_model  # noqa: E402
from lssm_cli.cli import fit_policy as _fit_policy  # noqa: E402
from lssm_cli.cli import info as _info  # noqa: E402
from lssm_cli.cli import train as _train  # noqa: E402

app.command("collect")(_collect.collect)
app.command("fit-model")(_fit_model.fit_model)
app.command("fit-policy")(_fit_policy.fit_policy)
app.command("evaluate")(_evaluate.evaluate)
app.command("explore")(_explore.explore)
app.command("train")(_train.train)
app.command("info")(_info.info)
app.command("export-minari")(_export.export_minari)


def run() -> None:
    """Console-script entry point."""
    app()
