"""A loss that goes non-finite: the error says why and what checkpoint of the fit exists."""

import pytest
import torch

from lssm_cli.errors import LssmError
from lssm_cli.models import train
from lssm_cli.models.base import Batch
from lssm_cli.models.train import FitConfig, fit

torch.set_num_threads(1)


@pytest.fixture
def diverging(monkeypatch):
    """Models whose loss turns NaN from training step 3 on."""
    build = train.build_model

    def build_diverging(*args):
        model = build(*args)
        loss = model.loss

        def nan_from_3(batch, step):
            value, metrics = loss(batch, step)
            return (value * float("nan") if step >= 3 else value), metrics

        model.loss = nan_from_3
        return model

    monkeypatch.setattr(train, "build_model", build_diverging)


@pytest.mark.parametrize("every, kept", [(2, "the checkpoint at .* keeps step 2"), (50, "no checkpoint was written")])
def test_divergence_names_the_optimisation_and_the_checkpoint_left(tmp_path, write_dataset, diverging, every, kept):
    data = write_dataset(tmp_path / "d.h5", episodes=4, env_id="e")
    out = tmp_path / "m.ckpt"
    cfg = FitConfig(train={"checkpoint_every": every, "log_every": 1})
    with pytest.raises(LssmError, match=f"loss became nan at step 3: the optimisation diverged \\(the data is finite\\); {kept}"):
        fit([data], out, cfg, steps=10, seed=0)
    assert out.exists() == (every == 2)


def test_a_non_finite_batch_is_blamed_on_the_data():
    x = torch.zeros(2, 3, 4)
    x[1, 2, 0] = float("inf")
    batch = Batch(x=x, u=torch.zeros(2, 3, 1), r=torch.zeros(2, 3), g=torch.zeros(2, 3, 0))
    message = train._divergence(float("nan"), 7, batch, "m.ckpt", None)
    assert "training batch holds non-finite values" in message and "no checkpoint was written" in message
