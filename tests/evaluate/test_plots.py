"""Plots say what they show: axis labels and legend entries, read off the matplotlib figures."""

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from lssm_cli.evaluate.model_eval import PredictionExample  # noqa: E402
from lssm_cli.evaluate.plots import prediction_figure  # noqa: E402
from lssm_cli.evaluate.policy_plots import flight_error_figure, trajectory_figure, trajectory_streams  # noqa: E402


def _legend(ax):
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_prediction_plot_labels_its_axes_and_the_shaded_band():
    rng = np.random.default_rng(0)
    ex = PredictionExample(episode=1, start=3, filter_steps=4, x=rng.random((10, 3)), filtered=rng.random((4, 3)),
                           mean=rng.random((6, 3)), std=np.full((6, 3), 0.1), labels=["a[0]", "a[1]", "b[x]"])
    fig = prediction_figure(ex, control_period=0.1)
    axes = [ax for ax in fig.axes if ax.axison]
    assert _legend(axes[0]) == ["data", "filtered", "prediction (mean)", "prediction ± 1 std", "end of filtering"]
    assert axes[0].get_ylabel() == "normalised value" and axes[-1].get_xlabel() == "time [s]"
    assert [ax.get_title() for ax in axes] == ex.labels


def test_trajectory_panels_are_named_by_axis_with_units(panda_config, make_episode):
    ep = make_episode(panda_config, 5, np.random.default_rng(0))
    assert trajectory_streams(ep) == ("ee_position", "goal_position")
    fig = trajectory_figure(ep, 0, "ee_position", "goal_position", robot=panda_config)
    assert [ax.get_title() for ax in fig.axes] == ["x", "y", "z"]
    assert [ax.get_ylabel() for ax in fig.axes] == ["x [m]", "y [m]", "z [m]"]
    assert fig.axes[0].get_xlabel() == "time [s]" and _legend(fig.axes[0]) == ["ee_position", "goal_position"]


def test_flight_error_plot_explains_lines_band_and_radius():
    t = np.arange(1, 41) * 0.072
    flights = [{"time": t, "position_error": np.linspace(1.0, 0.1, 40), "success_index": 10},
               {"time": t, "position_error": np.linspace(1.2, 0.05, 40), "success_index": 12},
               {"time": t, "position_error": np.full(40, 0.9), "success_index": -1}]
    fig = flight_error_figure(flights, radius_m=0.3)
    (ax,) = fig.axes
    assert _legend(ax) == ["each flight", "mean of 2 successful", "± 1 std of the successful", "success radius (30 cm)"]
    assert ax.get_ylabel() == "position error [cm]"
