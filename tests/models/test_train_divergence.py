"""A loss that goes non-finite: the error says why and what checkpoint of the fit exists."""

import pytest
import torch

from lssm_cli.errors import LssmError
from lssm_cli.models import train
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


def test_a_non_finite_batch_is_blamed_on_the_data(tmp_path, write_dataset):
    """Data that came in finite but turn non-finite as normalised (here: set so in memory)."""
    import numpy as np

    from lssm_cli.data.sequences import Sequences

    path = write_dataset(tmp_path / "d.h5", episodes=4, env_id="e")
    data = Sequences.from_datasets([path])
    for x in data.x:
        x[:, 0] = np.inf
    with pytest.raises(LssmError) as e:
        fit([path], tmp_path / "m.ckpt", FitConfig(), steps=5, seed=0, data=data)
    assert str(e.value).startswith("loss became nan at step 0: the training batch holds non-finite values (the data as normalised); "
                                   "no checkpoint was written"), str(e.value)
    assert "try a lower" not in str(e.value) and not (tmp_path / "m.ckpt").exists()
