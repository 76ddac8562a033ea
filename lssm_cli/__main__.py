"""``python -m lssm_cli`` runs the ``lssm`` command line."""

from lssm_cli.cli.main import run

run()
