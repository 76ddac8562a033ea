"""Policy evaluation on fixed evaluation seeds (thesis Table 3.6 protocol).

Episode i is reset with the seed derived from (seed, i) exactly as in collection, so every
method meets the same start states and goals; ``lssm_cli.evaluate.protocols`` scores them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from lssm_cli.data.store import Episode
from lssm_cli.evaluate.protocols import summarise_episodes
from lssm_cli.run.collect import episode_seeds, run_episode


def evaluate_policy(
    policy,
    env,
    episodes: int = 100,
    seed: int = 0,
    success_cm: float = 5.0,
    success_deg: float = 15.0,
    on_episode: Callable[[int, Episode], None] | None = None,
) -> tuple[dict[str, Any], list[Episode]]:
    """Run ``policy`` (``CollectionPolicy`` protocol) for ``episodes`` episodes in ``env``;
    returns the summary (``summarise_episodes``) and the episodes (for plots).
    ``on_episode(done, episode)`` after each."""
    eps = []
    for i in range(episodes):
        env_seed, rng = episode_seeds(seed, i)
        eps.append(run_episode(env, policy, env_seed, rng))
        if on_episode is not None:
            on_episode(i + 1, eps[-1])
    return summarise_episodes(eps, seed, success_cm, success_deg), eps
