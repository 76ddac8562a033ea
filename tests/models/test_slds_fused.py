"""The fused filter recursion (slds_fused.py) against autograd, and its C++ loops
(slds_fused.cpp) against the Python ones."""

import gc
import os
import shutil
import warnings
import weakref

import pytest
import torch

from lssm_cli.models.base import Batch
from lssm_cli.models.slds import SLDSDVBF, SLDSParams
from lssm_cli.models import native, slds_fused
from lssm_cli.models.slds_fused import FusedConfig, FusedRecursion, fused_filter

torch.set_num_threads(1)
D = torch.float64
CASES = [dict(), dict(mixing="sigmoid"), dict(blocks=0), dict(blocks=2), dict(switching="concrete"),
         dict(s_meas="backward")]


def _inputs(concrete: bool, sigmoid: bool, blocks: int, seed: int = 0, b: int = 3, dtype=D):
    g = torch.Generator().manual_seed(seed)
    t_len, z, m, u, h = 4, 3, 3, 2, 5
    s = m if concrete else 2
    r = lambda *shape: (0.5 * torch.randn(*shape, generator=g, dtype=dtype)).requires_grad_()  # noqa: E731
    pos = lambda *shape: (torch.rand(*shape, generator=g, dtype=dtype) + 0.5).requires_grad_()  # noqa: E731
    s0 = torch.softmax(torch.randn(b, s, generator=g, dtype=dtype), -1).requires_grad_() if concrete else r(b, s)
    s_meas = (r(t_len, b, s), torch.rand(t_len, b, s, generator=g, dtype=dtype).requires_grad_()) if concrete \
        else (r(t_len, b, s), pos(t_len, b, s))
    noise = (torch.randn(t_len, b, s, generator=g, dtype=dtype), torch.randn(t_len, b, z, generator=g, dtype=dtype))
    n_out = m if concrete else 2 * s
    mix = (None, None) if concrete else (r(m, s), r(m))
    block_params = [p for _ in range(blocks) for p in (r(h, h), r(h), r(h, h), r(h))]
    cfg = FusedConfig(concrete, sigmoid, 0.75, z, s, m, blocks, 1e-4)
    return cfg, (r(b, z), s0, r(t_len, b, h), r(t_len, b, u), r(t_len, b, z), pos(t_len, b, z), *s_meas, *noise,
                 r(z, h), r(s, h), r(n_out, h), r(n_out), *mix, r(z + u, m * z), pos(m, z), *block_params)


CONFIGS = [(False, False, 1), (False, True, 0), (False, False, 2), (True, False, 1)]
needs_compiler = pytest.mark.skipif(
    (shutil.which("c++") is None and shutil.which("g++") is None) or os.environ.get("LSSM_NATIVE") == "0",
    reason="the native loops are off (LSSM_NATIVE=0) or cannot be built (no C++ compiler)")


@pytest.mark.parametrize("concrete,sigmoid,blocks", CONFIGS)
@pytest.mark.parametrize("use_native", [False, pytest.param(True, marks=needs_compiler)])
def test_hand_written_backward_passes_gradcheck(concrete, sigmoid, blocks, use_native):
    cfg, inputs = _inputs(concrete, sigmoid, blocks)
    cfg = cfg._replace(native=use_native)

    def f(*args):
        return tuple(o for o in FusedRecursion.apply(cfg, *args) if o.numel())

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5)


def _fused_and_plain(over: dict) -> tuple[SLDSDVBF, SLDSDVBF]:
    """The same small SLDS-DVBF (float64) with ``fused`` on and off."""
    p = SLDSParams(**{**SLDSDVBF.presets["small"], **over})
    torch.manual_seed(0)
    fused = SLDSDVBF(p, 5, 2, 3).double()
    plain = SLDSDVBF(p.model_copy(update=dict(fused=False)), 5, 2, 3).double()
    plain.load_state_dict(fused.state_dict())
    return fused, plain


@pytest.mark.parametrize("over", CASES)
def test_fused_training_loss_and_gradients_equal_autograd(over):
    fused, plain = _fused_and_plain(over)
    g = torch.Generator().manual_seed(1)
    batch = Batch(*(torch.randn(4, 9, *d, generator=g, dtype=D) for d in ((5,), (2,), (), (3,))))
    results = []
    for model in (fused, plain):
        torch.manual_seed(5)  # same switching and state noise in both
        loss, parts = model.loss(batch, step=30)
        model.zero_grad()
        loss.backward()
        results.append((loss, parts, {n: q.grad for n, q in model.named_parameters() if q.grad is not None}))
    (l_f, parts_f, g_f), (l_p, parts_p, g_p) = results
    assert torch.allclose(l_f, l_p, rtol=1e-12)
    assert parts_f == pytest.approx(parts_p, rel=1e-10)
    assert g_f.keys() == g_p.keys() and len(g_f) > 20
    for name in g_p:
        assert torch.allclose(g_f[name], g_p[name], rtol=1e-9, atol=1e-12), name
    # the switching network and the base systems are trained through the fused node
    assert g_f["A"].abs().sum() > 0 and g_f["s_trans.out.weight"].abs().sum() > 0


