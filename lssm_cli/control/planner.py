"""Planning at run time in the learned model: MPPI over action sequences, warm-started
from the policy (TD-MPC2's planner, Hansen et al. 2024, written for MBAC agents).

At every control step, from the filtered state z_t:
1. ``policy_samples`` sequences come from rolling the policy through the model (the first
   one its mean, the others sampled), so the search starts where the policy would go.
2. ``iterations`` rounds of MPPI: the other ``samples - policy_samples`` sequences are drawn
   from N(mean, std) per step (clipped to [-1, 1]); every sequence is scored by eq. 3.13,
   G = sum_{i<H} gamma^i r(z_i, u_i) + gamma^H V(z_H), in the model; the ``elites`` best
   get weights softmax(temperature G) and give the next mean and std (std clipped to
   [min_std, max_std]).
3. The action is the first step of the best-scored of the final mean and the last elites
   (``select="best"``: in the model never worse than the policy's own plan, which is always
   among the candidates), of the final mean (``"mean"``, MPPI) or of an elite drawn by its
   weight (``"sample"``, TD-MPC2). The plan, shifted by one step, warm-starts the next
   control step; its last step comes from the policy.
Sequences live in the policy's output space, [-1, 1] per command, and become actions
through the agent's command range and ramp (``MBACAgent.command_action``). The model's
transitions are its means unless ``model_noise``; the random draws come from the
generator ``reset`` is given, so an evaluation on fixed seeds repeats.

``GradientPlanner`` (``--planner grad``) searches the same space by gradient ascent instead
of sampling (model-predictive control through the differentiable model, by the gradient
MBAC's own policy objective is optimised with, here unclipped as the planners score): the warm start (the last plan one step on, else the
policy's mean rollout) is improved by ``iterations`` Adam steps of size ``lr`` on eq. 3.13,
the commands parameterised as tanh(a) so they stay in [-1, 1]; the action is the first step
of the better, in the model (with ``model_noise``: on one draw each), of that plan and the
policy's own, and the policy's where the search's is not finite. A sampled search covers 7
joints times 20 steps poorly; the gradient of the imagined return points the way.
"""

from __future__ import annotations

from typing import Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from torch import Tensor

from lssm_cli.config.loader import format_validation_error
from lssm_cli.control.mbac import MBACAgent, discounted_return, imagine_rollout
from lssm_cli.errors import ConfigError, UsageError


