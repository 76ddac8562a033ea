"""Model-Based Actor-Critic (MBAC), thesis chapter 3 and Algorithm 1.

Policy and value function are trained only on short imagined rollouts in a frozen learned
model (section 3.3): a rollout starts from a latent state filtered from real data at a
random step of a random episode, follows the policy for H steps through ``model.imagine``
with reparameterised samples, and collects the model's predicted rewards.

- Policy (eq. 3.11): a diagonal Gaussian on [state, goal], squashed by tanh; actions are in
  the normalised [-1, 1] space and scaled to the robot's limits at run time.
- Policy objective (eq. 3.13): sum_{i<H} gamma^i r(z_i, u_i) + gamma^H V(z_H), maximised by
  back-propagating through the model (its weights frozen). ``critic="mc"`` drops the value
  term: the Monte Carlo sum of rewards over the horizon (the thesis's ablation).
- Value (eq. 3.9): regression on n-step targets y_t = sum_{i=t}^{H-1} gamma^{i-t} r_i +
  gamma^{H-t} V'(z_H) for every imagined state, V' a target network updated by
  phi' <- a phi + (1 - a) phi' (eq. 3.10). ``value_horizon`` H_v > H continues the rollout
  to H_v steps for these targets only (the policy's objective still ends at H), so V is also
  fitted where the objective reads it, at z_H.
Networks are dense with tanh activations (appendix A.2.1).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import ValidationError
from torch import Tensor, nn

from lssm_cli.config.loader import format_validation_error
from lssm_cli.config.normalise import Normaliser
from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.multirate import StepWindows
from lssm_cli.data.sequences import Sequences
from lssm_cli.data.store import read_header
from lssm_cli.control.settings import MBACParams, resolve_params  # noqa: F401 (the fit's settings)
from lssm_cli.envs import env_class
from lssm_cli.errors import ConfigError, UsageError
from lssm_cli.models.base import LatentModel
from lssm_cli.models.checkpoint import Checkpoint, CheckpointError, MBACPolicyMeta, load_weights, read_checkpoint
from lssm_cli.models.deploy import online_filter
from lssm_cli.models.nn import adam, check_fits_in_memory
from lssm_cli.models.train import load_model, recorded_model
from lssm_cli.models.trainer import Diverged, OnStep, Optimizers, Trainer, restore
from lssm_cli.outputs import locks_output

FILTER_BATCH = 256  # episodes per batched filter pass of ``filtered_start_states``


def mlp(inp: int, out: int, hidden: int, layers: int) -> nn.Sequential:
    """Dense network with tanh activations."""
    mods: list[nn.Module] = []
    for i in range(layers):
        mods += [nn.Linear(inp if i == 0 else hidden, hidden), nn.Tanh()]
    mods.append(nn.Linear(hidden, out))
    return nn.Sequential(*mods)


class Policy(nn.Module):
    """pi(u | state, c): tanh-squashed diagonal Gaussian (eq. 3.11), u in [-1, 1]; the
    condition c is the goal, followed by the last ``prev_actions`` actions (eq. 3.14)."""

    def __init__(self, state_dim: int, cond_dim: int, act_dim: int, p: MBACParams):
        super().__init__()
        self.net = mlp(state_dim + cond_dim, 2 * act_dim, p.hidden, p.layers)
        self.act_dim = act_dim
        self.min_std = p.min_std
        self.std_offset = math.log(math.expm1(p.init_std))  # softplus(offset) = init_std

    def dist(self, state: Tensor, goal: Tensor) -> tuple[Tensor, Tensor]:
        mean, raw = self.net(torch.cat([state, goal], -1)).chunk(2, -1)
        return mean, nn.functional.softplus(raw + self.std_offset) + self.min_std

    def forward(self, state: Tensor, goal: Tensor, sample: bool = True, generator: torch.Generator | None = None) -> Tensor:
        mean, std = self.dist(state, goal)
        if not sample:
            return torch.tanh(mean)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return torch.tanh(mean + std * eps)


class Value(nn.Module):
    """V(state, c), dense with tanh; c as for the policy."""

    def __init__(self, state_dim: int, cond_dim: int, p: MBACParams):
        super().__init__()
        self.net = mlp(state_dim + cond_dim, 1, p.hidden, p.layers)

    def forward(self, state: Tensor, goal: Tensor) -> Tensor:
        return self.net(torch.cat([state, goal], -1)).squeeze(-1)


class MBACAgent(nn.Module):
    """The frozen model, policy, value function and its target: one checkpointable module."""

    def __init__(self, model: LatentModel, p: MBACParams, command_range: Sequence[Sequence[float]] | None = None,
                 reward_fn: RewardFn | None = None):
        super().__init__()
        self.model = model
        self.reward_fn = reward_fn  # scores decoded next states (``reward=decoded``); None: the reward head
        for q in model.parameters():
            q.requires_grad_(False)
        self.prev_actions = p.prev_actions
        self.gamma = p.gamma
        if p.ramp and model.act_dim % p.ramp:
            raise ConfigError(f"policy ramp={p.ramp} does not divide the {model.act_dim} action dimensions")
        self.ramp = p.ramp
        self.command_dim = model.act_dim // p.ramp if p.ramp else model.act_dim
        cond = model.goal_dim + p.prev_actions * model.act_dim
        self.policy = Policy(model.state_dim, cond, self.command_dim, p)
        # the policy's tanh output maps affinely onto [low, high] per command (``action_range``)
        low, high = (torch.as_tensor(r, dtype=torch.float32) for r in (command_range or ([-1.0], [1.0])))
        self.command_mid, self.command_half = (high + low) / 2, (high - low) / 2
        self.value = Value(model.state_dim, cond, p)
        self.target = Value(model.state_dim, cond, p)  # V' of eq. 3.10, starts as V
        self.target.load_state_dict(self.value.state_dict())
        for q in self.target.parameters():
            q.requires_grad_(False)

    def condition(self, goal: Tensor, prev: Tensor) -> Tensor:
        """[goal, u_{t-k}, ..., u_{t-1}] (prev: (B, k * act_dim), oldest first)."""
        return torch.cat([goal, prev], -1)

    def act(self, state: Tensor, cond: Tensor, u_last: Tensor, sample: bool = True,
            generator: torch.Generator | None = None) -> Tensor:
        """The action in ``state``: the policy's output, or with ``ramp`` the ramp from the
        last sub-command of ``u_last`` (the previous action) to the policy's command,
        sub-command j of ``ramp`` at c_last + (j / ramp) (c - c_last)."""
        return self.command_action(self.policy(state, cond, sample=sample, generator=generator), u_last)

    def command_action(self, y: Tensor, u_last: Tensor) -> Tensor:
        """The action of policy outputs ``y`` in [-1, 1]^command_dim (``act``'s mapping onto
        the command range and its ramp; planners search in this space too)."""
        c = self.command_mid + self.command_half * y
        if not self.ramp:
            return c
        c_last = u_last[:, -self.command_dim :]
        w = torch.arange(1, self.ramp + 1, dtype=c.dtype).div_(self.ramp).view(1, -1, 1)
        return (c_last.unsqueeze(1) + w * (c - c_last).unsqueeze(1)).flatten(1)

    def reward(self, state: Tensor, u: Tensor, goal: Tensor, u_last: Tensor, next_state: Tensor) -> Tensor:
        """The imagined reward of taking ``u`` in ``state``: the reward head's r(z_t, u_t, u_{t-1}, g)
        (eq. 3.6), or with ``reward_fn`` the env's reward of the decoded ``next_state``."""
        if self.reward_fn is None:
            return self.model.reward(state, u, goal, u_last)
        return self.reward_fn(self.model.decode(next_state)[0].clamp(-1.0, 1.0), goal, u, u_last)

    def shift(self, prev: Tensor, u: Tensor) -> Tensor:
        """The previous-action window after taking ``u``."""
        return torch.cat([prev[:, u.shape[-1] :], u], -1) if self.prev_actions else prev


