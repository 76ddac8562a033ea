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


def rosbags(what: str = "reading bags"):
    """The ``rosbags`` package (the ``import`` extra)."""
    try:
        import rosbags.highlevel  # noqa: F401
        import rosbags.typesys  # noqa: F401
    except ImportError:
        raise MissingExtraError(what, "import") from None
    import rosbags as module

    return module


def parquet(what: str = "reading LeRobot datasets"):
    """``pyarrow.parquet`` (the ``import`` extra)."""
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise MissingExtraError(what, "import") from None
    return pq
