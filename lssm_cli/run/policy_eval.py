"""Policy evaluation on fixed evaluation seeds (thesis Table 3.6 protocol).

Episode i is reset with the seed derived from (seed, i) exactly as in collection, so every
method meets the same start states and goals. Reported: the mean return over episodes
(``return_mean``), the final position error in cm and orientation error in degrees (from
the env's ``info``, where it provides them), and the success rate: the share of episodes
ending within ``success_cm`` and ``success_deg`` of the goal.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lssm_cli.data.collect import episode_seeds, run_episode
from lssm_cli.data.store import Episode


def evaluate_policy(
    policy,
    env,
    episodes: int = 100,
    seed: int = 0,
    success_cm: float = 5.0,
    success_deg: float = 15.0,
) -> tuple[dict[str, Any], list[Episode]]:
    """Run ``policy`` (``CollectionPolicy`` protocol) for ``episodes`` episodes in ``env``;
    returns the summary and the episodes (for plots)."""
    eps = []
    for i in range(episodes):
        env_seed, rng = episode_seeds(seed, i)
        eps.append(run_episode(env, policy, env_seed, rng))
    returns = np.array([e.rewards.sum() for e in eps])
    out: dict[str, Any] = {
        "episodes": episodes,
        "seed": seed,
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "returns": returns.tolist(),
        "episode_length_mean": float(np.mean([e.num_steps for e in eps])),
        "terminated": int(sum(bool(e.terminations.any()) for e in eps)),
    }
    pos = [float(e.infos["position_error"][-1]) * 100 for e in eps if "position_error" in e.infos]
    ori = [float(e.infos["orientation_error"][-1]) for e in eps if "orientation_error" in e.infos]
    if pos:
        out["final_position_error_cm"] = {"mean": float(np.mean(pos)), "median": float(np.median(pos))}
    if ori:
        out["final_orientation_error_deg"] = {"mean": float(np.mean(ori)), "median": float(np.median(ori))}
    if pos:
        ok = np.array(pos) <= success_cm
        if ori:
            ok &= np.array(ori) <= success_deg
        out["success"] = {"rate": float(ok.mean()), "position_cm": success_cm, "orientation_deg": success_deg if ori else None}
    return out, eps
