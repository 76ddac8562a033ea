"""Deterministic LSTM predictor, the "LSTM" baseline of thesis Tables 2.1 and 2.2.

Reference: S. Hochreiter and J. Schmidhuber, "Long Short-Term Memory", Neural Computation
9(8), 1997; trained open loop with its own predictions fed back as in S. Chiappa et al.,
"Recurrent Environment Simulators" (ICLR 2017).

The state at step t is s_t = [h_t, c_t], the LSTM cell after consuming x_t:

    filter:   s_t = LSTM([e(x_t), u_{t-1}], s_{t-1})          (s_{-1} = 0, u_{-1} = 0)
    decoder:  p(x_t | s_t)       = N(dec(h_t), diag(exp(2 log_std)))
    predictor p(x_{t+1} | s_t, u_t) = N(pred(h_t, u_t), diag(exp(2 log_std_pred))),
              pred(h_t, u_t) = dec(h_t) + delta(h_t, u_t)
    imagine:  s_{t+1} = LSTM([e(pred(h_t, u_t)), u_t], s_t)     (predicted mean fed back)

so ``decode(imagine(s_t, u_t))`` is the model's prediction of x_{t+1} and ``predict`` rolls
out open loop without observations. The loss per time step is the reconstruction NLL of
x_t, the one-step prediction NLL of x_{t+1}, the NLL of an ``open_loop``-step rollout of
``imagine`` + ``decode`` from every filtered state (summed over the rollout steps, averaged
over start times) and the reward NLL on the detached state (thesis eq. 3.6). There is no
latent noise: ``sample`` is ignored, ``kl_z`` = 0 and ``elbo`` = -recon.
"""

from __future__ import annotations

import torch
from pydantic import Field
from torch import Tensor, nn

from lssm_cli.config.presets import MODEL_PRESETS
from lssm_cli.models.base import Batch, Belief, LatentModel, ModelParams
from lssm_cli.models.nn import ResMLP, gaussian_nll


class LSTMParams(ModelParams):
    """Hyperparameters of the LSTM baseline."""

    h_dim: int = Field(256, ge=1, description="LSTM hidden and cell size (state_dim = 2 h_dim).")
    hidden: int = Field(256, ge=1, description="Width of all MLPs and of the embedding e(x).")
    blocks: int = Field(2, ge=0, description="Residual blocks per MLP.")
    open_loop: int = Field(
        5, ge=0, description="Steps of the open-loop training rollout from each filtered state (0: off)."
    )
    log_std_min: float = Field(-5.0, description="Lower clamp of the learned observation/reward log stds.")
    log_std_max: float = Field(1.0, description="Upper clamp of the learned observation/reward log stds.")


