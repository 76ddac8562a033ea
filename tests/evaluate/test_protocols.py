"""Table 3.6's summary of evaluation episodes (``summarise_episodes``) against a hand computation."""

import numpy as np
import pytest

from lssm_cli.data import Episode
from lssm_cli.evaluate.protocols import summarise_episodes


def _episode(rewards, pos_m, ori_deg, terminated=False):
    """An episode whose position / orientation errors pass through ``pos_m`` / ``ori_deg``
    (reset value first, one per step after)."""
    t = len(rewards)
    term, trunc = np.zeros(t, bool), np.zeros(t, bool)
    (term if terminated else trunc)[-1] = True
    return Episode(observations={"position": np.zeros((t + 1, 1))}, actions=np.zeros((t, 1)), rewards=np.array(rewards, float),
                   terminations=term, truncations=trunc,
                   infos={"position_error": np.array(pos_m, float), "orientation_error": np.array(ori_deg, float)})


def test_success_and_final_errors_match_a_hand_computation():
    eps = [
        _episode([-1.0, -2.0], [0.5, 0.2, 0.03], [90.0, 30.0, 10.0]),   # 3 cm, 10 deg: success
        _episode([-4.0, -1.0], [0.5, 0.01, 0.05], [90.0, 5.0, 15.0]),   # 5 cm, 15 deg: success (the bounds count)
        _episode([-3.0, -3.0], [0.4, 0.0, 0.06], [20.0, 1.0, 1.0]),     # 6 cm: fails, though it passed the goal
        _episode([-0.5], [0.3, 0.01], [50.0, 40.0], terminated=True),    # 1 cm but 40 deg: fails
    ]
    s = summarise_episodes(eps, seed=7)
    returns = [-3.0, -5.0, -6.0, -0.5]
    assert s["returns"] == returns and s["episodes"] == 4 and s["seed"] == 7
    assert s["return_mean"] == pytest.approx(-14.5 / 4) and s["return_std"] == pytest.approx(np.std(returns))
    assert s["episode_length_mean"] == pytest.approx(7 / 4) and s["terminated"] == 1
    assert s["final_position_error_cm"]["mean"] == pytest.approx((3 + 5 + 6 + 1) / 4)
    assert s["final_position_error_cm"]["median"] == pytest.approx((3 + 5) / 2)
    assert s["final_orientation_error_deg"] == pytest.approx({"mean": (10 + 15 + 1 + 40) / 4, "median": (10 + 15) / 2})
    assert s["success"] == {"rate": 0.5, "position_cm": 5.0, "orientation_deg": 15.0}
    looser = summarise_episodes(eps, success_cm=6.0, success_deg=45.0)["success"]
    assert looser["rate"] == 1.0


def test_without_an_orientation_only_the_position_decides():
    eps = [_episode([-1.0], [0.1, 0.02], [0.0, 0.0]), _episode([-1.0], [0.1, 0.2], [0.0, 0.0])]
    for e in eps:
        del e.infos["orientation_error"]
    s = summarise_episodes(eps)
    assert "final_orientation_error_deg" not in s
    assert s["success"] == {"rate": 0.5, "position_cm": 5.0, "orientation_deg": None}
