"""The training skeleton on a toy algorithm: resume, interrupts, non-finite objectives, logging."""

import json

import numpy as np
import pytest
import torch

from lssm_cli.errors import LssmError
from lssm_cli.models import trainer as trainer_module
from lssm_cli.config import builtin_robot_config
from lssm_cli.models.checkpoint import ModelDims, ModelMeta, read_checkpoint
from lssm_cli.models.trainer import Diverged, Optimizers, Trainer, restore

torch.set_num_threads(1)
ROBOT = json.loads(builtin_robot_config("point-mass").to_json())


class Toy:
    """A linear regression fitted by Adam on batches drawn from torch's and numpy's noise;
    its objective turns non-finite at step ``diverge_at``."""

    def __init__(self, diverge_at=None, data_finite=True):
        torch.manual_seed(0)
        self.net = torch.nn.Linear(3, 1)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=0.1)
        self.rng = np.random.default_rng(0)
        self.diverge_at, self.data_finite = diverge_at, data_finite
        self.closed = False

    def step(self, step):
        if step == self.diverge_at:
            raise Diverged("loss", float("nan"), self.data_finite, "try less")
        x = torch.randn(8, 3) + torch.from_numpy(self.rng.standard_normal((8, 3))).float()
        loss = ((self.net(x) - x.sum(1, keepdim=True)) ** 2).mean()
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        return {"loss": loss.item()}

    def record(self, done, metrics, steps_per_s):
        return {"steps_per_s": steps_per_s, **metrics}

    def state(self, done):
        meta = ModelMeta(model="toy", fit_config={}, dims=ModelDims(obs=3, act=0, goal=0, state=1), step=done, seed=0,
                         robot_config=ROBOT, numpy_rng=self.rng.bit_generator.state)
        return meta, self.net, self.opt

    def close(self):
        self.closed = True


def fit_toy(out, steps, resume=False, on_step=None, rng_streams=True, save_if_idle=None, **kw):
    toy, start = Toy(**kw), 0
    if resume:
        ck = read_checkpoint(out)
        toy.net.load_state_dict(ck.model_state)
        restore(ck, toy.opt, toy.rng, rng_streams=rng_streams)
        start = ck.meta.step
    t = Trainer(out, start, resume, log_every=2, checkpoint_every=3, tag={"algo": "toy"}, on_step=on_step)
    t.run(toy, steps, save_if_idle=not resume if save_if_idle is None else save_if_idle)
    return toy


def stop_at(n):
    def on_step(done, metrics):
        if done == n:
            raise KeyboardInterrupt

    return on_step


def records(folder):
    return [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]


def weights(path):
    return read_checkpoint(path).model_state


def test_a_resumed_run_takes_the_steps_an_uninterrupted_one_would(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "part").mkdir()
    full, part = tmp_path / "full" / "t.ckpt", tmp_path / "part" / "t.ckpt"
    fit_toy(full, 10)
    with pytest.raises(KeyboardInterrupt):
        fit_toy(part, 10, on_step=stop_at(8))
    assert read_checkpoint(part).meta.step == 6
    fit_toy(part, 10, resume=True)
    a, b = read_checkpoint(full), read_checkpoint(part)
    assert all(torch.equal(a.model_state[k], b.model_state[k]) for k in a.model_state)
    assert torch.equal(a.optimizer_state["state"][0]["exp_avg"], b.optimizer_state["state"][0]["exp_avg"])
    assert [r["step"] for r in records(tmp_path / "part")] == [2, 4, 6, 8, 10]
    # without the saved random streams the resumed steps are others
    fit_toy(part, 6, resume=False)
    fit_toy(part, 10, resume=True, rng_streams=False)
    assert not torch.equal(weights(full)["weight"], weights(part)["weight"])


def test_an_interrupt_leaves_the_last_checkpoint_and_closes_everything(tmp_path, monkeypatch):
    written, closed = [], []

    class Writer:
        def add_scalar(self, key, value, step):
            written.append((key, step))

        def close(self):
            closed.append(True)

    monkeypatch.setattr(trainer_module, "open_tensorboard", lambda logdir: Writer() if logdir else None)
    out = tmp_path / "t.ckpt"
    toy = Toy()
    t = Trainer(out, 0, False, log_every=2, checkpoint_every=3, tag={"algo": "toy"}, tensorboard=tmp_path / "tb",
                on_step=stop_at(5))
    with pytest.raises(KeyboardInterrupt):
        t.run(toy, 10, save_if_idle=True)
    assert read_checkpoint(out).meta.step == 3 and t.saved == 3
    assert [r["step"] for r in records(tmp_path)] == [2, 4]
    assert toy.closed and closed == [True]
    assert ("loss", 2) in written and ("steps_per_s", 4) in written and not [k for k, _ in written if k in ("time", "step")]
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("finite, cause", [(True, "the optimisation diverged \\(the data is finite\\)"),
                                           (False, "the training batch holds non-finite values \\(the data as normalised\\)")])