class LSTMModel(LatentModel):
    """Deterministic LSTM predictor; state = [h, c], state_dim = 2 * h_dim.

    ``filter`` is teacher forced on the observations; ``imagine(s_t, u_t)`` first predicts
    x_{t+1} from (h_t, u_t), then feeds that mean through the embedding into the cell, so
    ``decode`` of the result is p(x_{t+1} | s_{t+1}) just as for a filtered state.
    """

    name = "lstm"
    Params = LSTMParams
    presets = MODEL_PRESETS["lstm"]

    def __init__(self, params: LSTMParams, obs_dim: int, act_dim: int, goal_dim: int):
        super().__init__(params, obs_dim, act_dim, goal_dim)
        p = params
        self.embed = ResMLP(obs_dim, p.hidden, p.hidden, p.blocks)
        self.cell = nn.LSTMCell(p.hidden + act_dim, p.h_dim)
        self.decoder = ResMLP(p.h_dim, obs_dim, p.hidden, p.blocks)
        self.obs_log_std = nn.Parameter(torch.zeros(obs_dim))
        self.predictor = ResMLP(p.h_dim + act_dim, obs_dim, p.hidden, p.blocks)
        self.pred_log_std = nn.Parameter(torch.zeros(obs_dim))
        self.reward_net = ResMLP(self.state_dim + 2 * act_dim + goal_dim, 1, p.hidden, p.blocks)
        self.reward_log_std = nn.Parameter(torch.zeros(()))

    @property
    def state_dim(self) -> int:
        return 2 * self.params.h_dim

    # ---- building blocks shared by the batched and the online paths -------------------

    def _split(self, state: Tensor) -> tuple[Tensor, Tensor]:
        return state[..., : self.params.h_dim], state[..., self.params.h_dim :]

    def _step(self, state: Tensor, emb: Tensor, u: Tensor) -> Tensor:
        h, c = self.cell(torch.cat([emb, u], -1), self._split(state))
        return torch.cat([h, c], -1)

    def _std(self, log_std: Tensor) -> Tensor:
        return log_std.clamp(self.params.log_std_min, self.params.log_std_max).exp()

    def _predict_next(self, state: Tensor, u: Tensor) -> Tensor:
        """Mean of p(x_{t+1} | s_t, u_t): the decoded x_t plus a predicted change."""
        h = self._split(state)[0]
        return self.decoder(h) + self.predictor(torch.cat([h, u], -1))

    # ---- LatentModel interface ---------------------------------------------------------

    def loss(self, batch: Batch, step: int = 0) -> tuple[Tensor, dict[str, float]]:
        """Reconstruction + one-step + open-loop prediction NLL + reward NLL, per time step."""
        x, u = batch.x, batch.u
        T = x.shape[1]
        states = self.filter(x, u)
        recon = gaussian_nll(x, *self.decode(states)).mean()
        zero = recon.new_zeros(())
        pred_nll, open_nll = zero, zero
        if T > 1:
            x_next = self._predict_next(states[:, :-1], u[:, :-1])
            pred_nll = gaussian_nll(x[:, 1:], x_next, self._std(self.pred_log_std)).mean()
        K = min(self.params.open_loop, T - 1)
        if K > 0:
            # Roll out K steps from the filtered states s_0 .. s_{T-1-K} in parallel.
            n = T - K
            s = states[:, :n].reshape(-1, self.state_dim)
            for k in range(1, K + 1):
                s = self.imagine(s, u[:, k - 1 : n + k - 1].reshape(-1, self.act_dim))
                target = x[:, k : n + k].reshape(-1, self.obs_dim)
                open_nll = open_nll + gaussian_nll(target, *self.decode(s)).mean()
        # Eq. 3.6: the reward term must not shape the latent space.
        r_mean = self.reward(states.detach(), u, batch.g, batch.u_prev)
        r_std = self._std(self.reward_log_std).expand(1)
        reward_nll = gaussian_nll(batch.r[..., None], r_mean[..., None], r_std).mean()
        total = recon + pred_nll + open_nll + reward_nll
        metrics = {
            "loss": total.item(),
            "elbo": -recon.item(),
            "recon": recon.item(),
            "kl_z": 0.0,
            "pred_nll": pred_nll.item(),
            "open_loop_nll": open_nll.item(),
            "reward_nll": reward_nll.item(),
        }
        return total, metrics

    def filter(self, x: Tensor, u: Tensor, sample: bool = False) -> Tensor:
        B, T, _ = x.shape
        emb = self.embed(x)
        state = x.new_zeros(B, self.state_dim)
        u_prev = x.new_zeros(B, self.act_dim)
        states = []
        for t in range(T):
            state = self._step(state, emb[:, t], u_prev)
            states.append(state)
            u_prev = u[:, t]
        return torch.stack(states, 1)

    def initial_belief(self, batch_size: int) -> Belief:
        p = next(self.parameters())
        return Belief(state=p.new_zeros(batch_size, self.state_dim), t=0)

    def filter_step(self, belief: Belief, u_prev: Tensor, x: Tensor, sample: bool = False) -> Belief:
        state = belief.state
        if belief.t == 0:
            state, u_prev = torch.zeros_like(state), torch.zeros_like(u_prev)
        return Belief(state=self._step(state, self.embed(x), u_prev), t=belief.t + 1)

    def imagine(self, state: Tensor, u: Tensor, sample: bool = True) -> Tensor:
        """s_{t+1} from s_t and u_t, feeding back the predicted mean of x_{t+1}."""
        return self._step(state, self.embed(self._predict_next(state, u)), u)

    def decode(self, state: Tensor) -> tuple[Tensor, Tensor]:
        mean = self.decoder(self._split(state)[0])
        return mean, self._std(self.obs_log_std).expand_as(mean)

    def reward(self, state: Tensor, u: Tensor, g: Tensor, u_prev: Tensor) -> Tensor:
        """Mean predicted reward; differentiable in ``state`` (for policy learning), the
        stop-gradient of eq. 3.6 is applied in ``loss`` only."""
        u, u_prev = self.reward_action_inputs(u, u_prev)
        return self.reward_net(torch.cat([state, u, u_prev, g], -1)).squeeze(-1)
