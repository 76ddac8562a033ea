"""Table A.3's presets for the time-varying suite tasks and Table A.2's for the maze resolve for
every model kind."""

import pytest

from lssm_cli.config.presets import TIME_VARYING_SIZES
from lssm_cli.models.settings import FitConfig


@pytest.mark.parametrize("env, z, s", [("pendulum-tv", 16, 32), ("reacher-tv", 16, 32), ("cheetah-tv", 32, 64)])
def test_table_a3_presets(env, z, s):
    assert TIME_VARYING_SIZES[env] == (z, s)
    params, train = FitConfig(model="slds-dvbf", preset=env).resolve()
    assert (params.z_dim, params.s_dim, params.beta, params.mixing) == (z, s, 0.1, "sigmoid")
    assert (params.hidden, params.lstm_hidden, params.blocks) == (256, 256, 2)  # A.1.2's networks
    assert (train.batch_size, train.lr, train.lr_decay_steps) == (256, 5e-4, 2000)
    for kind in ("dvbf-fusion", "rssm", "lstm"):  # the baselines take the same preset name
        baseline, _ = FitConfig(model=kind, preset=env).resolve()
        assert getattr(baseline, "z_dim", z) == z
    over, _ = FitConfig(model="slds-dvbf", preset=env, params={"z_dim": 4}).resolve()
    assert over.z_dim == 4 and over.s_dim == s  # overrides still win


def test_table_a2_maze_preset():
    params, train = FitConfig(model="slds-dvbf", preset="maze-3ball").resolve()
    assert (params.z_dim, params.s_dim, params.beta, params.mixing) == (32, 16, 0.1, "sigmoid")
    assert (params.temp_posterior, params.temp_prior, params.temp_anneal_steps, params.temp_anneal_rate) == (0.75, 2.0, 100, 0.97)
    assert (params.s_meas, params.init_steps, params.hidden) == ("backward", 3, 256)
    assert (train.batch_size, train.min_window, train.max_window) == (256, 20, 20)
    for kind in ("dvbf-fusion", "rssm"):
        assert FitConfig(model=kind, preset="maze-3ball").resolve()[0].z_dim == 32
