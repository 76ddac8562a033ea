"""Exploration via empowerment gain in discrete grid worlds (thesis chapter 4).

``grid`` parses layouts and samples the real environment, ``model`` is the Dirichlet forward
model and the closed-form KL, ``empowerment`` the batched Blahut-Arimoto over T-step
channels, ``explorers`` the criteria (EG, its action-sequence variant, IG, novelty,
surprise), ``run`` the exploration loop with its crash-safe HDF5 record, ``plots`` the
visitation heatmaps.
"""

from lssm_cli.explore.empowerment import blahut_arimoto, empowerment_map, t_step_channels
from lssm_cli.explore.explorers import CRITERIA, make_explorer
from lssm_cli.explore.grid import GridEnv, GridWorld, load_grid, parse_grid
from lssm_cli.explore.model import DirichletModel, dirichlet_kl, expected_information_gain
from lssm_cli.explore.run import ExplorationRun, ExploreConfig, summarise

__all__ = [
    "CRITERIA",
    "DirichletModel",
    "ExplorationRun",
    "ExploreConfig",
    "GridEnv",
    "GridWorld",
    "blahut_arimoto",
    "dirichlet_kl",
    "empowerment_map",
    "expected_information_gain",
    "load_grid",
    "make_explorer",
    "parse_grid",
    "summarise",
    "t_step_channels",
]
