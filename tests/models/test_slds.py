import math

import pytest
import torch

from lssm_cli.models.base import Batch
from lssm_cli.models.nn import fusion, gaussian_nll, kl_normal
from lssm_cli.models.slds import SLDSDVBF, SLDSParams

torch.set_num_threads(1)


def _model(**over):
    torch.manual_seed(0)
    p = SLDSParams(**{**SLDSDVBF.presets["small"], **over})
    return SLDSDVBF(p, obs_dim=5, act_dim=2, goal_dim=3)


def _batch(b=4, t=12):
    g = torch.Generator().manual_seed(1)
    return Batch(torch.randn(b, t, 5, generator=g), torch.rand(b, t, 2, generator=g) * 2 - 1,
                 -torch.rand(b, t, generator=g), torch.randn(b, t, 3, generator=g))


def test_fusion_is_the_normalised_product_of_gaussians():
    torch.manual_seed(0)
    m1, m2 = torch.randn(6, dtype=torch.float64), torch.randn(6, dtype=torch.float64)
    v1, v2 = torch.rand(6, dtype=torch.float64) + 0.1, torch.rand(6, dtype=torch.float64) + 0.1
    mq, vq = fusion(m1, v1, m2, v2)
    # log N(x; m1, v1) + log N(x; m2, v2) - log N(x; mq, vq) must not depend on x
    xs = torch.linspace(-3, 3, 7, dtype=torch.float64).unsqueeze(-1).expand(-1, 6)

    def logn(x, m, v):
        return -0.5 * ((x - m) ** 2 / v + torch.log(2 * math.pi * v))

    diff = logn(xs, m1, v1) + logn(xs, m2, v2) - logn(xs, mq, vq)
    torch.testing.assert_close(diff, diff[:1].expand_as(diff), atol=1e-10, rtol=0)
    torch.testing.assert_close(vq, 1 / (1 / v1 + 1 / v2))


def test_kl_and_nll_closed_forms():
    m, v = torch.tensor([0.3, -1.0]), torch.tensor([0.5, 2.0])
    assert float(kl_normal(m, v, m, v)) == pytest.approx(0.0, abs=1e-7)
    p = torch.distributions.Normal(torch.zeros(2), torch.ones(2))
    q = torch.distributions.Normal(m, v.sqrt())
    assert float(kl_normal(m, v, torch.zeros(2), torch.ones(2))) == pytest.approx(float(torch.distributions.kl_divergence(q, p).sum()), rel=1e-5)
    x = torch.tensor([0.1, 0.2])
    assert float(gaussian_nll(x, m, v.sqrt())) == pytest.approx(float(-q.log_prob(x).sum()), rel=1e-5)


@pytest.mark.parametrize("switching", ["gaussian", "concrete"])
def test_reconstruction_gradient_reaches_base_matrices(switching):
    m = _model(switching=switching)
    b = _batch()
    states = m.filter(b.x, b.u, sample=True)
    mean, std = m.decode(states)
    gaussian_nll(b.x, mean, std).sum().backward()
    assert m.A.grad is not None and float(m.A.grad.abs().sum()) > 0
    assert float(m.B.grad.abs().sum()) > 0


def test_reward_loss_does_not_shape_the_latent_space():
    m = _model()
    b = _batch()
    states = m.filter(b.x, b.u, sample=True)
    r = m.reward(states.detach(), b.u, b.g, b.u_prev)  # as in loss(): gradient stopped into z
    ((r - b.r) ** 2).sum().backward()
    assert m.q_meas.inp.weight.grad is None and m.A.grad is None
    assert float(m.reward_head.inp.weight.grad.abs().sum()) > 0
    # and the full loss: the reward term alone leaves the encoder untouched
    m.zero_grad()
    loss, metrics = m.loss(b)
    assert set(metrics) == {"elbo", "recon", "kl_z", "kl_s", "reward_nll"}
    assert all(math.isfinite(v) for v in metrics.values())


@pytest.mark.parametrize(
    "over",
    [dict(switching="gaussian"), dict(switching="gaussian", mixing="sigmoid"), dict(switching="concrete"),
     dict(switching="gaussian", init_steps=3), dict(switching="concrete", init_steps=4)],
)
def test_online_filter_equals_batched_pass(over):
    m = _model(**over)
    b = _batch(t=15)
    k = m.params.init_steps
    with torch.no_grad():
        batched = m.filter(b.x, b.u, sample=False)
        belief = m.initial_belief(4)
        online = []
        for t in range(15):
            u_prev = b.u[:, t - 1] if t else torch.zeros(4, 2)
            belief = m.filter_step(belief, u_prev, b.x[:, t])
            online.append(belief.state)
    online = torch.stack(online, 1)
    assert online.shape == batched.shape == (4, 15, m.state_dim)
    torch.testing.assert_close(online[:, k - 1 :], batched[:, k - 1 :], atol=1e-5, rtol=1e-5)