def n_step_targets(rewards: Tensor, last_value: Tensor, gamma: float) -> Tensor:
    """Eq. 3.9 for every step of a rollout: y_t = sum_{i=t}^{H-1} gamma^{i-t} r_i +
    gamma^{H-t} V'(z_H). rewards (B, H), last_value (B,) -> (B, H)."""
    y = last_value
    out = []
    for t in reversed(range(rewards.shape[1])):
        y = rewards[:, t] + gamma * y
        out.append(y)
    return torch.stack(out[::-1], 1)


def discounted_return(rewards: Tensor, last_value: Tensor | None, gamma: float) -> Tensor:
    """Eq. 3.13: sum_{i<H} gamma^i r_i (+ gamma^H V(z_H)). rewards (B, H) -> (B,)."""
    h = rewards.shape[1]
    disc = gamma ** torch.arange(h, dtype=rewards.dtype)
    ret = (rewards * disc).sum(1)
    return ret if last_value is None else ret + gamma**h * last_value


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, rate: float) -> None:
    """Eq. 3.10: phi' <- rate phi + (1 - rate) phi'."""
    for t, s in zip(target.parameters(), source.parameters()):
        t.mul_(1.0 - rate).add_(s, alpha=rate)


def imagine_rollout(agent: MBACAgent, state: Tensor, goal: Tensor, horizon: int, prev: Tensor | None = None,
                    u_last: Tensor | None = None, reward_range: tuple[float, float] | None = None,
                    commands: Tensor | None = None, policy_noise: bool = True, model_noise: bool = True,
                    generator: torch.Generator | None = None):
    """Roll the policy through the model for ``horizon`` steps (eq. 3.7) with reparameterised
    samples. ``prev`` (B, k * act_dim) holds the k actions before the start the policy sees
    (eq. 3.14), ``u_last`` (B, act_dim) the one action before it the reward sees (zeros if None).
    ``reward_range`` clips the predicted rewards to the range seen in the data, so the policy
    gains nothing from driving the model where its reward head extrapolates. ``commands``
    (B, H, command_dim) in [-1, 1] replace the policy's outputs (a planner's candidates);
    ``policy_noise`` / ``model_noise`` false use the policy's mean and the model's mean
    transitions; ``generator`` draws the policy's noise.
    Returns states (B, H+1, S), actions (B, H, A), rewards (B, H) and the policy conditions
    (B, H+1, C) of every state."""
    if prev is None:
        prev = state.new_zeros(state.shape[0], agent.prev_actions * agent.model.act_dim)
    if u_last is None:
        u_last = state.new_zeros(state.shape[0], agent.model.act_dim)
    states, actions, rewards, conds = [state], [], [], [agent.condition(goal, prev)]
    for h in range(horizon):
        if commands is None:
            u = agent.act(state, conds[-1], u_last, sample=policy_noise, generator=generator)
        else:
            u = agent.command_action(commands[:, h], u_last)
        next_state = agent.model.imagine(state, u, sample=model_noise)
        r = agent.reward(state, u, goal, u_last, next_state)
        rewards.append(r if reward_range is None else r.clamp(*reward_range))
        u_last = u
        actions.append(u)
        state = next_state
        prev = agent.shift(prev, u)
        states.append(state)
        conds.append(agent.condition(goal, prev))
    return torch.stack(states, 1), torch.stack(actions, 1), torch.stack(rewards, 1), torch.stack(conds, 1)


