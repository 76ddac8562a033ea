"""The fused filter recursion (slds_fused.py) against autograd."""

import gc
import weakref

import pytest
import torch

from lssm_cli.models.base import Batch
from lssm_cli.models.slds import SLDSDVBF, SLDSParams
from lssm_cli.models.slds_fused import FusedConfig, FusedRecursion

torch.set_num_threads(1)
D = torch.float64
CASES = [dict(), dict(mixing="sigmoid"), dict(blocks=0), dict(blocks=2), dict(switching="concrete"),
         dict(s_meas="backward")]


def _inputs(concrete: bool, sigmoid: bool, blocks: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    t_len, b, z, m, u, h = 4, 3, 3, 3, 2, 5
    s = m if concrete else 2
    r = lambda *shape: (0.5 * torch.randn(*shape, generator=g, dtype=D)).requires_grad_()  # noqa: E731
    pos = lambda *shape: (torch.rand(*shape, generator=g, dtype=D) + 0.5).requires_grad_()  # noqa: E731
    s0 = torch.softmax(torch.randn(b, s, generator=g, dtype=D), -1).requires_grad_() if concrete else r(b, s)
    s_meas = (r(t_len, b, s), torch.rand(t_len, b, s, generator=g, dtype=D).requires_grad_()) if concrete \
        else (r(t_len, b, s), pos(t_len, b, s))
    noise = (torch.randn(t_len, b, s, generator=g, dtype=D), torch.randn(t_len, b, z, generator=g, dtype=D))
    n_out = m if concrete else 2 * s
    mix = (None, None) if concrete else (r(m, s), r(m))
    block_params = [p for _ in range(blocks) for p in (r(h, h), r(h), r(h, h), r(h))]
    cfg = FusedConfig(concrete, sigmoid, 0.75, z, s, m, blocks, 1e-4)
    return cfg, (r(b, z), s0, r(t_len, b, h), r(t_len, b, u), r(t_len, b, z), pos(t_len, b, z), *s_meas, *noise,
                 r(z, h), r(s, h), r(n_out, h), r(n_out), *mix, r(z + u, m * z), pos(m, z), *block_params)


@pytest.mark.parametrize("concrete,sigmoid,blocks", [(False, False, 1), (False, True, 0), (False, False, 2), (True, False, 1)])
def test_hand_written_backward_passes_gradcheck(concrete, sigmoid, blocks):
    cfg, inputs = _inputs(concrete, sigmoid, blocks)

    def f(*args):
        return tuple(o for o in FusedRecursion.apply(cfg, *args) if o.numel())

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("over", CASES)
def test_fused_training_loss_and_gradients_equal_autograd(over):
    p = SLDSParams(**{**SLDSDVBF.presets["small"], **over})
    torch.manual_seed(0)
    fused = SLDSDVBF(p, 5, 2, 3).double()
    plain = SLDSDVBF(p.model_copy(update=dict(fused=False)), 5, 2, 3).double()
    plain.load_state_dict(fused.state_dict())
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