def test_concrete_kl_estimate_vanishes_when_posterior_is_prior():
    m = _model(switching="concrete", temp_init=0.75, temp_prior=0.75, temp_posterior=0.75, kl_samples=200)
    logits = torch.randn(64, m.m)
    gate = torch.full((64, m.m), 30.0)  # gamma -> 1: the posterior logits are the prior's
    s, (q_logits,) = m.s_posterior(logits, (5 * torch.randn_like(logits), torch.sigmoid(gate)), noise=None)
    torch.testing.assert_close(q_logits, logits)
    assert float(m.concrete_kl(q_logits, logits).abs().max()) < 1e-5
    assert float(m.concrete_kl(5 * torch.randn_like(logits), logits).mean()) > 0.1
    torch.testing.assert_close(s.sum(-1), torch.ones(64))


def test_temperature_anneals_to_the_targets():
    m = _model(switching="concrete", temp_init=5.0, temp_anneal_steps=100, temp_anneal_rate=0.97)
    assert m.temperatures() == (5.0, 5.0)
    m.train_step.fill_(100)
    assert m.temperatures()[0] == pytest.approx(5.0 * 0.97)
    m.train_step.fill_(10**6)
    assert m.temperatures() == (m.params.temp_prior, m.params.temp_posterior)


def test_imagine_and_first_step_network():
    m = _model()
    z = torch.randn(3, m.z_dim)
    first = torch.cat([z, torch.zeros(3, m.s_dim)], -1)
    u = torch.zeros(3, 2)
    nxt = m.imagine(first, u, sample=False)
    assert nxt.shape == (3, m.state_dim)
    # rows with s == 0 use s_first; changing s_trans must not change them
    with torch.no_grad():
        m.s_trans.out.bias.add_(1.0)
    torch.testing.assert_close(m.imagine(first, u, sample=False), nxt)
    mean, std = m.predict(nxt, torch.zeros(3, 6, 2), sample=True)
    assert mean.shape == std.shape == (3, 6, 5) and bool((std > 0).all())


def test_sgd_reduces_the_loss_on_a_fixed_batch():
    m = _model()
    b = _batch(b=8, t=10)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    first = None
    for step in range(60):
        loss, _ = m.loss(b, step)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first if first is not None else loss.item()
    assert loss.item() < first - 0.5


def test_a_reward_head_without_actions_cannot_be_moved_by_them():
    import torch

    from lssm_cli.models import model_class

    for name in ("slds-dvbf", "rssm", "lstm"):
        cls = model_class(name)
        for reward_actions in (False, True):
            m = cls(cls.Params(**{**cls.presets["small"], "reward_actions": reward_actions}), 5, 2, 3)
            state = torch.randn(4, m.state_dim)
            u = torch.randn(4, 2, requires_grad=True)
            m.reward(state, u, torch.randn(4, 3), torch.randn(4, 2)).sum().backward()
            moved = u.grad is not None and float(u.grad.abs().sum()) > 0
            assert moved == reward_actions, (name, reward_actions)


def test_diagnostics_measure_where_the_observations_enter():
    b = _batch(t=10)
    m = _model()
    d = m.diagnostics(b.x, b.u)
    assert set(d) == {"measurement_weight", "kl_z", "kl_s", "s_channel", "alpha_entropy", "alpha_usage"}
    assert 0 < d["measurement_weight"] < 1 and 0 < d["alpha_entropy"] <= 1 and sum(d["alpha_usage"]) == pytest.approx(1)
    with torch.no_grad():  # a transition far less certain than any measurement: the fused mean is the measurement's
        m.log_q_inf.fill_(12.0)
    assert m.diagnostics(b.x, b.u)["measurement_weight"] > 0.999
    with torch.no_grad():  # q_meas(s) says nothing (precision ~0): s_t is its prior, no channel through s
        m.s_meas_head.bias[m.s_dim :] = 1e5  # its variance softplus(raw)
    quiet = m.diagnostics(b.x, b.u)
    assert quiet["kl_s"] < 1e-4 and quiet["s_channel"] == pytest.approx(1.0, abs=1e-3)
    with torch.no_grad():  # a confident q_meas(s) far from the prior moves the transition towards the posterior
        m.log_q_inf.fill_(math.log(0.01))
        m.s_meas_head.bias[m.s_dim :] = -30.0
        m.s_meas_head.bias[: m.s_dim] = 3.0
    loud = m.diagnostics(b.x, b.u)
    assert loud["kl_s"] > 1 and loud["s_channel"] > 1.5