def extend_rollout(agent: MBACAgent, rollout: tuple[Tensor, Tensor, Tensor, Tensor], goal: Tensor, prev: Tensor | None,
                   steps: int, reward_range: tuple[float, float] | None = None, **kwargs):
    """``rollout`` (``imagine_rollout``'s four outputs, started with previous actions ``prev``)
    continued for ``steps`` more steps of the same policy: the same as one rollout of the
    summed length drawing the same noise."""
    states, actions, rewards, conds = rollout
    if prev is None:
        prev = states.new_zeros(states.shape[0], agent.prev_actions * agent.model.act_dim)
    for u in actions.unbind(1):
        prev = agent.shift(prev, u)
    more, more_u, more_r, more_c = imagine_rollout(agent, states[:, -1], goal, steps, prev, actions[:, -1], reward_range, **kwargs)
    return (torch.cat([states, more[:, 1:]], 1), torch.cat([actions, more_u], 1), torch.cat([rewards, more_r], 1),
            torch.cat([conds, more_c[:, 1:]], 1))


@torch.no_grad()
def imagined_goal_distance(agent: MBACAgent, state: Tensor, goal: Tensor, horizon: int, achieved: slice, target: slice,
                           prev: Tensor | None = None, u_last: Tensor | None = None) -> Tensor:
    """How far the policy's mean rollout gets from its goal inside the model (the model's mean
    transitions): the distance between the decoded features ``achieved`` (e.g. the end
    effector's position) and the goal features ``target``, in normalised units, at every
    state of the rollout, (B, horizon + 1). With panda-sim's ranges a normalised position
    unit is a metre."""
    states, *_ = imagine_rollout(agent, state, goal, horizon, prev, u_last, policy_noise=False, model_noise=False)
    return (agent.model.decode(states)[0][..., achieved] - goal[:, None, target]).norm(dim=-1)


