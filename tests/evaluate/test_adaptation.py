"""The adaptation protocol (figure 2.9) against a hand computation: a constant-velocity
filter with an m-step memory on a scalar ramp whose slope changes at t_c, and the static
baseline; change steps read from recorded parameters; no change, no spike."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.sequences import Sequences
from lssm_cli.data.store import Episode
from lssm_cli.errors import UsageError
from lssm_cli.evaluate.adaptation import (
    adaptation_curves,
    adaptation_summary,
    change_steps,
    launch_errors,
    recovery_step,
)
from lssm_cli.models.base import LatentModel

M, A, B = 4, 0.01, 0.02  # the filter's memory; the ramp's slope before and after the change


class VelocityModel(LatentModel):
    """State [x_t, v_t] with v_t = (x_t - x_{t-m}) / m, the mean increment over the last m
    steps; imagine moves x by v and keeps v: predicts x_{t+h} = x_t + h v_t, exactly."""

    name, Params, presets = "velocity", None, {}

    def __init__(self, m: int):
        torch.nn.Module.__init__(self)
        self.params, self.m = None, m
        self.obs_dim, self.act_dim, self.goal_dim = 1, 1, 0
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    @property
    def state_dim(self):
        return 2

    def filter(self, x, u, sample=False):
        assert u.shape[:2] == x.shape[:2]  # u_t after x_t (base.LatentModel)
        past = torch.cat([x[:, :1].expand(-1, self.m, -1), x], 1)[:, : x.shape[1]]  # x_{t-m}, x_0 before the start
        return torch.cat([x, (x - past) / self.m], -1)

    def imagine(self, state, u, sample=True):
        return torch.stack([state[:, 0] + state[:, 1], state[:, 1]], -1)

    def decode(self, state):
        return state[..., :1], torch.full_like(state[..., :1], 1e-3)

    def loss(self, batch, step=0):
        raise NotImplementedError

    def initial_belief(self, batch_size):
        raise NotImplementedError

    def filter_step(self, belief, u_prev, x, sample=False):
        raise NotImplementedError

    def reward(self, state, u, g, u_prev):
        raise NotImplementedError


ROBOT = RobotConfig(name="ramp", control_period=0.1, actions=[{"name": "u", "low": -1.0, "high": 1.0}],
                    streams=[{"name": "position", "dim": 1, "period": 0.1, "unit": "m", "ranges": [[-1.0, 1.0]]}])


def ramps(change_at, steps: int = 100, starts=(0.0, -0.3, 0.2), after: float = B) -> Sequences:
    """x_{i+1} = x_i + v_i, v_i = A before ``change_at`` (per episode; None: never), ``after`` from it."""
    xs = []
    for c, x0 in zip(change_at, starts):
        v = np.full(steps, A) if c is None else np.where(np.arange(steps) < c, A, after)
        xs.append((x0 + np.r_[0.0, np.cumsum(v)])[:, None].astype(np.float32))
    n = len(xs)
    return Sequences(ROBOT, xs, [np.zeros((steps, 1), np.float32)] * n, [np.zeros(steps, np.float32)] * n,
                     [np.zeros((steps + 1, 0), np.float32)] * n)


def hand_model_error(r: int, h: int) -> float:
    """|error| of x_{t+h} from launch offset r = t - t_c: the prediction crossing the change
    misses (h + r)(B - A); after it the m-step memory still holds m - r old increments."""
    if r <= -h:
        return 0.0
    if r <= 0:
        return (h + r) * (B - A)
    return h * (B - A) * max(0, M - r) / M


def hand_static_error(r: int, h: int) -> float:
    """|x_{t+h} - x_t|: h A before, h B after, the mix while crossing."""
    return min(h, max(0, -r)) * A + min(h, max(0, h + r)) * B


CHANGE = [40, 45, 52]  # a different t_c per episode: the curves align them


def test_curves_and_recovery_match_the_hand_computation():
    data, control = ramps(CHANGE), ramps([None] * 3)
    c = adaptation_curves(VelocityModel(M), data, CHANGE, control=control, horizons=(1, 10), before=20, samples=2)
    r = np.array(c["offsets"])
    assert r[0] == -20 and r[-1] == 100 - 10 - 52  # the most every episode covers: x_100 from x_90
    assert c["change_at"] == CHANGE and c["change_episodes"] == c["control_episodes"] == 3
    for h in (1, 10):
        np.testing.assert_allclose(c["model"]["change"][str(h)], [hand_model_error(o, h) for o in r], atol=1e-6)
        np.testing.assert_allclose(c["model"]["control"][str(h)], 0.0, atol=1e-6)
        np.testing.assert_allclose(c["static"]["change"][str(h)], [hand_static_error(o, h) for o in r], atol=1e-6)
        np.testing.assert_allclose(c["static"]["control"][str(h)], h * A, atol=1e-6)
    s = adaptation_summary(c, tol=0.2, late=10, atol=1e-6)  # the control errs by 0 (float32: 1e-8)
    for h in (1, 10):
        m = s["model"][str(h)]
        # the memory forgets the old slope after M steps of the new one
        assert m["recovery"] == M and m["recovery_pre"] == M
        assert m["before"] == pytest.approx(0.0, abs=1e-6) and m["late"] == pytest.approx(0.0, abs=1e-6)
        assert m["peak"] == pytest.approx(h * (B - A), abs=1e-6) and m["peak_offset"] == 0
        assert m["at_change"] == pytest.approx(h * (B - A), abs=1e-6)
        soon = [h * (B - A) * (M - o) / M for o in range(M)] + [0.0] * (10 - M)  # offsets 0..9
        assert m["after"] == pytest.approx(np.sqrt(np.mean(np.square(soon))), abs=1e-6)
        assert m["after_control"] == pytest.approx(0.0, abs=1e-6) and m["before_control"] == pytest.approx(0.0, abs=1e-6)
        # the static baseline's error doubles for good (B = 2A): it never comes back
        st = s["static"][str(h)]
        assert st["recovery"] is None and st["recovery_pre"] is None
        assert st["late"] == pytest.approx(h * B, abs=1e-6) and st["late_control"] == pytest.approx(h * A, abs=1e-6)
    # a slower new slope: the static error is below the control's from the change on
    slow = adaptation_curves(VelocityModel(M), ramps(CHANGE, after=A / 2), CHANGE, control=control, horizons=(1, 10),
                             before=20, samples=1)
    s = adaptation_summary(slow, atol=1e-6)
    assert s["static"]["1"]["recovery"] == s["static"]["10"]["recovery"] == 0
    assert s["model"]["1"]["recovery"] == s["model"]["10"]["recovery"] == M


def test_no_change_gives_no_spike():
    control = ramps([None] * 3)
    c = adaptation_curves(VelocityModel(M), control, 50, control=control, horizons=(1, 10), before=20, samples=1)
    s = adaptation_summary(c, atol=1e-6)
    for h in (1, 10):
        np.testing.assert_allclose(c["model"]["change"][str(h)], 0.0, atol=1e-6)
        np.testing.assert_allclose(c["static"]["change"][str(h)], h * A, atol=1e-6)
        assert s["model"][str(h)]["recovery"] == 0 and s["static"][str(h)]["recovery"] == 0
        assert s["static"][str(h)]["peak"] == pytest.approx(s["static"][str(h)]["before"], rel=1e-5)


def test_episodes_of_other_lengths_are_batched_apart_in_their_order():
    long, short = ramps(CHANGE), ramps(CHANGE, steps=70)
    mixed = Sequences(ROBOT, [long.x[0], short.x[1], long.x[2]], [long.u[0], short.u[1], long.u[2]],
                      [long.r[0], short.r[1], long.r[2]], [long.g[0], short.g[1], long.g[2]])
    model, static = launch_errors(VelocityModel(M), mixed, (1, 10), samples=1)
    assert [len(e) for e in model] == [91, 61, 91] and [len(e) for e in static] == [91, 61, 91]
    for e, alone in ((0, long), (1, short), (2, long)):
        np.testing.assert_allclose(model[e], launch_errors(VelocityModel(M), alone, (1, 10), samples=1)[0][e], atol=1e-9)


def test_recovery_step_is_where_the_curve_stays_within_tolerance():
    ref = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
    assert recovery_step([3.0, 1.1, 1.3, 1.2, 1.0], ref, tol=0.2) == 3  # 1.1 dips in, 1.3 leaves again
    assert recovery_step([3.0, 1.1, 1.3, 1.2, 1.0], ref, tol=0.3) == 1
    assert recovery_step([3.0, 1.0, 1.0, 1.0, 1.5], ref, tol=0.2) is None  # out at the end: not recovered
    assert recovery_step([2.0, 2.0], [1.0, 2.0], tol=0.0) == 1
    assert recovery_step([1e-7, 0.0], 0.0) == 1 and recovery_step([1e-7, 0.0], 0.0, atol=1e-6) == 0


def test_smoothing_lets_a_late_excursion_pass_and_windows_pool_the_rmse():
    ones = [1.0] * 10
    c = {"offsets": list(range(-3, 7)), "horizons": [1],
         "model": {"change": {"1": [1.0, 1.0, 1.0, 3.0, 1.0, 1.0, 1.0, 1.5, 1.0, 1.0]}, "control": {"1": ones}},
         "static": {"change": {"1": ones}, "control": {"1": ones}}}
    assert adaptation_summary(c, tol=0.2)["model"]["1"]["recovery"] == 5  # after the 1.5 at offset 4
    s = adaptation_summary(c, tol=0.2, smooth=3, soon=2, late=3)["model"]["1"]
    assert s["recovery"] == 2  # (1 + 1.5 + 1) / 3 is within 1.2; (3 + 1 + 1) / 3 at offset 1 is not
    assert s["after"] == pytest.approx(np.sqrt((9 + 1) / 2)) and s["late"] == pytest.approx(np.sqrt((1.5**2 + 2) / 3))
    assert s["before"] == pytest.approx(1.0) and s["peak"] == 3.0 and s["peak_offset"] == 0


def test_windows_that_do_not_fit_are_refused():
    data = ramps(CHANGE)
    with pytest.raises(UsageError, match="window"):
        adaptation_curves(VelocityModel(M), data, CHANGE, before=41)  # the first episode changes at 40
    with pytest.raises(UsageError, match="ends before the change"):
        adaptation_curves(VelocityModel(M), data, CHANGE, horizons=(10,), before=10)
    with pytest.raises(UsageError, match="no change step"):
        adaptation_curves(VelocityModel(M), data, [40, None, 52])


def test_change_steps_read_the_recorded_parameters():
    def ep(mass):
        n = len(mass) - 1
        return Episode(observations={"position": np.zeros((n + 1, 1))}, actions=np.zeros((n, 1)), rewards=np.zeros(n),
                       terminations=np.zeros(n, bool), truncations=np.zeros(n, bool),
                       infos={"mass": np.array(mass), "length": np.full(n + 1, 0.5)})

    eps = [ep([1.0, 1.0, 1.0, 2.0, 2.0]), ep([1.0] * 5)]
    assert change_steps(eps, ["mass", "length"]) == [3, None]
    with pytest.raises(UsageError, match="damping"):
        change_steps(eps, ["damping"])


def test_pendulum_tv_changes_where_it_says_and_its_control_matches_before():
    pytest.importorskip("dm_control")
    from lssm_cli.control.runtime import make_collection_policy
    from lssm_cli.envs import default_robot_config, make_env
    from lssm_cli.run.collect import episode_seeds, run_episode

    robot = default_robot_config("pendulum-tv")
    eps = []
    for kwargs in ({"change_at": 20}, {"change_at": None}):
        env = make_env("pendulum-tv", episode_steps=30, change_prob=0.0, **kwargs)
        eps.append(run_episode(env, make_collection_policy("ou", robot, {}), *episode_seeds(1, 0)))
        env.close()
    assert change_steps(eps, ["mass", "length", "damping"]) == [20, None]
    changed, same = (e.observations["orientation"] for e in eps)
    np.testing.assert_array_equal(changed[:21], same[:21])  # x_20 is the last observation of the old physics
    assert not np.allclose(changed[22:], same[22:])
    np.testing.assert_array_equal(eps[0].actions, eps[1].actions)