def test_a_non_finite_objective_names_its_cause_and_the_checkpoint_left(tmp_path, finite, cause):
    out = tmp_path / "t.ckpt"
    with pytest.raises(LssmError, match=f"^loss became nan at step 1: {cause}; no checkpoint was written; try less$"):
        fit_toy(out, 10, diverge_at=1, data_finite=finite)
    assert not out.exists()
    toy = None
    with pytest.raises(LssmError, match=f"^loss became nan at step 4: {cause}; the checkpoint at {out} keeps step 3; try less$"):
        toy = Toy(diverge_at=4, data_finite=finite)
        Trainer(out, 0, False, 2, 3, {"algo": "toy"}).run(toy, 10, save_if_idle=True)
    assert toy.closed and read_checkpoint(out).meta.step == 3
    with pytest.raises(LssmError, match=f"at step 3: {cause}; the checkpoint at {out} keeps step 3;"):
        fit_toy(out, 10, resume=True, diverge_at=3, data_finite=finite)  # resumed: the checkpoint it started from


def test_each_step_is_logged_once_whatever_was_resumed(tmp_path):
    out = tmp_path / "t.ckpt"
    with pytest.raises(KeyboardInterrupt):
        fit_toy(out, 20, on_step=stop_at(7))  # logged 2, 4, 6; checkpoints 3, 6
    assert read_checkpoint(out).meta.step == 6
    with pytest.raises(KeyboardInterrupt):
        fit_toy(out, 20, resume=True, on_step=stop_at(11))  # logged 8, 10; keeps 9
    with open(tmp_path / "metrics.jsonl", "a") as f:  # another checkpoint's records in the folder stay
        f.write(json.dumps({"checkpoint": "other.ckpt", "step": 10}) + "\n")
    first10 = [r for r in records(tmp_path) if r["checkpoint"] == "t.ckpt" and r["step"] == 10][0]
    fit_toy(out, 13, resume=True)
    rs = records(tmp_path)
    assert [(r["checkpoint"], r["step"]) for r in rs] == [
        ("t.ckpt", 2), ("t.ckpt", 4), ("t.ckpt", 6), ("t.ckpt", 8), ("other.ckpt", 10), ("t.ckpt", 10), ("t.ckpt", 12), ("t.ckpt", 13)]
    assert rs[5]["time"] > first10["time"], "step 10 was logged again by the fit that took it again"
    assert all(r["algo"] == "toy" and list(r)[:4] == ["time", "checkpoint", "algo", "step"] for r in rs if r["checkpoint"] == "t.ckpt")


def test_with_no_step_left_a_fresh_fit_saves_and_a_resumed_one_keeps_its_checkpoint(tmp_path):
    out = tmp_path / "t.ckpt"
    fit_toy(out, 0)
    assert read_checkpoint(out).meta.step == 0 and not (tmp_path / "metrics.jsonl").exists()
    fit_toy(out, 4)
    before = out.stat().st_ino  # a save replaces the file
    fit_toy(out, 4, resume=True)
    assert out.stat().st_ino == before
    fit_toy(out, 4, resume=True, save_if_idle=True)  # state changed on resume (MBAC's refreshed model)
    assert out.stat().st_ino != before and read_checkpoint(out).meta.step == 4


def test_optimizers_save_and_restore_as_one():
    a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 1)
    opts = Optimizers(policy=torch.optim.Adam(a.parameters()), value=torch.optim.SGD(b.parameters(), lr=0.5))
    a(torch.ones(1, 2)).sum().backward()
    opts["policy"].step()
    state = opts.state_dict()
    assert set(state) == {"policy", "value"}
    fresh = Optimizers(policy=torch.optim.Adam(a.parameters()), value=torch.optim.SGD(b.parameters(), lr=0.1))
    fresh.load_state_dict(state)
    assert fresh["value"].param_groups[0]["lr"] == 0.5 and fresh["policy"].state_dict()["state"][0]["step"] == 1


def test_restore_keeps_the_optimizers_multi_tensor_choice(tmp_path):
    """A checkpoint saved by the per-parameter Adam does not switch ``models.nn.adam`` back."""
    from lssm_cli.models.nn import adam

    out = tmp_path / "t.ckpt"
    fit_toy(out, 3)
    assert read_checkpoint(out).optimizer_state["param_groups"][0]["foreach"] is None
    net = torch.nn.Linear(3, 1)
    opts = Optimizers(policy=adam(net.parameters(), 0.1))
    single = adam(net.parameters(), 0.1)
    ck = read_checkpoint(out)
    restore(ck, single, rng_streams=False)
    opts.load_state_dict({"policy": ck.optimizer_state})
    assert single.param_groups[0]["foreach"] is True and opts["policy"].param_groups[0]["foreach"] is True
    assert single.param_groups[0]["lr"] == 0.1 and single.state_dict()["state"][0]["step"] == 3