def pool_order(data: Sequences, k: int):
    """The order of the start-state pool: (length, chunk of episode indices) batches of
    equal-length episodes, each episode's steps k-1 .. T-1 in turn."""
    by_length: dict[int, list[int]] = {}
    for i, u in enumerate(data.u):
        if len(u) >= k:
            by_length.setdefault(len(u), []).append(i)
    for t, idx in by_length.items():
        for chunk in (idx[j : j + FILTER_BATCH] for j in range(0, len(idx), FILTER_BATCH)):
            yield t, chunk


def pool_episodes(data: Sequences, k: int):
    """(raw observations, slice of the pool's steps) of every episode, in pool order; needs
    ``data.raw`` (indexed by episode id)."""
    for t, chunk in pool_order(data, k):
        for i in chunk:
            yield data.raw[data.ids[i]].observations, slice(k - 1, t)


def achieved_goal_pool(data: Sequences, achieved_goal, k: int = 1) -> tuple[Tensor, Tensor]:
    """For every entry of the start-state pool (``filtered_start_states`` order): the
    normalised goal features that the recorded observation at its step already achieves
    (``achieved_goal``: an env's, raw observations with leading axes -> {goal stream: raw
    value}), and the pool index of its episode's last entry. Needs ``data.raw``."""
    norm = Normaliser(data.robot)
    goals, ends, n = [], [], 0
    for obs, steps in pool_episodes(data, k):
        goals.append(norm.flatten(achieved_goal({name: np.asarray(v)[steps] for name, v in obs.items()}), goal=True))
        n += len(goals[-1])
        ends += [n - 1] * len(goals[-1])
    return torch.as_tensor(np.concatenate(goals), dtype=torch.float32), torch.as_tensor(ends)


@torch.no_grad()
def filtered_start_states(model: LatentModel, data: Sequences, prev_actions: int = 0) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Latent states filtered (posterior means) at every step of every episode, the goal at
    each, the ``prev_actions`` actions before each and the one action before each (zeros
    before the episode): the pool imagined rollouts start from. (N, state_dim),
    (N, goal_dim), (N, prev_actions * act_dim), (N, act_dim)."""
    states, goals, prevs, lasts = [], [], [], []
    k = getattr(model.params, "init_steps", 1)
    for t, chunk in pool_order(data, k):  # episodes of one length filter as one batch
        xs = torch.from_numpy(np.stack([data.x[i][:t] for i in chunk]))
        us = torch.from_numpy(np.stack([data.u[i] for i in chunk]))
        states.append(model.filter(xs, us, sample=False)[:, k - 1 :].flatten(0, 1))
        goals.append(torch.from_numpy(np.stack([data.g[i][k - 1 : t] for i in chunk])).flatten(0, 1))
        u = us.numpy()  # (B, t, A); the windows of actions before each step, for the chunk at once
        padded = np.concatenate([np.zeros((len(chunk), prev_actions, u.shape[2]), np.float32), u], 1)
        window = np.arange(k - 1, t)[:, None] + np.arange(prev_actions)
        prevs.append(torch.from_numpy(padded[:, window].reshape(len(chunk) * len(window), prev_actions * u.shape[2])))
        lasts.append(torch.from_numpy(np.concatenate([np.zeros_like(u[:, :1]), u], 1)[:, k - 1 : t].reshape(-1, u.shape[2])))
    if not states:
        raise UsageError("no episode is long enough to filter a start state")
    return torch.cat(states), torch.cat(goals), torch.cat(prevs), torch.cat(lasts)


@dataclass
class PolicyFitResult:
    checkpoint: str
    steps: int
    start_step: int
    seconds: float
    metrics: dict[str, float]
    dropped_episodes: int = 0

    def as_dict(self) -> dict[str, Any]:
        rate = (self.steps - self.start_step) / self.seconds if self.seconds > 0 else float("nan")
        return {"checkpoint": self.checkpoint, "algo": "mbac", "steps": self.steps, "resumed_from": self.start_step,
                "seconds": round(self.seconds, 2), "steps_per_s": round(rate, 2),
                "dropped_episodes": self.dropped_episodes, **self.metrics}


def _achieved_goal_fn(env_id: str, data: Sequences):
    """The env's ``achieved_goal`` for hindsight goals (a clear error where it has none or
    the recorded episodes are not in memory)."""
    if data.raw is None:
        raise UsageError("hindsight_goals needs the recorded episodes (Sequences with keep_raw)")
    try:
        fn = getattr(env_class(env_id), "achieved_goal", None)  # a staticmethod: no env to build
    except UsageError:
        raise UsageError(f"hindsight_goals: the datasets' env {env_id!r} is not known here") from None
    if fn is None:
        raise UsageError(f"hindsight_goals: env {env_id} exposes no achieved_goal")
    return fn


def data_command_range(actions: Sequence[np.ndarray], ramp: int = 0, tail: float = 0.5) -> list[list[float]]:
    """[low, high] per command: the ``tail``-percent and (100 - ``tail``)-percent points of
    the data's actions, with ``ramp`` the sub-commands of a channel pooled."""
    u = np.concatenate(list(actions))
    if ramp:
        u = u.reshape(-1, u.shape[1] // ramp)
    low, high = np.percentile(u, [tail, 100 - tail], axis=0)
    return [low.tolist(), high.tolist()]


def build_agent(meta: MBACPolicyMeta, path: str | Path) -> MBACAgent:
    """An agent with the architecture the metadata of the policy checkpoint at ``path``
    describes (random weights)."""
    model = recorded_model(meta.model_fit_config, meta.model_dims, path, "model_fit_config")
    params = recorded_params(meta, path)
    return MBACAgent(model, params, meta.command_range, reward_function(params, meta.env_id, meta.robot))


RewardFn = Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]
"""r(decoded next state x (B, obs_dim), goal (B, goal_dim), u_t, u_{t-1}) on normalised quantities."""


