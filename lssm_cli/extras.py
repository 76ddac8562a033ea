"""Optional dependencies (the pip extras of ``pyproject.toml``), imported where a command
needs them, with one line naming the extra when one is missing."""

from __future__ import annotations

from lssm_cli.errors import MissingExtraError


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (the ``plots`` extra)."""
    try:
        import matplotlib
    except ImportError:
        raise MissingExtraError("--plots", "plots") from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt
