"""The FLOP count of ``benchmarks/models.py``: the fused SLDS-DVBF node, whose loops run in
C++ custom ops the counter cannot see, is counted on its Python reference loops, which make
the same matmuls as plain autograd."""

import importlib.util
from pathlib import Path

import torch

SPEC = importlib.util.spec_from_file_location("bench_models", Path(__file__).resolve().parents[2] / "benchmarks" / "models.py")
bench = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(bench)


def test_fused_node_counts_the_flops_of_plain_autograd():
    torch.manual_seed(0)
    batch = bench.random_batch(4, 12)
    kw = {"z_dim": 8, "s_dim": 4, "num_systems": 3, "hidden": 16, "lstm_hidden": 16}
    fused = bench.step_flops(bench.slds("small", **kw), batch)
    torch.manual_seed(0)
    plain = bench.step_flops(bench.slds("small", fused=False, **kw), batch)
    assert fused == plain > 0
    assert bench.step_flops(bench.rssm("small", z_dim=4, h_dim=8, hidden=16), batch) > 0
