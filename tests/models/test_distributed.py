"""Data-parallel training (lssm_cli.models.distributed): N processes on gloo take the steps one
process takes on the whole batch, every gradient (the fused SLDS-DVBF node's included) is
averaged, rank 0 alone writes, and resuming works across the two both ways.

Tolerance: float32 weights agree within 1e-5 absolute after the steps taken here (the
processes sum the batch in another order; observed differences are below 1e-6)."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lssm_cli.errors import UsageError
from lssm_cli.models.checkpoint import read_checkpoint
from lssm_cli.models.distributed import World
from lssm_cli.models.train import FitConfig, fit

ROOT = Path(__file__).resolve().parents[2]
WORKER = Path(__file__).with_name("ddp_worker.py")
TRAIN = {"batch_size": 8, "min_window": 16, "max_window": 16, "log_every": 2, "checkpoint_every": 2, "threads": 1,
         "val_fraction": 0.2}
# the fused node's parameters: s_trans (blocks and head), the systems, their variances, the mixing
FUSED = ("s_trans.blocks.0.fc1.weight", "s_trans.blocks.0.fc2.bias", "s_trans.out.weight", "s_trans.inp.weight", "A",
         "B", "log_q_inf", "mix.weight", "mix.bias")


@pytest.fixture
def data(tmp_path, write_dataset):
    return write_dataset(tmp_path / "d.h5", episodes=6, env_id="e")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_ranks(*args, world: int = 2) -> None:
    """``ddp_worker.py ARGS`` in ``world`` processes with torchrun's environment."""
    port = free_port()
    procs = []
    for rank in range(world):
        env = dict(os.environ, RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                   MASTER_PORT=str(port), OMP_NUM_THREADS="1",
                   PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        procs.append(subprocess.Popen([sys.executable, str(WORKER), *map(str, args)], env=env, stderr=subprocess.PIPE))
    errors = [p.communicate(timeout=120)[1].decode() for p in procs]
    assert all(p.returncode == 0 for p in procs), "\n".join(errors)


def weights(path):
    return read_checkpoint(path).model_state


def assert_same_weights(a, b, atol=1e-5):
    for k, x in weights(a).items():
        torch.testing.assert_close(weights(b)[k], x, rtol=0, atol=atol, msg=k)


def test_every_gradient_the_fused_node_included_is_averaged_over_the_processes(tmp_path, data):
    """Each process sees other windows, so a gradient left out of DDP's all-reduce (one the
    fused node's hand-written backward returns, say) would differ between them."""
    config = FitConfig(params={"fused": True}, train=TRAIN)
    run_ranks("grads", data, tmp_path / "g.pt", config.model_dump_json())
    ranks = [torch.load(tmp_path / f"g{r}.pt", weights_only=True) for r in (0, 1)]
    runpy_globals = __import__("runpy").run_path(str(WORKER))
    runpy_globals["gradients"](str(data), str(tmp_path / "one.pt"), config)
    one = torch.load(tmp_path / "one.pt", weights_only=True)
    assert set(FUSED) <= set(one) and all(one[k].abs().max() > 0 for k in FUSED)
    for k, g in one.items():
        assert torch.equal(ranks[0][k], ranks[1][k]), f"{k}: not synchronised"
        torch.testing.assert_close(ranks[0][k], g, rtol=1e-4, atol=1e-6, msg=k)


@pytest.mark.slow
def test_two_processes_with_batch_b_take_the_steps_one_takes_with_batch_b(tmp_path, data):
    config = FitConfig(train=TRAIN)
    (tmp_path / "one").mkdir()
    (tmp_path / "two").mkdir()
    fit([data], tmp_path / "one" / "m.ckpt", config, steps=4)
    run_ranks("fit", data, tmp_path / "two" / "m.ckpt", config.model_dump_json(), 4)
    assert_same_weights(tmp_path / "one" / "m.ckpt", tmp_path / "two" / "m.ckpt")
    one, two = ([json.loads(x) for x in (tmp_path / d / "metrics.jsonl").read_text().splitlines()] for d in ("one", "two"))
    assert [r["step"] for r in two] == [2, 4]  # written once, by rank 0
    assert two[-1]["train_elbo"] == pytest.approx(one[-1]["train_elbo"], rel=1e-5)
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == ["m.ckpt", "metrics.jsonl"]


@pytest.mark.slow
def test_resume_goes_from_two_processes_to_one_and_back(tmp_path, data):
    config = FitConfig(train=TRAIN)
    for d in ("ref", "a", "b"):
        (tmp_path / d).mkdir()
    fit([data], tmp_path / "ref" / "m.ckpt", config, steps=4)
    run_ranks("fit", data, tmp_path / "a" / "m.ckpt", config.model_dump_json(), 2)
    fit([data], tmp_path / "a" / "m.ckpt", config, steps=4, resume=True)
    fit([data], tmp_path / "b" / "m.ckpt", config, steps=2)
    run_ranks("fit", data, tmp_path / "b" / "m.ckpt", config.model_dump_json(), 4, "resume")
    assert_same_weights(tmp_path / "ref" / "m.ckpt", tmp_path / "a" / "m.ckpt")
    assert_same_weights(tmp_path / "ref" / "m.ckpt", tmp_path / "b" / "m.ckpt")
    assert read_checkpoint(tmp_path / "b" / "m.ckpt").meta.step == 4


@pytest.mark.slow
def test_torchrun_fit_model_trains_with_ddp_and_rank_0_alone_writes_and_speaks(tmp_path, data):
    out = tmp_path / "run" / "m.ckpt"
    out.parent.mkdir()
    sets = [x for k, v in TRAIN.items() for x in ("--set", f"train.{k}={v}")]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={free_port()}",
                          "-m", "lssm_cli", "fit-model", str(data), "-o", str(out), "--steps", "4", *sets, "--json"],
                         capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)  # one JSON document: rank 1 printed nothing
    assert summary["steps"] == 4 and read_checkpoint(out).meta.step == 4
    (tmp_path / "one").mkdir()
    fit([data], tmp_path / "one" / "m.ckpt", FitConfig(train=TRAIN), steps=4)
    assert_same_weights(tmp_path / "one" / "m.ckpt", out)


def test_a_batch_the_processes_cannot_share_equally_is_refused():
    with pytest.raises(UsageError, match="not divisible by the 3 training processes"):
        World(rank=0, size=3).rows(8)
    assert World(rank=1, size=2).rows(8) == slice(4, 8)


def test_the_world_is_read_from_torchruns_environment(monkeypatch):
    assert World.from_env() == World()
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert World.from_env() == World(3, 4, 1) and not World.from_env().main


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("kind", ["slds-dvbf", "rssm", "lstm"])
def test_fit_trains_on_a_gpu_where_there_is_one(tmp_path, data, kind):
    """The fused recursion's Python loops on CUDA tensors (its C++ loops are CPU-only)."""
    result = fit([data], tmp_path / "m.ckpt", FitConfig(model=kind, train={**TRAIN, "device": "cuda"}), steps=2)
    assert result.steps == 2 and all(v.device.type == "cpu" for v in weights(tmp_path / "m.ckpt").values())


def test_a_gpu_asked_for_where_there_is_none_is_refused_and_auto_falls_back_to_the_cpu(monkeypatch):
    from lssm_cli.models.distributed import device_for

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert device_for("auto", World()) == torch.device("cpu")
    with pytest.raises(UsageError, match="no CUDA device"):
        device_for("cuda", World())
