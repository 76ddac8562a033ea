"""Goal relabelling of training windows (thesis section 3.5.1).

"For each subsequence, we augmented the data set by overwriting the recorded goal marker
position by a randomly drawn one, increasing the diversity of observed goals. Accordingly,
we recomputed the observed reward to match the new goal."

The new goal is the goal recorded at a random step of a random episode of the same data
(so it is a goal the task can pose, with no env-specific sampler needed); the rewards come
from the env's own ``compute_reward(obs, action, prev_action)`` on the raw observations
after each action with the goal streams overwritten: any env that exposes its reward that
way can be relabelled.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from lssm_cli.config.normalise import Normaliser
from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.batch import Batch
from lssm_cli.data.store import Episode
from lssm_cli.errors import UsageError

RewardFn = Callable[[dict, np.ndarray, np.ndarray], np.ndarray]


class GoalRelabeller:
    """Replace the goal of a share of a batch's windows and recompute their rewards.

    Args:
        robot: the config the sequences were normalised with (its goal streams are replaced).
        episodes: the raw episodes, indexed like the sequences' ``ids``.
        compute_reward: ``(obs, action, prev_action) -> rewards`` with leading batch axes,
            raw obs after the action, physical actions (an env's ``compute_reward``).
        share: probability that a window is relabelled.
        hindsight: probability that a relabelled window's goal is the one achieved at a
            random step of the same window (``achieved_goal``: raw one-step observation ->
            {goal stream: raw value}, an env's ``achieved_goal``) instead of one recorded
            elsewhere; such windows hold steps at and near the goal, which goals drawn at
            random rarely give.
    """

    def __init__(self, robot: RobotConfig, episodes: Sequence[Episode], compute_reward: RewardFn, share: float,
                 hindsight: float = 0.0, achieved_goal=None):
        if hindsight and achieved_goal is None:
            raise UsageError("hindsight relabelling needs the env's achieved_goal")
        self.hindsight, self.achieved_goal = hindsight, achieved_goal
        self.goals = [s.name for s in robot.streams if s.goal]
        if not self.goals:
            raise UsageError(f"robot config {robot.name} has no goal stream to relabel")
        self.robot, self.episodes, self.compute_reward, self.share = robot, episodes, compute_reward, share
        self.norm = Normaliser(robot)
        self._zero_action = self.norm.denormalise_action(np.zeros(robot.action_dim))

    def _goal_at(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        ep = self.episodes[int(rng.integers(len(self.episodes)))]
        t = int(rng.integers(ep.num_steps + 1))
        return {g: np.asarray(ep.observations[g][t]) for g in self.goals}

    def window(self, episode: int, start: int, length: int, goal: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Rewards (length,) and normalised goal features (length, goal_dim) of a window
        with ``goal`` in place of the recorded one."""
        ep = self.episodes[episode]
        steps = slice(start, start + length)
        obs = {k: np.asarray(v)[start + 1 : start + length + 1] for k, v in ep.observations.items() if k not in self.goals}
        obs.update({g: np.broadcast_to(v, (length, *np.shape(v))) for g, v in goal.items()})
        actions = np.asarray(ep.actions[steps], dtype=np.float64)
        prev = np.concatenate([ep.actions[start - 1 : start] if start > 0 else self._zero_action[None], ep.actions[start : start + length - 1]])
        rewards = np.asarray(self.compute_reward(obs, actions, prev), dtype=np.float32).reshape(length)
        g = self.norm.flatten({k: np.broadcast_to(v, (length, *np.shape(v))) for k, v in goal.items()}, goal=True)
        return rewards, g.astype(np.float32)

    def __call__(self, batch: Batch, episodes: Sequence[int], starts: Sequence[int], rng: np.random.Generator) -> Batch:
        """``batch`` with a share of its windows (episode ids, start steps) relabelled."""
        r, g = batch.r.clone(), batch.g.clone()
        length = batch.r.shape[1]
        for b in np.flatnonzero(rng.random(len(episodes)) < self.share):
            ep, start = int(episodes[b]), int(starts[b])
            if self.hindsight and rng.random() < self.hindsight:
                t = start + 1 + int(rng.integers(length))  # an observation after one of the window's actions
                goal = self.achieved_goal({k: np.asarray(v)[t] for k, v in self.episodes[ep].observations.items()})
            else:
                goal = self._goal_at(rng)
            rewards, goal = self.window(ep, start, length, goal)
            r[b], g[b] = torch.from_numpy(rewards), torch.from_numpy(goal)
        return Batch(batch.x, batch.u, r, g, batch.u_prev)