def feature_slices(robot: RobotConfig, goal: bool) -> dict[str, slice]:
    """The columns of each state stream (``goal`` false) or goal stream (true) in the
    normalised feature vectors."""
    out, i = {}, 0
    for s in robot.streams:
        if s.goal == goal:
            out[s.name] = slice(i, i + robot.step_feature_dim(s))
            i += robot.step_feature_dim(s)
    return out


def reward_function(params: MBACParams, env_id: str | None, robot: RobotConfig) -> RewardFn | None:
    """``reward=decoded``: the env's ``feature_reward`` (eq. 3.16 for panda-sim) on the decoded
    state and goal streams, its action terms weighted by ``action_weight`` (the part that
    vanishes at zero actions) and, with ``state_cost=root``, its state cost c under a square
    root, eps - sqrt(c + eps^2); None for ``reward=head``. One line where the env has none."""
    if params.reward == "head":
        return None
    try:
        cls = env_class(env_id) if env_id else None
    except UsageError:
        cls = None
    bind = getattr(cls, "robot_feature_reward", None)  # a reward of this robot config's features (drone-sim)
    fn = bind(robot) if bind is not None else getattr(cls, "feature_reward", None)
    if fn is None:
        raise UsageError(f"mbac.reward=decoded: the data's env {env_id!r} defines no feature_reward; use mbac.reward=head")
    state, goal = feature_slices(robot, False), feature_slices(robot, True)
    try:
        fn({n: torch.zeros(1, c.stop - c.start) for n, c in state.items()},
           {n: torch.zeros(1, c.stop - c.start) for n, c in goal.items()}, torch.zeros(1, robot.action_dim), torch.zeros(1, robot.action_dim))
    except KeyError as e:
        raise UsageError(f"mbac.reward=decoded: the robot config has no stream {e.args[0]!r} that {env_id}'s reward needs; use mbac.reward=head") from None

    w, root, eps = params.action_weight, params.state_cost == "root", params.root_eps

    def reward(x: Tensor, g: Tensor, u: Tensor, u_prev: Tensor) -> Tensor:
        xs, gs = {n: x[..., c] for n, c in state.items()}, {n: g[..., c] for n, c in goal.items()}
        r = fn(xs, gs, u, u_prev)
        if w == 1.0 and not root:
            return r
        still = fn(xs, gs, torch.zeros_like(u), torch.zeros_like(u_prev))  # the state's part alone, -c
        shaped = eps - torch.sqrt((-still).clamp_min(0) + eps**2) if root else still
        return shaped + w * (r - still)

    return reward


