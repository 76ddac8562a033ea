"""The import contract of docs/architecture.md (``[tool.importlinter]`` in pyproject.toml):
layers import only downwards, no cycles inside a package, models build no envs, the
library does not use the CLI's tools."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

try:  # the contract must not switch itself off: a missing checker fails the run
    import importlinter  # noqa: F401
except ImportError:
    pytest.fail("tests/test_architecture.py needs import-linter (the dev extra: pip install -e '.[dev]')", pytrace=False)

ROOT = Path(__file__).resolve().parents[1]
LINT = "from importlinter.cli import lint_imports; raise SystemExit(lint_imports(no_cache=True, no_logo=True))"


def lint(root: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` on the ``lssm_cli`` package under ``root`` with its pyproject.toml."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([sys.executable, "-c", LINT], cwd=root, env=env, capture_output=True, text=True, timeout=120)


def test_the_package_keeps_its_import_contract():
    r = lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "4 kept, 0 broken" in r.stdout


PLANTED = [  # (module, import planted in it, the line the contract breaks with)
    ("data/store.py", "from lssm_cli.run import collect", "lssm_cli.data is not allowed to import lssm_cli.run"),
    ("config/robot.py", "import lssm_cli.data.multirate", "lssm_cli.config is not allowed to import lssm_cli.data"),
    ("evaluate/plots.py", "import lssm_cli.explore.grid", "lssm_cli.evaluate is not allowed to import lssm_cli.explore"),
    ("control/scripted.py", "import lssm_cli.control.runtime", "No cycles are allowed in lssm_cli.control"),
    ("models/train.py", "import lssm_cli.envs", "lssm_cli.models is not allowed to import lssm_cli.envs"),
    ("envs/point_mass.py", "import rich", "lssm_cli.envs is not allowed to import rich"),
]


def test_the_contract_refuses_upward_imports_cycles_and_the_cli_tools(tmp_path):
    shutil.copytree(ROOT / "lssm_cli", tmp_path / "lssm_cli", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    for module, line, _ in PLANTED:
        with open(tmp_path / "lssm_cli" / module, "a") as f:
            f.write(f"\n{line}  # planted by the test\n")
    r = lint(tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "0 kept, 4 broken" in r.stdout, r.stdout
    for _, _, broken in PLANTED:
        assert broken in r.stdout, r.stdout
