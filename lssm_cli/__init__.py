"""lssm: latent state-space models for control (Becker-Ehmck, 2022).

Importing the package registers its gymnasium environments (``lssm/PandaReach-v0``).
"""

from lssm_cli._version import __version__  # noqa: F401

from lssm_cli import envs as _envs  # noqa: E402,F401  (registers gymnasium ids)