def recorded_params(meta: MBACPolicyMeta, path: str | Path) -> MBACParams:
    """The ``MBACParams`` a policy checkpoint records; one line where they are damaged."""
    try:
        return MBACParams(**meta.params)
    except ValidationError as e:
        raise CheckpointError(f"{path}: damaged checkpoint metadata: params: {format_validation_error(e)}") from None


class MBACUpdate:
    """MBAC's update rule for ``Trainer`` (Algorithm 1's inner loop): imagined rollouts of
    ``horizon`` steps from random entries of the start-state pool, the policy by gradient
    ascent on eq. 3.13, the value on the targets of eq. 3.9, the target network by eq. 3.10."""

    def __init__(self, agent: MBACAgent, params: MBACParams, pool: tuple[Tensor, Tensor, Tensor, Tensor],
                 hindsight: tuple[Tensor, Tensor] | None, reward_range: tuple[float, float] | None,
                 value_range: tuple[float, float], rng: np.random.Generator, meta: MBACPolicyMeta, last: dict[str, float]):
        self.agent, self.params, self.pool, self.hindsight = agent, params, pool, hindsight
        self.reward_range, self.value_range, self.rng, self.meta, self.last = reward_range, value_range, rng, meta, last
        self.opts = Optimizers(policy=adam(agent.policy.parameters(), params.policy_lr),
                               value=adam(agent.value.parameters(), params.value_lr))

    def step(self, step: int) -> dict[str, float]:
        agent, params, rng = self.agent, self.params, self.rng
        pool_states, pool_goals, pool_prev, pool_last = self.pool
        idx = torch.from_numpy(rng.integers(0, len(pool_states), params.batch_size))
        z0, goal = pool_states[idx], pool_goals[idx]
        if self.hindsight is not None:  # a goal the recording reached 0..hindsight_steps steps later
            ach_goals, ach_ends = self.hindsight
            later = torch.minimum(idx + torch.from_numpy(rng.integers(0, params.hindsight_steps + 1, len(idx))), ach_ends[idx])
            swap = torch.from_numpy(rng.random(len(idx)) < params.hindsight_goals)
            goal = torch.where(swap.unsqueeze(1), ach_goals[later], goal)
        h = params.horizon
        states, actions, rewards, conds = imagine_rollout(agent, z0, goal, h, pool_prev[idx], pool_last[idx], self.reward_range)
        last_v = agent.value(states[:, -1], conds[:, -1]).clamp(*self.value_range) if params.critic == "value" else None
        ret = discounted_return(rewards, last_v, params.gamma)
        v_states, _, v_rewards, v_conds = states, actions, rewards, conds
        if params.critic == "value" and params.value_horizon > h:  # the value's targets only: no gradient
            with torch.no_grad():
                v_states, _, v_rewards, v_conds = extend_rollout(agent, (states, actions, rewards, conds), goal, pool_prev[idx],
                                                                 params.value_horizon - h, self.reward_range)
        policy_loss = -ret.mean()
        if not math.isfinite(policy_loss.item()):
            raise Diverged("policy objective", policy_loss.item())
        self.opts["policy"].zero_grad(set_to_none=True)
        policy_loss.backward()
        self.opts["policy"].step()
        value_loss = torch.zeros(())
        if params.critic == "value":
            with torch.no_grad():
                y = n_step_targets(v_rewards, agent.target(v_states[:, -1], v_conds[:, -1]).clamp(*self.value_range), params.gamma)
            value_loss = ((agent.value(v_states[:, :-1].detach(), v_conds[:, :-1].detach()) - y) ** 2).mean()
            self.opts["value"].zero_grad(set_to_none=True)
            value_loss.backward()
            self.opts["value"].step()
            soft_update(agent.target, agent.value, params.target_rate)
        with torch.no_grad():
            _, std = agent.policy.dist(z0, conds[:, 0])
        self.last = {"imagined_return": ret.mean().item(), "imagined_reward": rewards.mean().item(),
                     "value_loss": value_loss.item(), "policy_std": std.mean().item()}
        return self.last

    def record(self, done: int, metrics: dict[str, float], steps_per_s: float) -> dict[str, Any]:
        return dict(metrics)

    def state(self, done: int):
        return self.meta.model_copy(update={"step": done, "metrics": self.last}), self.agent, self.opts

    def close(self) -> None:
        pass


