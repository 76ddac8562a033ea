"""Results that repeat: the same data, config and seed give bitwise the same weights on the
same machine (issue 14). The thread count is part of the config: torch's CPU kernels and the
native SLDS-DVBF loops split their work by it."""

import pytest
import torch
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.control.mbac import fit_policy
from lssm_cli.models import native
from lssm_cli.models.checkpoint import read_checkpoint
from lssm_cli.models.train import FitConfig, fit

SMALL_FIT = FitConfig(params={"z_dim": 4}, train={"batch_size": 40, "min_window": 6, "max_window": 8, "threads": 2})
"""40 windows on 2 threads: the native loops split the batch into two chunks of rows."""


def _weights(path):
    return read_checkpoint(path).model_state


def _assert_same_weights(a, b):
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys()
    differ = [k for k in wa if not torch.equal(wa[k], wb[k])]
    assert not differ, f"{len(differ)} of {len(wa)} tensors differ: {differ[:4]}"


@pytest.fixture(autouse=True)
def _keep_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("loops", ["native", "python"])
def test_two_model_fits_with_one_seed_give_identical_weights(tmp_path, write_dataset, monkeypatch, loops):
    monkeypatch.setattr(native, "_loaded", {})  # decide the loops afresh
    if loops == "python":
        monkeypatch.setenv("LSSM_NATIVE", "0")
    elif native.fused_ops() is None:
        pytest.skip("the native loops cannot be built here")
    data = write_dataset(tmp_path / "d.h5", episodes=4)
    for name in ("a", "b"):
        torch.manual_seed(len(name) * 7 + (name == "b"))  # a different global RNG state before each fit
        fit([data], tmp_path / f"{name}.ckpt", SMALL_FIT, steps=6, seed=3)
    _assert_same_weights(tmp_path / "a.ckpt", tmp_path / "b.ckpt")


def test_two_policy_fits_with_one_seed_give_identical_weights(tmp_path, write_dataset):
    """The policy's and value function's initial weights come from the seed, not from
    whatever torch's global generator holds (the quick start's -37.7 against -46.7)."""
    data = write_dataset(tmp_path / "d.h5", episodes=3)
    fit([data], tmp_path / "m.ckpt", SMALL_FIT, steps=2)
    for name, other in (("a", 1), ("b", 2)):
        torch.manual_seed(other)
        fit_policy(tmp_path / "m.ckpt", [data], tmp_path / f"{name}.ckpt", steps=3, seed=5,
                   overrides={"hidden": 16, "batch_size": 32, "horizon": 3, "threads": 2})
    _assert_same_weights(tmp_path / "a.ckpt", tmp_path / "b.ckpt")


def test_two_train_runs_with_one_seed_give_identical_model_and_policy(tmp_path):
    settings = ["--set", "initial_steps=100", "--set", "collect_steps=20", "--set", "iterations=10",
                "--set", "initial_model_steps=20", "--set", "eval_every=40", "--set", "eval_episodes=2"]
    for name, other in (("a", 1), ("b", 2)):
        torch.manual_seed(other)
        r = CliRunner().invoke(app, ["train", "--env", "point-mass", "--out", str(tmp_path / name), "--env-steps", "120",
                                     "--seed", "4", "-q", *settings])
        assert r.exit_code == 0, r.output
    for f in ("model.ckpt", "policy.ckpt"):
        _assert_same_weights(tmp_path / "a" / f, tmp_path / "b" / f)


def _per_parameter_adam(params, lr):
    return torch.optim.Adam(params, lr=lr, foreach=False)


def test_fits_with_the_multi_tensor_adam_give_the_per_parameter_loops_weights(tmp_path, write_dataset, monkeypatch):
    """``models.nn.adam`` (foreach) against torch's CPU default (a loop over the parameters):
    a model fit, resumed once, and a policy fit on it give bitwise the same weights and
    Adam moments (issue 16)."""
    from lssm_cli.control import mbac
    from lssm_cli.models import train

    data = write_dataset(tmp_path / "d.h5", episodes=4)
    policy = {"hidden": 16, "batch_size": 32, "horizon": 3, "threads": 2}
    for name, plain in (("fast", False), ("plain", True)):
        with monkeypatch.context() as m:
            if plain:
                m.setattr(train, "adam", _per_parameter_adam)
                m.setattr(mbac, "adam", _per_parameter_adam)
            fit([data], tmp_path / f"{name}-m.ckpt", SMALL_FIT, steps=3, seed=3)
            fit([data], tmp_path / f"{name}-m.ckpt", SMALL_FIT, steps=6, seed=3, resume=True)
            fit_policy(tmp_path / f"{name}-m.ckpt", [data], tmp_path / f"{name}-p.ckpt", steps=4, seed=5, overrides=policy)
        assert read_checkpoint(tmp_path / f"{name}-m.ckpt").optimizer_state["param_groups"][0]["foreach"] is (not plain)
    for kind in ("m", "p"):
        a, b = read_checkpoint(tmp_path / f"fast-{kind}.ckpt"), read_checkpoint(tmp_path / f"plain-{kind}.ckpt")
        _assert_same_weights(a.path, b.path)
        moments = [(a.optimizer_state, b.optimizer_state)] if kind == "m" else [(a.optimizer_state[n], b.optimizer_state[n]) for n in ("policy", "value")]
        for sa, sb in moments:  # exactly: no tolerance
            assert sa["state"]
            torch.testing.assert_close(sa["state"], sb["state"], rtol=0, atol=0)
