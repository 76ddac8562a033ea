"""Baseline latent models (RSSM, LSTM): interface shapes, filter consistency, gradient flow
and open-loop prediction on a small partially observed linear system."""

import numpy as np
import pytest
import torch

from lssm_cli.models.base import Batch, LatentModel
from lssm_cli.models.lstm import LSTMModel
from lssm_cli.models.rssm import RSSM

MODELS = [RSSM, LSTMModel]
OBS, ACT, GOAL = 3, 2, 2
B, T = 4, 6


def make(cls, obs_dim=OBS, act_dim=ACT, goal_dim=GOAL, **overrides) -> LatentModel:
    torch.manual_seed(0)
    params = cls.Params(**{**cls.presets["small"], **overrides})
    return cls(params, obs_dim, act_dim, goal_dim)


def random_batch(seed=1, obs_dim=OBS, act_dim=ACT, goal_dim=GOAL) -> Batch:
    gen = torch.Generator().manual_seed(seed)
    return Batch(
        x=torch.rand(B, T, obs_dim, generator=gen) * 2 - 1,
        u=torch.rand(B, T, act_dim, generator=gen) * 2 - 1,
        r=-torch.rand(B, T, generator=gen),
        g=torch.rand(B, T, goal_dim, generator=gen) * 2 - 1,
    )


pytestmark = pytest.mark.usefixtures("one_thread")  # tiny networks: one thread is faster and robust to load


@pytest.mark.parametrize("cls", MODELS)
def test_params_and_presets(cls):
    assert set(cls.presets) >= {"small", "thesis"}
    for preset in cls.presets.values():
        cls.Params(**preset)
    for name, field in cls.Params.model_fields.items():
        assert field.description, name
    assert cls(cls.Params(**cls.presets["thesis"]), OBS, ACT, GOAL).state_dim >= 128


@pytest.mark.parametrize("cls", MODELS)
@pytest.mark.parametrize("goal_dim", [GOAL, 0])
def test_shapes(cls, goal_dim):
    model = make(cls, goal_dim=goal_dim)
    batch = random_batch(goal_dim=goal_dim)
    torch.manual_seed(2)
    loss, metrics = model.loss(batch)
    assert loss.shape == () and torch.isfinite(loss)
    for key in ("elbo", "recon", "kl_z", "reward_nll"):
        assert isinstance(metrics[key], float) and np.isfinite(metrics[key]), key
    S = model.state_dim
    states = model.filter(batch.x, batch.u)
    assert states.shape == (B, T, S)
    assert model.filter(batch.x, batch.u, sample=True).shape == (B, T, S)
    belief = model.filter_step(model.initial_belief(B), batch.u[:, 0], batch.x[:, 0])
    assert belief.state.shape == (B, S) and belief.t == 1
    for sample in (False, True):
        assert model.imagine(states[:, -1], batch.u[:, -1], sample=sample).shape == (B, S)
    mean, std = model.decode(states)
    assert mean.shape == std.shape == (B, T, OBS) and (std > 0).all()
    assert model.reward(states, batch.u, batch.g, batch.u_prev).shape == (B, T)
    mean, std = model.predict(states[:, -1], batch.u[:, :3])
    assert mean.shape == std.shape == (B, 3, OBS)


@pytest.mark.parametrize("cls", MODELS)
def test_filter_matches_filter_step(cls):
    model = make(cls)
    batch = random_batch()
    with torch.no_grad():
        states = model.filter(batch.x, batch.u, sample=False)
        belief = model.initial_belief(B)
        u_prev = torch.full((B, ACT), 7.0)  # ignored at t = 0
        for t in range(T):
            belief = model.filter_step(belief, u_prev, batch.x[:, t], sample=False)
            torch.testing.assert_close(belief.state, states[:, t], atol=1e-5, rtol=0)
            u_prev = batch.u[:, t]
        assert belief.t == T


