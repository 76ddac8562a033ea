"""``run.evaluation.evaluate``: what `lssm evaluate` decides, as a library call returning a result."""

import pytest
import torch

from lssm_cli.errors import UsageError
from lssm_cli.models.train import FitConfig, fit
from lssm_cli.run.evaluation import EvaluationResult, evaluate, is_scripted

torch.set_num_threads(1)


@pytest.fixture
def loads(monkeypatch):
    """The checkpoint files ``torch.load`` opened."""
    opened, load = [], torch.load

    def counting(f, *args, **kwargs):
        opened.append(str(f))
        return load(f, *args, **kwargs)

    monkeypatch.setattr(torch, "load", counting)
    return opened


def test_a_model_is_evaluated_on_data_reading_its_checkpoint_once(tmp_path, write_dataset, loads):
    data = write_dataset(tmp_path / "d.h5", episodes=4)
    fit([data], tmp_path / "m.ckpt", FitConfig(), steps=2)
    loads.clear()
    r = evaluate(tmp_path / "m.ckpt", [data], filter_steps=5, horizons=[1, 3], samples=2)
    assert isinstance(r, EvaluationResult) and r.protocol == "prediction" and r.plots == []
    assert r.metrics["model_kind"] == "slds-dvbf" and r.metrics["step"] == 2 and set(r.metrics["model"]["mse"]) == {"1", "3"}
    assert r.split.name == "val" and r.metrics["split"] == r.split.as_dict()
    assert loads == [str(tmp_path / "m.ckpt")]
    with pytest.raises(UsageError, match="needs datasets"):
        evaluate(tmp_path / "m.ckpt")
    with pytest.raises(UsageError, match="not in an env"):
        evaluate(tmp_path / "m.ckpt", [data], env="panda-sim")


def test_a_policy_is_evaluated_in_its_env_reading_its_checkpoint_once(tmp_path, mbac_checkpoint, write_dataset, loads):
    path = mbac_checkpoint(tmp_path / "p.ckpt")
    loads.clear()
    seen = []
    r = evaluate(path, episodes=2, seed=3, on_progress=lambda *a: seen.append(a))
    assert r.protocol == "episodes" and r.metrics["env"] == "lssm/PandaReach-v0" and len(r.metrics["returns"]) == 2
    assert seen == [("evaluate", 1, 2), ("evaluate", 2, 2)]
    assert loads == [str(path)]  # the command read it three times (kind, policy kind, weights)
    for kwargs, message in [({"data": [write_dataset(tmp_path / "d.h5", 1)]}, "quiver"), ({"split": "val"}, "split is for models"),
                            ({"protocol": "fly-to-marker"}, "needs the drone-sim env"), ({"protocol": "best"}, "protocol must be")]:
        with pytest.raises(UsageError, match=message) as e:
            evaluate(path, episodes=1, **kwargs)
        assert "--" not in str(e.value)  # the library names no command-line flags


def test_a_scripted_baseline_needs_an_env():
    assert is_scripted("random") and not is_scripted("policy.ckpt")
    r = evaluate("ou", env="point-mass", episodes=2)
    assert r.protocol == "episodes" and r.target == "ou" and r.metrics["policy"] == "ou"
    with pytest.raises(UsageError, match="needs an env"):
        evaluate("random")