@pytest.mark.parametrize("concrete,sigmoid,blocks", CONFIGS)
@pytest.mark.parametrize("use_native", [False, pytest.param(True, marks=needs_compiler)])
def test_filtering_without_gradients_keeps_one_step_and_gives_the_same_outputs(concrete, sigmoid, blocks, use_native):
    cfg, inputs = _inputs(concrete, sigmoid, blocks, b=4)
    cfg = cfg._replace(native=use_native)
    with_grad = FusedRecursion.apply(cfg, *inputs)
    without = fused_filter(cfg, *inputs)
    assert len(with_grad) == len(without)
    for a, b in zip(with_grad, without):
        assert not b.requires_grad
        torch.testing.assert_close(b, a.detach(), rtol=0, atol=0)


@pytest.mark.parametrize("over", [dict(), dict(switching="concrete"), dict(blocks=2, mixing="sigmoid")])
def test_batched_filter_without_gradients_equals_the_step_by_step_recursion(over):
    fused, plain = (m.eval() for m in _fused_and_plain(over))
    g = torch.Generator().manual_seed(2)
    x, u = torch.randn(6, 11, 5, generator=g, dtype=D), torch.randn(6, 11, 2, generator=g, dtype=D)
    with torch.no_grad():
        torch.testing.assert_close(fused.filter(x, u), plain.filter(x, u), rtol=1e-12, atol=1e-12)


def test_outputs_are_freed_after_backward():
    # outputs kept on ctx instead of save_for_backward form a cycle through the graph that
    # leaks every training step's buffers
    cfg, inputs = _inputs(False, False, 1)
    outs = FusedRecursion.apply(cfg, *inputs)
    ref = weakref.ref(outs[0])
    sum(o.sum() for o in outs).backward()
    del outs
    gc.collect()
    assert ref() is None


@needs_compiler
@pytest.mark.parametrize("concrete,sigmoid,blocks", CONFIGS)
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_native_loops_equal_the_python_loops_with_rows_split_over_threads(concrete, sigmoid, blocks, dtype, tol,
                                                                          monkeypatch):
    assert native.fused_ops() is not None, "the native loops did not build"
    monkeypatch.setattr(slds_fused, "MIN_CHUNK", 1)  # 5 rows over 3 threads: chunks of 1, 2 and 2 rows
    threads = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        results = []
        for use_native in (False, True):
            cfg, inputs = _inputs(concrete, sigmoid, blocks, seed=3, b=5, dtype=dtype)
            outs = FusedRecursion.apply(cfg._replace(native=use_native), *inputs)
            torch.manual_seed(7)
            weights = [torch.randn_like(o) for o in outs]
            leaves = [x for x in inputs if x is not None and x.requires_grad]
            grads = torch.autograd.grad(sum((o * wt).sum() for o, wt in zip(outs, weights)), leaves)
            results.append((outs, grads))
    finally:
        torch.set_num_threads(threads)
    (o_py, g_py), (o_nat, g_nat) = results
    for a, b in zip(o_py + g_py, o_nat + g_nat):
        assert a.dtype == b.dtype == dtype
        torch.testing.assert_close(b, a, rtol=tol, atol=tol)


def test_native_build_failure_falls_back_to_python_with_one_warning(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "_loaded", {})
    monkeypatch.delenv("LSSM_NATIVE", raising=False)
    monkeypatch.setenv("LSSM_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.warns(UserWarning, match="native SLDS-DVBF loops unavailable"):
        assert native.fused_ops() is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert native.fused_ops() is None  # decided once per process
        forward, backward = slds_fused._loops(FusedConfig(False, False, 1.0, 1, 1, 1, 0, 1e-4), torch.zeros(1))
    assert (forward, backward) == (slds_fused._forward_loop, slds_fused._backward_loop)
    assert not list(tmp_path.glob("native/*.so"))  # nothing half-built left behind
    monkeypatch.setattr(native, "_loaded", {})
    monkeypatch.setenv("LSSM_NATIVE", "0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert native.fused_ops() is None  # turned off: no warning


@pytest.mark.parametrize("concrete,sigmoid,blocks", CONFIGS)
@pytest.mark.parametrize("use_native", [False, pytest.param(True, marks=needs_compiler)])
def test_per_step_inputs_with_other_strides_give_the_same_gradients(concrete, sigmoid, blocks, use_native):
    """The backward reads its saved (T, B, .) inputs as contiguous buffers: views laid out
    batch-major (as a shard of a global noise draw is) must give the same gradients."""
    cfg, inputs = _inputs(concrete, sigmoid, blocks, b=4)
    cfg = cfg._replace(native=use_native)
    strided = [x.transpose(0, 1).contiguous().transpose(0, 1) if 2 <= i <= 9 else x for i, x in enumerate(inputs)]
    assert not strided[8].is_contiguous()
    leaves = [x for x in inputs if x is not None and x.requires_grad]
    grads = []
    for args in (inputs, strided):
        outs = FusedRecursion.apply(cfg, *args)
        grads.append(torch.autograd.grad(sum(o.sum() for o in outs), leaves))
    for a, b in zip(*grads):
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)
