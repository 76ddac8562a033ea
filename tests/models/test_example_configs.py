from pathlib import Path

import pytest

from lssm_cli.config.loader import load_model
from lssm_cli.models.train import FitConfig, build_model

EXAMPLES = sorted((Path(__file__).resolve().parents[2] / "examples" / "models").glob("*.yaml"))


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_model_configs_build(path):
    config = load_model(FitConfig, path)
    model = build_model(config, obs_dim=16, act_dim=7, goal_dim=9)
    assert model.state_dim > 0


def test_thesis_panda_sizes():
    config = load_model(FitConfig, [p for p in EXAMPLES if p.name == "slds-dvbf-thesis-panda.yaml"][0])
    params, train = config.resolve()
    assert (params.z_dim, params.s_dim, params.num_systems, train.batch_size, train.lr) == (64, 64, 64, 256, 3e-4)