def clip_ranges(data: Sequences, params: MBACParams) -> tuple[tuple[float, float] | None, tuple[float, float]]:
    """The ranges MBAC clips imagined rewards (``clip_reward``, the reward head only; None:
    unclipped) and bootstrapped values (``clip_value``) to: the data's rewards and their
    discounted sums, the values a policy can bootstrap from (and not beyond)."""
    rewards_seen = np.concatenate(data.r)
    seen = (float(rewards_seen.min()), float(rewards_seen.max()))
    reward_range = seen if params.clip_reward and params.reward == "head" else None
    value_range = tuple(r / (1.0 - params.gamma) for r in seen) if params.clip_value and params.gamma < 1 else (-math.inf, math.inf)
    return reward_range, value_range


@locks_output("out")
def fit_policy(
    model_path: str | Path | None,
    datasets: Sequence[str | Path],
    out: str | Path,
    steps: int,
    preset: str = "small",
    overrides: dict[str, Any] | None = None,
    seed: int = 0,
    resume: bool = False,
    on_step: OnStep | None = None,
    refresh_model: bool = False,
    data: Sequences | None = None,
    on_bad_sample: str = "error",
) -> PolicyFitResult:
    """Train an MBAC policy offline on a fixed model and dataset (``MBACUpdate`` run by
    ``Trainer``). With ``resume`` the policy continues from ``out`` (its optimizers restored,
    the random streams seeded by (seed, step)); ``refresh_model`` then also swaps in
    the current weights of the model checkpoint (the learn-to-control loop refits both).
    ``data``: the datasets' sequences already in memory, used instead of reading them;
    ``on_bad_sample``: episodes with NaN or Inf values raise (``error``) or are left out
    (``drop``, counted in the result). Holds ``output_lock(out)`` throughout; drops the
    records of ``out`` in ``metrics.jsonl`` logged after the step it starts from."""
    out = Path(out)
    start_step = 0
    env_id = read_header(datasets[0]).env_id if datasets else None  # the env the data come from
    if resume:
        ck = read_checkpoint(out, kind="mbac-policy")
        meta = ck.meta
        agent = build_agent(meta, out)
        params = recorded_params(meta, out)
        load_weights(agent, ck.model_state, out)
        if refresh_model:
            model, model_meta = load_model(model_path)
            load_weights(agent.model, model.state_dict(), model_path, into=f"the model inside {out}")
            meta.model_step = model_meta.step
        start_step, seed = meta.step, meta.seed
    else:
        params = resolve_params(preset, overrides or {}, env_id=env_id)
        model, model_meta = load_model(model_path)
        agent = None  # built once the data are read (``action_range``)
        meta = MBACPolicyMeta(params=params.model_dump(), model_checkpoint=str(model_path), model_kind=model_meta.model,
                              model_fit_config=model_meta.fit_config, model_dims=model_meta.dims, model_step=model_meta.step,
                              robot_config=model_meta.robot_config, seed=seed, step=0, env_id=env_id)
    if params.threads:
        torch.set_num_threads(params.threads)
    if data is None:  # read through the model's robot config (it may use a subset of the streams)
        data = Sequences.from_datasets(datasets, robot=meta.robot,
                                       keep_raw=params.hindsight_goals > 0, on_bad_sample=on_bad_sample)
    if json.loads(data.robot.to_json()) != meta.robot_config:
        raise UsageError(f"{datasets[0]}: recorded with another robot config than the model was trained on")
    meta = meta.model_copy(update={"datasets": [str(p) for p in datasets], "env_id": env_id})
    if agent is None:
        if params.action_range == "data":
            meta.command_range = data_command_range(data.u, params.ramp)
        check_fits_in_memory(lambda: MBACAgent(model, params, meta.command_range), "the MBAC policy and value networks")
        torch.manual_seed(seed)  # the initial weights: torch's own seed differs per process
        agent = MBACAgent(model, params, meta.command_range, reward_function(params, env_id, meta.robot))
    agent.model.eval()
    pool = filtered_start_states(agent.model, data, params.prev_actions)
    hindsight = None
    if params.hindsight_goals > 0:
        hindsight = achieved_goal_pool(data, _achieved_goal_fn(meta.env_id, data), getattr(agent.model.params, "init_steps", 1))
    reward_range, value_range = clip_ranges(data, params)
    torch.manual_seed(seed + start_step)  # MBAC's resume rule: the random streams start from (seed, step)
    rng = np.random.default_rng([seed, start_step])
    update = MBACUpdate(agent, params, pool, hindsight, reward_range, value_range, rng, meta,
                        dict(meta.metrics or {}) if resume else {})
    if resume:
        restore(ck, update.opts, rng_streams=False)
    trainer = Trainer(out, start_step, resume, params.log_every, params.checkpoint_every, {"algo": "mbac"}, on_step=on_step)
    last = trainer.run(update, steps, save_if_idle=not resume or refresh_model)
    if steps <= start_step:  # nothing trained: the metrics the checkpoint holds
        last = update.last
    return PolicyFitResult(str(out), max(steps, start_step), start_step, trainer.seconds, last, data.dropped)


