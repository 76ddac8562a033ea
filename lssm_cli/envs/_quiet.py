"""Import pybullet without the C-level "pybullet build time" banner it writes to stderr."""

from __future__ import annotations

import os
import sys


def import_pybullet():
    """``import pybullet`` with file descriptor 2 pointed at /dev/null meanwhile."""
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return pybullet
