"""Recurrent State-Space Model (RSSM), the world model of PlaNet and Dreamer.

Reference: D. Hafner et al., "Learning Latent Dynamics for Planning from Pixels" (ICML 2019)
and "Dream to Control: Learning Behaviors by Latent Imagination" (ICLR 2020); used as a
baseline in the thesis (Table 2.2, "RSSM (Dreamer)").

The state at step t is s_t = [h_t, z_t] with a deterministic path and a stochastic part:

    h_t = GRU(h_{t-1}, relu(W [z_{t-1}, u_{t-1}]))      (h_0 = 0: no GRU step at t = 0)
    prior      p(z_t | h_t)        = N(mu_p(h_t), sigma_p(h_t)^2)
    posterior  q(z_t | h_t, x_t)   = N(mu_q(h_t, e(x_t)), sigma_q(h_t, e(x_t))^2)
    decoder    p(x_t | h_t, z_t)   = N(dec(h_t, z_t), diag(exp(2 log_std)))
    reward     p(r_t | s_t, u_t, g) = N(rew(s_t, u_t, g), exp(2 log_std_r))

with sigma = softplus(.) + min_std and e an embedding MLP. Training maximises the ELBO
sum_t E_q[log p(x_t | s_t)] - KL(q(z_t | .) || p(z_t | h_t)) plus the reward
log-likelihood (thesis eq. 3.6), whose gradient is stopped at the state so that the reward
does not shape the latent space.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from pydantic import Field
from torch import Tensor, nn

from lssm_cli.config.presets import MODEL_PRESETS
from lssm_cli.models.base import Batch, Belief, LatentModel, ModelParams
from lssm_cli.models.nn import ResMLP, gaussian_nll, kl_normal


class RSSMParams(ModelParams):
    """Hyperparameters of the RSSM."""

    z_dim: int = Field(64, ge=1, description="Size of the stochastic latent z_t.")
    h_dim: int = Field(256, ge=1, description="Size of the deterministic GRU state h_t.")
    hidden: int = Field(256, ge=1, description="Width of all MLPs and of the observation embedding.")
    blocks: int = Field(2, ge=0, description="Residual blocks per MLP.")
    min_std: float = Field(0.1, gt=0, description="Added to the softplus std of prior and posterior.")
    free_nats: float = Field(
        0.0, ge=0, description="KL free nats: the batch-mean KL per step is clamped below at this value."
    )
    log_std_min: float = Field(-5.0, description="Lower clamp of the learned decoder/reward log std.")
    log_std_max: float = Field(1.0, description="Upper clamp of the learned decoder/reward log std.")


class RSSM(LatentModel):
    """Recurrent State-Space Model; state = [h, z], state_dim = h_dim + z_dim."""

    name = "rssm"
    Params = RSSMParams
    presets = MODEL_PRESETS["rssm"]

    def __init__(self, params: RSSMParams, obs_dim: int, act_dim: int, goal_dim: int):
        super().__init__(params, obs_dim, act_dim, goal_dim)
        p = params
        self.embed = ResMLP(obs_dim, p.hidden, p.hidden, p.blocks)
        self.gru_in = nn.Linear(p.z_dim + act_dim, p.hidden)
        self.gru = nn.GRUCell(p.hidden, p.h_dim)
        self.prior_net = ResMLP(p.h_dim, 2 * p.z_dim, p.hidden, p.blocks)
        self.post_net = ResMLP(p.h_dim + p.hidden, 2 * p.z_dim, p.hidden, p.blocks)
        self.decoder = ResMLP(p.h_dim + p.z_dim, obs_dim, p.hidden, p.blocks)
        self.obs_log_std = nn.Parameter(torch.zeros(obs_dim))
        self.reward_net = ResMLP(self.state_dim + 2 * act_dim + goal_dim, 1, p.hidden, p.blocks)
        self.reward_log_std = nn.Parameter(torch.zeros(()))

    @property
    def state_dim(self) -> int:
        return self.params.h_dim + self.params.z_dim

    # ---- building blocks shared by the batched and the online paths -------------------

    def _split(self, state: Tensor) -> tuple[Tensor, Tensor]:
        return state[..., : self.params.h_dim], state[..., self.params.h_dim :]

    def _deter(self, h: Tensor, z: Tensor, u: Tensor) -> Tensor:
        """h_t = GRU(h_{t-1}, [z_{t-1}, u_{t-1}])."""
        return self.gru(torch.relu(self.gru_in(torch.cat([z, u], -1))), h)

    def _gaussian(self, out: Tensor) -> tuple[Tensor, Tensor]:
        mean, raw = out.chunk(2, -1)
        return mean, F.softplus(raw) + self.params.min_std

    def _prior(self, h: Tensor) -> tuple[Tensor, Tensor]:
        return self._gaussian(self.prior_net(h))

    def _posterior(self, h: Tensor, emb: Tensor) -> tuple[Tensor, Tensor]:
        return self._gaussian(self.post_net(torch.cat([h, emb], -1)))

    def _pick(self, mean: Tensor, std: Tensor, sample: bool) -> Tensor:
        return mean + std * self.noise(std.shape, std) if sample else mean

    def _std(self, log_std: Tensor) -> Tensor:
        return log_std.clamp(self.params.log_std_min, self.params.log_std_max).exp()

    def _observe(self, x: Tensor, u: Tensor, sample: bool):
        """Run the posterior over a sequence: states (B, T, state_dim) and the per-step
        posterior and prior statistics, each (B, T, z_dim)."""
        B, T, _ = x.shape
        emb = self.embed(x)
        h = x.new_zeros(B, self.params.h_dim)
        z = x.new_zeros(B, self.params.z_dim)
        states, stats = [], []
        for t in range(T):
            if t > 0:
                h = self._deter(h, z, u[:, t - 1])
            mp, sp = self._prior(h)
            mq, sq = self._posterior(h, emb[:, t])
            z = self._pick(mq, sq, sample)
            states.append(torch.cat([h, z], -1))
            stats.append((mq, sq, mp, sp))
        mq, sq, mp, sp = (torch.stack(s, 1) for s in zip(*stats))
        return torch.stack(states, 1), (mq, sq, mp, sp)

    # ---- LatentModel interface ---------------------------------------------------------

    def loss(self, batch: Batch, step: int = 0) -> tuple[Tensor, dict[str, float]]:
        """Negative ELBO per time step (one posterior sample) plus reward NLL."""
        states, (mq, sq, mp, sp) = self._observe(batch.x, batch.u, sample=True)
        mean, std = self.decode(states)
        recon = gaussian_nll(batch.x, mean, std).mean()
        kl = kl_normal(mq, sq**2, mp, sp**2).mean()
        kl_loss = kl.clamp(min=self.params.free_nats) if self.params.free_nats > 0 else kl
        # Eq. 3.6: the reward term must not shape the latent space.
        r_mean = self.reward(states.detach(), batch.u, batch.g, batch.u_prev)
        r_std = self._std(self.reward_log_std).expand(1)
        reward_nll = gaussian_nll(batch.r[..., None], r_mean[..., None], r_std).mean()
        total = recon + kl_loss + reward_nll
        metrics = {
            "loss": total.item(),
            "elbo": -(recon + kl).item(),
            "recon": recon.item(),
            "kl_z": kl.item(),
            "reward_nll": reward_nll.item(),
        }
        return total, metrics

    def filter(self, x: Tensor, u: Tensor, sample: bool = False) -> Tensor:
        return self._observe(x, u, sample)[0]

    def initial_belief(self, batch_size: int) -> Belief:
        p = next(self.parameters())
        return Belief(state=p.new_zeros(batch_size, self.state_dim), t=0)

    def filter_step(self, belief: Belief, u_prev: Tensor, x: Tensor, sample: bool = False) -> Belief:
        h, z = self._split(belief.state)
        h = self._deter(h, z, u_prev) if belief.t > 0 else torch.zeros_like(h)
        mq, sq = self._posterior(h, self.embed(x))
        z = self._pick(mq, sq, sample)
        return Belief(state=torch.cat([h, z], -1), t=belief.t + 1)

    def imagine(self, state: Tensor, u: Tensor, sample: bool = True) -> Tensor:
        h, z = self._split(state)
        h = self._deter(h, z, u)
        z = self._pick(*self._prior(h), sample)
        return torch.cat([h, z], -1)

    def decode(self, state: Tensor) -> tuple[Tensor, Tensor]:
        mean = self.decoder(state)
        return mean, self._std(self.obs_log_std).expand_as(mean)

    def reward(self, state: Tensor, u: Tensor, g: Tensor, u_prev: Tensor) -> Tensor:
        """Mean predicted reward; differentiable in ``state`` (for policy learning), the
        stop-gradient of eq. 3.6 is applied in ``loss`` only."""
        u, u_prev = self.reward_action_inputs(u, u_prev)
        return self.reward_net(torch.cat([state, u, u_prev, g], -1)).squeeze(-1)