class MBACRuntime:
    """An MBAC policy acting in an environment: the model's online filter gives the belief,
    the policy acts on [belief state, goal] (collector ``CollectionPolicy`` protocol). The
    filter is ``online_filter``'s: ``FastFilter`` for an SLDS-DVBF, the model's own
    ``filter_step`` for the others or with ``fast_filter=False`` (the same states, slower)."""

    name = "mbac"

    def __init__(self, agent: MBACAgent, robot: RobotConfig, deterministic: bool, source: str,
                 meta: MBACPolicyMeta | None = None, fast_filter: bool = True):
        self.agent = agent.eval()
        self.robot_config = robot
        self.norm = Normaliser(robot)
        self.deterministic = deterministic
        self.source = source
        self.meta = meta
        self.filter = online_filter(agent.model, fast=fast_filter)
        self.windows = StepWindows(robot)
        self._gen = torch.Generator().manual_seed(0)
        self.planner = None  # acts instead of the policy where set (``control.planner.attach_planner``)
        self.reset(np.random.default_rng(0), None)

    @classmethod
    def from_checkpoint(cls, source: str | Path | Checkpoint, deterministic: bool = True, fast_filter: bool = True) -> "MBACRuntime":
        """The policy of a checkpoint file, or of one already read."""
        ck = read_checkpoint(source, kind="mbac-policy")
        agent = build_agent(ck.meta, ck.path)
        load_weights(agent, ck.model_state, ck.path)
        return cls(agent, ck.meta.robot, deterministic, str(ck.path), ck.meta, fast_filter)

    def params(self) -> dict[str, Any]:
        planner = {"planner": self.planner.params()} if self.planner is not None else {}
        return {"checkpoint": self.source, "deterministic": self.deterministic, **planner}

    def reset(self, rng: np.random.Generator, observation) -> None:
        self._gen.manual_seed(int(rng.integers(2**62)))
        if self.planner is not None:
            self.planner.reset(self._gen)
        self.windows.reset()
        self.filter.reset()
        self.prev = torch.zeros(1, self.agent.model.act_dim)
        self.window = torch.zeros(1, self.agent.prev_actions * self.agent.model.act_dim)

    @torch.inference_mode()
    def act(self, observation) -> np.ndarray:
        observation = self.windows(observation)
        x = self.norm.flatten(observation, goal=False)
        has_goal = any(s.goal for s in self.norm.config.streams)
        g = torch.as_tensor(self.norm.flatten(observation, goal=True), dtype=torch.float32).reshape(1, -1) if has_goal else torch.zeros(1, 0)
        state = torch.as_tensor(self.filter.step(self.prev[0].numpy(), x), dtype=torch.float32).reshape(1, -1)
        cond = self.agent.condition(g, self.window)
        if self.planner is not None:
            u = self.planner.plan(state, g, self.window, self.prev)
        else:
            u = self.agent.act(state, cond, self.prev, sample=not self.deterministic, generator=self._gen)
        self.prev = u
        self.window = self.agent.shift(self.window, u)
        return self.norm.denormalise_action(u[0].numpy())
