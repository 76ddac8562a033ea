"""The interface every latent model states once: training loss, batched and online
filtering, latent imagination, decoding and reward prediction.

Conventions (all tensors float32, normalised to [-1, 1] by the robot config):
    x: (B, T, obs_dim)   state observations x_t (goal streams excluded)
    u: (B, T, act_dim)   actions; u[:, t] is applied after observing x[:, t]
    r: (B, T)            reward of step t (after applying u_t)
    g: (B, T, goal_dim)  goal features (goal_dim may be 0)
    u_prev: (B, T, act_dim) the action before each step (u[:, t-1]; before a window's first
                         step the episode's previous action, zeros at an episode start)
Training windows arrive as a ``Batch`` (``lssm_cli.data.batch``) of x, u, r, g and u_prev.
A model's *state* is one flat vector per time step (B, state_dim): what a policy sees and
what ``imagine`` propagates (SLDS-DVBF: [z, s]; RSSM: [h, z]; LSTM: [h, c]).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import ClassVar

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor, nn

from lssm_cli.data.batch import Batch


@dataclass
class Belief:
    """Online filter state after t observations.

    Attributes:
        state: (B, state_dim) the latent state (posterior mean when filtering without noise).
        memory: model-specific recurrent tensors (LSTM cells, buffered first observations).
        t: observations consumed so far.
        std: (B, state_dim) posterior standard deviations of the state where the model
            computes them (SLDS-DVBF from step init_steps on: q(z_t), and q(s_t) for
            Gaussian switching, NaN for Concrete), else None.
    """

    state: Tensor
    memory: tuple[Tensor, ...] = field(default_factory=tuple)
    t: int = 0
    std: Tensor | None = None


class ModelParams(BaseModel):
    """Base of each model's hyperparameters (pydantic, every field described)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    reward_actions: bool = Field(True, description="The reward head sees u_t and u_{t-1}; false: r(state, g) only, which a policy cannot exploit through its actions (for rewards whose action terms are negligible, e.g. the drone's eq. 3.15).")


class LatentModel(nn.Module, ABC):
    """A latent state-space model usable as simulator (``imagine``) and filter."""

    name: ClassVar[str]
    Params: ClassVar[type[ModelParams]]
    presets: ClassVar[dict[str, dict]]

    def __init__(self, params: ModelParams, obs_dim: int, act_dim: int, goal_dim: int):
        super().__init__()
        self.params = params
        self.obs_dim, self.act_dim, self.goal_dim = obs_dim, act_dim, goal_dim
        self.noise_rows: tuple[slice, int] | None = None  # see ``global_noise``

    @contextmanager
    def global_noise(self, rows: slice, batch_size: int) -> Iterator[None]:
        """For the block, the loss's noise is drawn for a global batch of ``batch_size`` rows
        and ``rows`` of it kept (data-parallel training: N processes draw what one would)."""
        self.noise_rows = (rows, batch_size)
        try:
            yield
        finally:
            self.noise_rows = None

    def noise(self, shape: tuple[int, ...], like: Tensor, batch_dim: int = 0, uniform: bool = False) -> Tensor:
        """Standard normal (or, with ``uniform``, U[0, 1)) noise of the loss, with ``like``'s
        dtype and device, from torch's CPU generator (so a checkpoint's RNG state resumes it on
        any device); inside ``global_noise`` drawn for the global batch (along ``batch_dim``)."""
        if self.noise_rows is not None:
            rows, size = self.noise_rows
            shape = (*shape[:batch_dim], size, *shape[batch_dim + 1 :])
        out = (torch.rand if uniform else torch.randn)(shape, dtype=like.dtype)
        if self.noise_rows is not None:
            out = out[(slice(None),) * batch_dim + (rows,)]
        return out.to(like.device)

    @property
    @abstractmethod
    def state_dim(self) -> int:
        """Width of the flat latent state."""

    def state_parts(self) -> dict[str, slice]:
        """Named column ranges of the state that probes read separately
        (``evaluate.probes``); the whole state by default."""
        return {"state": slice(0, self.state_dim)}

    def warm_up(self) -> None:
        """Build or load now what the first training step would (compiled loops), so
        timings start after it. Nothing by default."""

    @abstractmethod
    def loss(self, batch: Batch, step: int = 0) -> tuple[Tensor, dict[str, float]]:
        """Scalar loss to minimise (negative ELBO plus reward NLL, per time step) and
        metrics (``elbo``, ``recon``, ``kl_z``, ``kl_s``, ``reward_nll`` as apply)."""

    @abstractmethod
    def filter(self, x: Tensor, u: Tensor, sample: bool = False) -> Tensor:
        """Batched pass: states (B, T, state_dim), state t having seen x[:, :t+1] and
        u[:, :t]. ``sample=False`` uses posterior means instead of noise, so the result is
        deterministic and equals ``filter_step`` applied step by step."""

    @abstractmethod
    def initial_belief(self, batch_size: int) -> Belief:
        """The belief before any observation."""

    @abstractmethod
    def filter_step(self, belief: Belief, u_prev: Tensor, x: Tensor, sample: bool = False) -> Belief:
        """One online filter step: previous belief, last action (B, act_dim; ignored at
        t=0) and new observation (B, obs_dim) to the new belief."""

    @abstractmethod
    def imagine(self, state: Tensor, u: Tensor, sample: bool = True) -> Tensor:
        """One step of the learned prior transition: state_t, u_t -> state_{t+1}."""

    @abstractmethod
    def decode(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and standard deviation of p(x_t | state_t), each (..., obs_dim)."""

    def reward_action_inputs(self, u: Tensor, u_prev: Tensor) -> tuple[Tensor, Tensor]:
        """The actions the reward head sees: as given, or zeros with ``reward_actions=false``."""
        if self.params.reward_actions:
            return u, u_prev
        return torch.zeros_like(u), torch.zeros_like(u_prev)

    @abstractmethod
    def reward(self, state: Tensor, u: Tensor, g: Tensor, u_prev: Tensor) -> Tensor:
        """Predicted reward r(state_t, u_t, u_{t-1}, g) (...,). The previous action enters
        because rewards may penalise action changes (eq. 3.16's smoothness term) that the
        state need not carry (panda-sim observes no joint velocities)."""

    def predict(self, state: Tensor, u: Tensor, sample: bool = True) -> tuple[Tensor, Tensor]:
        """Open-loop prediction from ``state`` (B, state_dim) under actions u (B, H, act_dim):
        decoded means and stds (B, H, obs_dim) of x_{t+1..t+H}."""
        means, stds = [], []
        for h in range(u.shape[1]):
            state = self.imagine(state, u[:, h], sample=sample)
            m, s = self.decode(state)
            means.append(m)
            stds.append(s)
        return torch.stack(means, 1), torch.stack(stds, 1)
