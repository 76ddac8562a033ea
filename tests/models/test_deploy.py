"""FastFilter (numpy deployment filter) against the torch SLDS-DVBF's online filter."""

import numpy as np
import pytest
import torch

from lssm_cli.errors import UsageError
from lssm_cli.models.deploy import FastFilter, filter_latency
from lssm_cli.models.rssm import RSSM, RSSMParams
from lssm_cli.models.slds import SLDSDVBF, SLDSParams

OBS, ACT, GOAL, T = 16, 7, 9, 20


pytestmark = pytest.mark.usefixtures("one_thread")  # tiny networks: one thread is faster and robust to load


def _model(train_step=0, **over) -> SLDSDVBF:
    torch.manual_seed(0)
    m = SLDSDVBF(SLDSParams(**{**SLDSDVBF.presets["small"], **over}), OBS, ACT, GOAL)
    m.train_step.fill_(train_step)
    return m.eval()


def _sequence(seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(1, T, OBS, generator=g), torch.rand(1, T, ACT, generator=g) * 2 - 1


def _run_fast(f: FastFilter, x, u) -> np.ndarray:
    f.reset()
    return np.stack([f.step(u[0, t - 1].numpy() if t else None, x[0, t].numpy()) for t in range(T)])


VARIANTS = {
    "gaussian-softmax": dict(switching="gaussian", mixing="softmax"),
    "gaussian-sigmoid": dict(switching="gaussian", mixing="sigmoid"),
    "gaussian-init3": dict(switching="gaussian", init_steps=3),
    "concrete": dict(switching="concrete"),
    "concrete-init3-annealed": dict(switching="concrete", init_steps=3, train_step=30),
    "gaussian-2-blocks": dict(switching="gaussian", blocks=2),
    "concrete-0-blocks": dict(switching="concrete", blocks=0),
}


@pytest.mark.parametrize("over", VARIANTS.values(), ids=VARIANTS.keys())
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_fast_filter_reproduces_filter_step_and_filter(over, dtype):
    m = _model(**over)
    x, u = _sequence()
    with torch.no_grad():
        batched = m.filter(x, u, sample=False)[0].numpy()
        belief, online = m.initial_belief(1), []
        for t in range(T):
            belief = m.filter_step(belief, u[:, t - 1] if t else torch.zeros(1, ACT), x[:, t], sample=False)
            online.append(belief.state[0].numpy())
    online = np.stack(online)
    fast = _run_fast(FastFilter.from_model(m, dtype=dtype), x, u)
    assert fast.shape == (T, m.state_dim) and fast.dtype == dtype
    np.testing.assert_allclose(fast, online, atol=1e-5, rtol=1e-5)  # every step, buffer phase included
    k = m.params.init_steps
    np.testing.assert_allclose(fast[k - 1 :], batched[k - 1 :], atol=1e-5, rtol=1e-5)
    assert np.abs(np.diff(fast[k:, m.z_dim :], axis=0)).max() > 1e-3  # the switching variable moves


def test_first_step_uses_the_first_step_network():
    m = _model()
    x, u = _sequence()
    before = _run_fast(FastFilter.from_model(m), x, u)
    with torch.no_grad():
        m.s_first.out.bias.add_(0.5)
    after = _run_fast(FastFilter.from_model(m), x, u)
    np.testing.assert_array_equal(after[0], before[0])
    assert np.abs(after[1] - before[1]).max() > 1e-3


def test_filter_is_a_snapshot_and_reset_restarts():
    m = _model(switching="concrete", init_steps=2)
    x, u = _sequence()
    f = FastFilter.from_model(m)
    first = _run_fast(f, x, u)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(1.0)
    np.testing.assert_array_equal(_run_fast(f, x, u), first)
    assert f.t == T
    f.reset()
    assert f.t == 0 and not f.state.any()


def test_backward_switching_measurement_is_refused():
    with pytest.raises(UsageError, match="forward"):
        FastFilter.from_model(_model(s_meas="backward"))
    rssm = RSSM(RSSMParams(**RSSM.presets["small"]), OBS, ACT, GOAL)
    with pytest.raises(UsageError, match="SLDS"):
        FastFilter.from_model(rssm)


def test_wrong_input_sizes_are_usage_errors():
    f = FastFilter.from_model(_model())
    f.step(None, np.zeros(OBS))
    with pytest.raises(UsageError, match="u_prev"):
        f.step(np.zeros(ACT + 1), np.zeros(OBS))
    with pytest.raises(UsageError):
        f.step(None, np.zeros(OBS))


def test_filter_latency_is_seconds_per_call():
    calls = []
    sec = filter_latency(lambda: calls.append(1), 10, repeats=3)
    assert len(calls) == 30 and 0 < sec < 0.01


@pytest.mark.parametrize("over", VARIANTS.values(), ids=VARIANTS.keys())
def test_posterior_stds_equal_filter_step(over):
    """The fused posterior's standard deviations (q(z_t), Gaussian q(s_t)) step by step."""
    m = _model(**over)
    x, u = _sequence()
    f = FastFilter.from_model(m)
    belief = m.initial_belief(1)
    k = m.params.init_steps
    for t in range(T):
        u_prev = u[0, t - 1].numpy() if t else None
        with torch.no_grad():
            belief = m.filter_step(belief, u[:, t - 1] if t else torch.zeros(1, ACT), x[:, t], sample=False)
        f.step(u_prev, x[0, t].numpy())
        if t < k:  # the buffer phase: the initial network's state, no fused posterior
            assert f.posterior_std is None and belief.std is None
            continue
        np.testing.assert_allclose(f.posterior_std, belief.std[0].numpy(), rtol=1e-5, atol=1e-7, equal_nan=True)
    std = f.posterior_std
    assert np.all(std[: m.z_dim] > 0) and np.isnan(std[m.z_dim :]).all() == m.concrete


def test_online_filter_is_fast_for_the_slds_and_the_reference_filter_elsewhere():
    from lssm_cli.models.deploy import ReferenceFilter, online_filter
    from lssm_cli.models.lstm import LSTMModel, LSTMParams

    assert isinstance(online_filter(_model()), FastFilter)
    assert isinstance(online_filter(_model(), fast=False), ReferenceFilter)
    torch.manual_seed(0)
    x, u = _sequence()
    for m in (RSSM(RSSMParams(**RSSM.presets["small"]), OBS, ACT, GOAL), LSTMModel(LSTMParams(**LSTMModel.presets["small"]), OBS, ACT, GOAL),
              _model(switching="concrete", init_steps=2)):
        f = online_filter(m.eval())
        assert isinstance(f, FastFilter) == isinstance(m, SLDSDVBF)
        states = _run_fast(f, x, u)
        with torch.no_grad():
            want = m.filter(x, u, sample=False)[0].numpy()
        k = getattr(m.params, "init_steps", 1)
        np.testing.assert_allclose(states[k - 1 :], want[k - 1 :], atol=1e-5, rtol=1e-5)
        f.reset()
        assert f.t == 0