class PlannerParams(BaseModel):
    """Settings of the planners (MPPI's defaults from TD-MPC2, horizon as the policy's
    objective): ``samples``, ``policy_samples``, ``elites``, ``temperature``, ``min_std``,
    ``max_std`` and ``select`` are MPPI's (the gradient planner records but ignores them),
    ``lr`` the gradient planner's, the rest shared."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    horizon: int = Field(5, ge=1, description="Steps of each action sequence (then the learned value).")
    samples: int = Field(256, ge=2, description="mppi: action sequences scored per iteration, the policy's included.")
    policy_samples: int = Field(24, ge=0, description="mppi: of them, rollouts of the policy (the first its mean): the warm start.")
    iterations: int = Field(4, ge=1, description="MPPI iterations (grad: Adam steps) per control step.")
    elites: int = Field(32, ge=1, description="mppi: best sequences the next mean and std are fitted to.")
    temperature: float = Field(0.5, gt=0, description="mppi: elite weights softmax(temperature * return).")
    min_std: float = Field(0.05, gt=0, description="mppi: smallest sampling std (commands in [-1, 1]).")
    max_std: float = Field(1.0, gt=0, description="mppi: sampling std of the first iteration and the largest.")
    gamma: float | None = Field(None, gt=0, le=1, description="Discount; None: the policy's.")
    value: bool = Field(True, description="Add gamma^H V(z_H) of the learned value function (eq. 3.13); false: rewards only.")
    model_noise: bool = Field(False, description="Sample the model's transitions instead of taking their means.")
    threads: int = Field(1, ge=0, description="torch CPU threads while planning (0: leave torch's setting): its many small operations run fastest on one.")
    select: Literal["best", "mean", "sample"] = Field("best", description="mppi: the action: the first step of the best of the final mean and the last elites (so never worse in the model than the policy's own plan), of the final mean (MPPI), or of an elite drawn by weight (TD-MPC2).")
    lr: float = Field(0.05, gt=0, description="grad: Adam's step size on the commands (before tanh).")

    @model_validator(mode="after")
    def _sizes(self) -> "PlannerParams":
        if self.policy_samples >= self.samples:
            raise ValueError(f"policy_samples ({self.policy_samples}) must be below samples ({self.samples})")
        if self.elites > self.samples:
            raise ValueError(f"elites ({self.elites}) must be at most samples ({self.samples})")
        if self.min_std > self.max_std:
            raise ValueError("min_std must be at most max_std")
        return self


PLANNERS = ("mppi", "grad")


def planner_params(overrides: dict[str, Any] | None, source: str = "--set planner") -> PlannerParams:
    """``PlannerParams`` with ``overrides``, validated (errors start with ``source``)."""
    try:
        return PlannerParams(**(overrides or {}))
    except ValidationError as e:
        raise ConfigError(f"{source}: {format_validation_error(e)}") from None


def commands_of(agent: MBACAgent, actions: Tensor) -> Tensor:
    """The policy outputs in [-1, 1] that gave ``actions`` (..., act_dim): the inverse of
    ``command_action`` (with a ramp, of its last sub-command)."""
    c = actions[..., -agent.command_dim :]
    return ((c - agent.command_mid) / agent.command_half).clamp(-1.0, 1.0)


class Planner:
    """What the planners share: scoring command sequences by eq. 3.13 in the agent's model,
    the policy's own plans, the warm start, threads and seeding; ``plan`` gives one action."""

    name = ""

    def __init__(self, agent: MBACAgent, params: PlannerParams, gamma: float):
        self.agent = agent
        self.p = params
        self.gamma = params.gamma if params.gamma is not None else gamma
        self.generator = torch.Generator().manual_seed(0)
        self.mean: Tensor | None = None  # (H, command_dim), the last plan
        self.last: dict[str, float] = {}

    def params(self) -> dict[str, Any]:
        return {"name": self.name, **self.p.model_dump()}

    def reset(self, generator: torch.Generator) -> None:
        """A new episode: no warm start; random draws from ``generator``."""
        self.generator = generator
        self.mean = None

    def score(self, state: Tensor, goal: Tensor, prev: Tensor, u_last: Tensor, commands: Tensor) -> Tensor:
        """Eq. 3.13 of command sequences (N, H, C) from one state (1, S): (N,)."""
        n = commands.shape[0]
        grow = (lambda t: t.expand(n, *t.shape[1:]))
        states, _, rewards, conds = imagine_rollout(self.agent, grow(state), grow(goal), commands.shape[1], grow(prev),
                                                    grow(u_last), commands=commands, model_noise=self.p.model_noise)
        last_v = self.agent.value(states[:, -1], conds[:, -1]) if self.p.value else None
        return discounted_return(rewards, last_v, self.gamma).nan_to_num(nan=-torch.inf)

    def _policy_count(self) -> int:
        """How many policy rollouts the search starts from (the first the policy's mean)."""
        return max(self.p.policy_samples, 1)

    def _policy_sequences(self, state, goal, prev, u_last) -> Tensor:
        """(policy_samples, H, C): the policy's mean rollout, then sampled ones."""
        k = self._policy_count()
        _, actions, _, _ = imagine_rollout(self.agent, state, goal, self.p.horizon, prev, u_last,
                                           policy_noise=False, model_noise=self.p.model_noise)
        seqs = commands_of(self.agent, actions)
        if k > 1:
            grow = (lambda t: t.expand(k - 1, *t.shape[1:]))
            _, sampled, _, _ = imagine_rollout(self.agent, grow(state), grow(goal), self.p.horizon, grow(prev),
                                               grow(u_last), model_noise=self.p.model_noise, generator=self.generator)
            seqs = torch.cat([seqs, commands_of(self.agent, sampled)])
        return seqs

    def plan(self, state: Tensor, goal: Tensor, prev: Tensor, u_last: Tensor) -> Tensor:
        """The action (1, act_dim) to take in belief ``state`` (1, S) for ``goal`` (1, G), with
        the previous-action window ``prev`` (1, k * act_dim) and last action ``u_last``."""
        threads = torch.get_num_threads()
        if self.p.threads:
            torch.set_num_threads(self.p.threads)
        try:
            if self.p.model_noise:  # the model draws from torch's generator: seed it from ours
                torch.manual_seed(int(torch.randint(2**62, (1,), generator=self.generator)))
            with torch.no_grad():
                pi = self._policy_sequences(state, goal, prev, u_last)
            start = pi[0].clone()  # the policy's own plan
            if self.mean is not None:  # warm start: the last plan one step on, its end from the policy
                start[:-1] = self.mean[1:]
            self.mean = self._search(state, goal, prev, u_last, pi, start)
            return self.agent.command_action(self.mean[:1], u_last)
        finally:
            torch.set_num_threads(threads)

    def _search(self, state: Tensor, goal: Tensor, prev: Tensor, u_last: Tensor, pi: Tensor, start: Tensor) -> Tensor:
        """The plan (H, C) from the policy's sequences ``pi`` and the warm start ``start``."""
        raise NotImplementedError


