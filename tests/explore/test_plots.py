"""Visitation heatmaps explain their colours and marks (read off the matplotlib figure)."""

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from lssm_cli.explore.grid import parse_grid  # noqa: E402
from lssm_cli.explore.plots import visits_figure  # noqa: E402
from tests.conftest import EXAMPLES  # noqa: E402


@pytest.mark.parametrize("layout, legend", [("lava.txt", ["start", "wall", "lava"]), ("chain.txt", ["start", "wall"])])
def test_heatmap_has_a_colorbar_label_and_a_legend(layout, legend):
    world = parse_grid((EXAMPLES / "grids" / layout).read_text(), name=layout)
    fig, ax = visits_figure(world, np.arange(world.num_states, dtype=float))
    assert [t.get_text() for t in ax.get_legend().get_texts()] == legend
    (bar,) = [a for a in fig.axes if a is not ax]
    assert bar.get_ylabel() == "visits"
