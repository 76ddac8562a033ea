"""What every command prints: unwrapped lines off a terminal, --help in click's words, the
exit code of a missing optional extra, the files --plots wrote."""

import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from rich.table import Table
from typer.testing import CliRunner

from lssm_cli.cli.common import SEED_MAX, PlainWhenPiped
from lssm_cli.cli.main import app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_piped_output_is_never_wrapped(tmp_path):
    """A real process with stdout and stderr piped: the result line and the plot list come
    out whole, however long (rich wraps at 80 columns off a terminal by default)."""
    pytest.importorskip("matplotlib")
    plots = tmp_path / ("a-directory-name-long-enough-to-push-every-plot-path-past-eighty-columns" * 2)
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("COLUMNS", None)
    r = subprocess.run([sys.executable, "-m", "lssm_cli", "evaluate", "random", "--env", "point-mass", "--episodes", "2",
                        "--seed", str(SEED_MAX), "--plots", str(plots)], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 1 and len(lines[0]) > 100 and lines[0].endswith("%")
    assert f"(seed {SEED_MAX})" in lines[0]
    written = [line.strip() for line in r.stderr.splitlines()[1:]]
    assert written == [str(plots / f"trajectory_{i}.png") for i in range(2)]
    assert all(Path(p).is_file() for p in written)


def test_tables_are_not_truncated_off_a_terminal():
    buf = io.StringIO()
    out = PlainWhenPiped(file=buf)
    t = Table()
    for name in ("first column", "second column"):
        t.add_column(name)
    t.add_row("x" * 150, "the end of the row")
    out.print(t)
    out.print("y" * 150)
    text = buf.getvalue()
    assert "x" * 150 in text and "the end of the row" in text and "…" not in text
    assert "y" * 150 + "\n" in text


def _help_texts():
    command = typer.main.get_command(app)
    yield "lssm", runner.invoke(app, ["--help"], env={"COLUMNS": "200"}).output
    for name in command.commands:
        yield name, runner.invoke(app, [name, "--help"], env={"COLUMNS": "200"}).output


@pytest.mark.parametrize("name, text", list(_help_texts()))
def test_help_names_types_as_click_does(name, text):
    """No Python type names as metavars, no flag with a type, no text eaten as markup."""
    assert "Usage:" in text, text
    for bad in ("<list", "<int", "<bool", "<float", "<str", "<path"):
        assert bad not in text, f"lssm {name} --help shows {bad!r}"
    assert not re.search(r" \.(?!\.)", text), f"lssm {name} --help has a space before a full stop (markup eaten?)"


def test_help_shows_defaults_and_proper_metavars():
    fit = invoke("fit-model", "--help").output
    assert "[default: (1000)]" in " ".join(fit.split())
    train = " ".join(invoke("train", "--help").output.split())
    assert "[default: (60000" in train and "[default: (0)]" in train
    collect = invoke("collect", "--help").output
    assert "INTEGER" in collect and "PATH" in collect and "TEXT..." in collect


def test_a_missing_extra_exits_1_naming_it(tmp_path, monkeypatch, write_dataset):
    """export-minari and fit-policy --algo sac follow one rule (the environment lacks
    something: exit 1), with the pip command that installs it."""
    data = write_dataset(tmp_path / "d.h5", episodes=1)
    monkeypatch.setitem(sys.modules, "minari", None)
    r = invoke("export-minari", data, tmp_path / "m")
    assert r.exit_code == 1 and "pip install 'lssm[minari]'" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "m").exists()
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    r = invoke("fit-policy", "--algo", "sac", "--env", "point-mass", "--out", tmp_path / "sac", "--env-steps", 10)
    assert r.exit_code == 1 and "pip install 'lssm[sac]'" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "sac").exists()


def test_evaluate_policy_plots_lists_what_it_wrote(tmp_path):
    pytest.importorskip("matplotlib")
    r = invoke("evaluate", "random", "--env", "point-mass", "--episodes", 2, "--plots", tmp_path / "p", "--json")
    assert r.exit_code == 0, r.output
    listed = json.loads(r.stdout)["plots"]
    assert listed and sorted(listed) == sorted(str(p) for p in (tmp_path / "p").iterdir())
    assert all(p in r.stderr for p in listed)


def test_plots_naming_a_file_is_a_usage_error(tmp_path):
    f = tmp_path / "f.png"
    f.write_bytes(b"keep")
    r = invoke("evaluate", "random", "--env", "point-mass", "--episodes", 1, "--plots", f)
    assert r.exit_code == 2 and "not a directory" in r.output and f.read_bytes() == b"keep"


@pytest.mark.parametrize("args", [
    ["collect", "--env", "point-mass", "-n", 1, "--seed", 2**64],
    ["collect", "--env", "point-mass", "-n", 1, "--workers", 10**6],
    ["explore", "--env", ROOT / "examples" / "grids" / "chain.txt", "--steps", 10**14],
    ["evaluate", "random", "--env", "point-mass", "--samples", 10**9],
    ["fit-model", "x.h5", "--steps", 10**30],
    ["train", "--env-steps", -5],
])
def test_absurd_numbers_are_usage_errors(tmp_path, args):
    r = invoke(*args, "--out", tmp_path / "o") if args[0] in ("collect", "explore", "fit-model", "train") else invoke(*args)
    assert r.exit_code == 2 and r.output.startswith("error: Invalid value for") and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
