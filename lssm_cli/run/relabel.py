"""Goal relabellers built from an env: the datasets' env supplies the reward
(``compute_reward``) and, for hindsight goals, the goal a step achieves (``achieved_goal``);
``lssm_cli.data.relabel.GoalRelabeller`` does the relabelling (thesis 3.5.1)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import gymnasium

from lssm_cli.data.relabel import GoalRelabeller
from lssm_cli.data.sequences import Sequences
from lssm_cli.data.store import load_episodes, read_header
from lssm_cli.envs import make_env
from lssm_cli.errors import UsageError


def env_relabeller(datasets: Sequence[str | Path], data: Sequences, share: float,
                   hindsight: float = 0.0) -> tuple[GoalRelabeller, gymnasium.Env]:
    """Goal relabelling with the reward of the datasets' env (``make_relabeller`` of
    ``lssm_cli.models.train.fit``); returns it and the env (to close after training). The
    recorded episodes come from ``data.raw`` (``from_datasets(keep_raw=True)``), else from
    ``datasets``, indexed by ``data.ids``."""
    env_id = read_header(datasets[0]).env_id
    try:
        env = make_env(env_id, robot_config=data.robot)
    except UsageError:
        raise UsageError(f"train.relabel_goals: the datasets' env {env_id!r} is not known here") from None
    reward = getattr(env.unwrapped, "compute_reward", None)
    if reward is None:
        env.close()
        raise UsageError(f"train.relabel_goals: env {env_id} exposes no compute_reward")
    achieved = getattr(env.unwrapped, "achieved_goal", None)
    if hindsight and achieved is None:
        env.close()
        raise UsageError(f"train.relabel_hindsight: env {env_id} exposes no achieved_goal")
    episodes = data.raw if data.raw is not None else [ep for p in datasets for ep in load_episodes(p)]
    return GoalRelabeller(data.robot, episodes, reward, share, hindsight, achieved), env