@pytest.mark.parametrize("cls", MODELS)
def test_loss_gradients_reach_all_parameters(cls):
    model = make(cls)
    torch.manual_seed(2)
    loss, _ = model.loss(random_batch())
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("cls", MODELS)
def test_reward_loss_does_not_shape_state(cls):
    """Only the reward targets differ between the two losses, so the difference of their
    gradients is the gradient of the reward term: zero for everything but the reward head
    (GRU / LSTM, embedding, posterior, decoder...)."""
    model = make(cls)
    batch = random_batch()
    grads = []
    for r in (batch.r, batch.r + 5.0):
        model.zero_grad()
        torch.manual_seed(3)
        model.loss(Batch(batch.x, batch.u, r, batch.g))[0].backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters()})
    for name, _ in model.named_parameters():
        same = torch.allclose(grads[0][name], grads[1][name], rtol=1e-5, atol=1e-7)
        assert same != name.startswith("reward"), name
    # reward() itself stays differentiable in the state (needed by policy learning).
    state = model.filter(batch.x, batch.u)[:, -1].detach().requires_grad_()
    model.reward(state, batch.u[:, -1], batch.g[:, -1], batch.u[:, -2]).sum().backward()
    assert state.grad.abs().sum() > 0


def linear_system(n, steps, seed):
    """Point mass with hidden velocity: x = 2D position, u = 2D force (random)."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-0.5, 0.5, (n, 2))
    vel = rng.normal(0, 0.5, (n, 2))
    u = rng.uniform(-1, 1, (n, steps, 2))
    xs = []
    for t in range(steps):
        xs.append(pos.copy())
        vel = 0.9 * vel + 0.5 * u[:, t]
        pos = pos + 0.15 * vel
    x = np.stack(xs, 1) + rng.normal(0, 0.01, (n, steps, 2))
    to = lambda a: torch.as_tensor(a, dtype=torch.float32)
    return Batch(x=to(x), u=to(u), r=-to(x**2).sum(-1), g=torch.zeros(n, steps, 0))


@pytest.mark.parametrize("cls, steps", [(RSSM, 300), (LSTMModel, 250)])
def test_learns_partially_observed_linear_system(cls, steps):
    """Open-loop prediction must use the velocity inferred from the observed positions."""
    seen, horizon = 10, 5
    data = linear_system(512, seen + horizon, seed=0)
    test = linear_system(256, seen + horizon, seed=1)
    model = make(cls, obs_dim=2, act_dim=2, goal_dim=0, blocks=0)
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    for _ in range(steps):
        idx = torch.randint(0, len(data.x), (64,), generator=gen)
        loss, _ = model.loss(Batch(data.x[idx], data.u[idx], data.r[idx], data.g[idx]))
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    with torch.no_grad():
        state = model.filter(test.x[:, :seen], test.u[:, :seen])[:, -1]
        mean, _ = model.predict(state, test.u[:, seen - 1 : seen - 1 + horizon], sample=False)
    target = test.x[:, seen:]
    mse = ((mean - target) ** 2).mean().item()
    static = ((test.x[:, seen - 1 : seen] - target) ** 2).mean().item()
    print(f"{cls.name}: {horizon}-step open-loop MSE {mse:.4g}, static {static:.4g}")
    assert mse < 0.5 * static


@pytest.mark.parametrize("cls", ["slds-dvbf", "rssm", "lstm"])
def test_reward_head_learns_a_penalty_on_action_changes(cls):
    """Eq. 3.16's smoothness term -(u_t - u_{t-1})^2 needs the previous action, which the
    observations (positions only) do not carry: the reward head sees it."""
    from lssm_cli.models import model_class

    data = linear_system(256, 12, seed=0)
    u_prev = torch.cat([torch.zeros_like(data.u[:, :1]), data.u[:, :-1]], 1)
    r = -((data.u - u_prev) ** 2).sum(-1)
    model = make(model_class(cls), obs_dim=2, act_dim=2, goal_dim=0)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    for _ in range(200):
        idx = torch.randint(0, len(data.x), (64,), generator=gen)
        loss, _ = model.loss(Batch(data.x[idx], data.u[idx], r[idx], data.g[idx]))
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        states = model.filter(data.x, data.u)
        pred = model.reward(states, data.u, data.g, u_prev)
    r2 = 1 - ((pred - r) ** 2).mean() / r.var()
    print(f"{cls}: reward R^2 {r2:.3f}")
    assert r2 > 0.8