class MPPIPlanner(Planner):
    """MPPI in an MBAC agent's model (see the module doc)."""

    name = "mppi"

    @torch.no_grad()
    def _search(self, state: Tensor, goal: Tensor, prev: Tensor, u_last: Tensor, pi: Tensor, start: Tensor) -> Tensor:
        p, gen = self.p, self.generator
        mean = start
        std = torch.full_like(mean, p.max_std)
        policy = pi[: p.policy_samples]
        for _ in range(p.iterations):
            noise = torch.randn((p.samples - len(policy), *mean.shape), generator=gen)
            seqs = torch.cat([policy, (mean + std * noise).clamp(-1.0, 1.0)])
            returns = self.score(state, goal, prev, u_last, seqs)
            top = torch.topk(returns, p.elites).indices
            elite, elite_ret = seqs[top], returns[top]
            w = torch.softmax(p.temperature * (elite_ret - elite_ret.max()), 0).view(-1, 1, 1)
            mean = (w * elite).sum(0)
            std = ((w * (elite - mean) ** 2).sum(0)).sqrt().clamp(p.min_std, p.max_std)
        if p.select == "sample":
            mean = elite[int(torch.multinomial(w.flatten(), 1, generator=gen))]
        elif p.select == "best":
            final = self.score(state, goal, prev, u_last, mean.unsqueeze(0))
            if final[0] < elite_ret[0]:  # topk sorts: the best elite first
                mean = elite[0]
        self.last = {"best_return": float(elite_ret.max())}
        if p.policy_samples:  # the policy's mean rollout is sequence 0 in every iteration
            self.last["policy_return"] = float(returns[0])
        return mean


class GradientPlanner(Planner):
    """Gradient ascent on eq. 3.13 over the command sequence (see the module doc)."""

    name = "grad"

    def _policy_count(self) -> int:
        return 1  # the policy's mean plan: the one it is compared with

    def _search(self, state: Tensor, goal: Tensor, prev: Tensor, u_last: Tensor, pi: Tensor, start: Tensor) -> Tensor:
        with torch.inference_mode(False), torch.enable_grad():  # the runtime acts in inference mode
            state, goal, prev, u_last, start = (t.clone() for t in (state, goal, prev, u_last, start))
            raw = torch.atanh(start.clamp(-0.999, 0.999)).unsqueeze(0).requires_grad_(True)
            opt = torch.optim.Adam([raw], lr=self.p.lr)
            for _ in range(self.p.iterations):
                objective = self.score(state, goal, prev, u_last, torch.tanh(raw)).sum()
                (raw.grad,) = torch.autograd.grad(-objective, raw)  # the model's and value's weights untouched
                opt.step()
        with torch.no_grad():
            seqs = torch.cat([torch.tanh(raw), pi[:1]])
            returns = self.score(state, goal, prev, u_last, seqs)
            if not bool(torch.isfinite(seqs[0]).all()):
                returns[0] = -torch.inf
        self.last = {"best_return": float(returns.max()), "policy_return": float(returns[1])}
        return seqs[0] if returns[0] > returns[1] else seqs[1]  # ties and failures: the policy's


def attach_planner(policy, name: str, overrides: dict[str, Any] | None = None):
    """``policy`` (an ``MBACRuntime``) acting through planner ``name`` with ``overrides``
    of its ``PlannerParams``; the same object, returned."""
    if name not in PLANNERS:
        raise UsageError(f"unknown planner {name!r}; known: {', '.join(PLANNERS)}")
    agent = getattr(policy, "agent", None)
    if not isinstance(agent, MBACAgent):
        raise UsageError(f"--planner {name} plans in a learned model: it needs an MBAC policy, not {getattr(policy, 'name', policy)}")
    params = planner_params(overrides)
    policy.planner = {"mppi": MPPIPlanner, "grad": GradientPlanner}[name](agent, params, gamma=agent.gamma)
    return policy
