"""Panda reaching env (thesis 3.6): API, seeding, reward eq. 3.16, sampling, safety stop."""

from __future__ import annotations

import math
import warnings

import gymnasium
import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env

import lssm_cli  # noqa: F401  (registers lssm/PandaReach-v0)
from lssm_cli.config import Normaliser, RobotConfig, builtin_robot_config
from lssm_cli.config.transforms import quat_to_rot6d
from lssm_cli.envs import ENV_ALIASES, default_robot_config, make_env
from lssm_cli.envs import panda as P
from lssm_cli.errors import ConfigError, UsageError


@pytest.fixture(scope="module")
def env():
    e = P.PandaReachEnv()
    yield e
    e.close()


def _equal_obs(a, b) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def _rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out, rewards = [obs], []
    for u in actions:
        obs, r, *_ = env.step(u)
        out.append(obs)
        rewards.append(r)
    return out, rewards


def _self_distances(env):
    return [
        pt[8]
        for a, b in env._pairs
        if b is not None
        for pt in env._distance_points(a, b, 0.05)
    ]


def _floor_distances(env):
    return [
        pt[8]
        for pt in p.getClosestPoints(env._robot, env._plane, 0.05, physicsClientId=env._cid)
        if pt[3] not in (-1, 0)
    ]


def _drive(env, u, steps=50):
    """From the neutral pose, hold joint velocities ``u``; last step's results."""
    env.reset(seed=0)
    env.set_joint_angles(P.NEUTRAL)
    for t in range(steps):
        obs, r, terminated, truncated, info = env.step(np.array(u, dtype=np.float64))
        if terminated or truncated:
            break
    return t, terminated, truncated, info


# ------------------------------------------------------------------ API and registration


def test_check_env_passes_without_warnings():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        e = gymnasium.make("lssm/PandaReach-v0")
        check_env(e.unwrapped)  # also builds rgb_array
        e.close()
    assert [str(w.message) for w in caught] == []


def test_make_and_aliases():
    e = gymnasium.make("lssm/PandaReach-v0", episode_steps=7)
    assert isinstance(e.unwrapped, P.PandaReachEnv) and e.unwrapped.episode_steps == 7
    e.close()
    e = make_env("panda-sim", robot_config=builtin_robot_config("panda-sim"))
    obs, info = e.reset(seed=1)
    assert set(obs) == {s.name for s in e.unwrapped.robot_config.streams}
    e.close()
    assert ENV_ALIASES["panda-sim"] == "lssm/PandaReach-v0"
    assert default_robot_config("panda-sim").name == "panda-sim"
    assert default_robot_config("lssm/PandaReach-v0").name == "panda-sim"
    with pytest.raises(UsageError, match="unknown env 'nope'; known: panda-sim"):
        make_env("nope")
    with pytest.raises(UsageError):
        default_robot_config("CartPole-v1")


def test_spaces_and_info(env):
    obs, info = env.reset(seed=2)
    assert env.observation_space.contains(obs)
    assert env.action_space.dtype == np.float32
    np.testing.assert_allclose(env.action_space.high, 0.6, rtol=1e-6)
    assert env.substeps == 24
    obs, r, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert isinstance(r, float)
    assert set(info) == {"position_error", "orientation_error", "collision", "reward_action", "reward_prev_action"}
    assert np.array_equal(info["reward_prev_action"], np.zeros(7))  # the first step: no previous action
    assert type(info["position_error"]) is float and type(info["orientation_error"]) is float
    assert type(info["collision"]) is bool
    assert info["position_error"] == pytest.approx(
        np.linalg.norm(obs["ee_position"] - obs["goal_position"])
    )


def test_render_rgb_array():
    e = P.PandaReachEnv(render_mode="rgb_array")
    e.reset(seed=0)
    img = e.render()
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8 and img.std() > 0
    e.close()
    e.close()  # idempotent


def test_wrong_config_raises():
    cfg = builtin_robot_config("panda-sim").model_dump()
    missing = dict(cfg, streams=[s for s in cfg["streams"] if s["name"] != "goal_orientation"])
    with pytest.raises(ConfigError, match="goal_orientation"):
        P.PandaReachEnv(RobotConfig.model_validate(missing))
    few = dict(cfg, actions=cfg["actions"][:6])
    with pytest.raises(ConfigError, match="7 actions"):
        P.PandaReachEnv(RobotConfig.model_validate(few))


# ------------------------------------------------------------------ seeding


def test_same_seed_same_episode_different_seed_different_goal(env):
    actions = [np.full(7, 0.3) * (-1) ** t for t in range(5)]
    other = P.PandaReachEnv()
    try:
        _rollout(other, 11, actions)  # a different history must not matter
        a_obs, a_r = _rollout(env, 5, actions)
        b_obs, b_r = _rollout(other, 5, actions)
    finally:
        other.close()
    assert all(_equal_obs(x, y) for x, y in zip(a_obs, b_obs)) and a_r == b_r
    goals = {tuple(env.reset(seed=s)[0]["goal_position"]) for s in range(4)}
    assert len(goals) == 4


# ------------------------------------------------------------------ actions and reward


def test_actions_are_clipped(env):
    big = [np.array([5.0, -5.0, 5.0, -5.0, 5.0, -5.0, 5.0])] * 2
    lim = [np.clip(u, -0.6, 0.6) for u in big]
    a_obs, a_r = _rollout(env, 3, big)
    b_obs, b_r = _rollout(env, 3, lim)
    assert all(_equal_obs(x, y) for x, y in zip(a_obs, b_obs)) and a_r == b_r
    qdot = [s[1] for s in p.getJointStates(env._robot, list(range(7)), physicsClientId=env._cid)]
    assert np.max(np.abs(qdot)) < 0.6 * 1.05


def test_reward_matches_eq_3_16(env):
    cfg = env.robot_config
    n = Normaliser(cfg)
    env.reset(seed=4)
    u0 = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.05])
    u1 = np.array([-0.3, 0.2, 0.0, 0.4, -0.5, 0.6, 0.0])
    rewards = []
    for prev, u in ((None, u0), (u0, u1)):
        obs, r, *_ = env.step(u)
        g = np.asarray(obs["goal_position"])
        pos_n = obs["ee_position"] / np.array([1.0, 1.0, 1.0]) - np.array([0.0, 0.0, 1.0])
        goal_n = g - np.array([0.0, 0.0, 1.0])  # ranges [-1,1], [-1,1], [0,2]
        o6 = np.clip(quat_to_rot6d(obs["ee_orientation"]), -1, 1)
        g6 = np.clip(quat_to_rot6d(obs["goal_orientation"]), -1, 1)
        un = u / 0.6
        un_prev = np.zeros(7) if prev is None else prev / 0.6
        expected = -(
            np.sum((pos_n - goal_n) ** 2)
            + np.mean((o6 - g6) ** 2)
            + 0.25 * np.sum(un**2)
            + np.sum((un - un_prev) ** 2)
        )
        assert r == pytest.approx(expected, rel=1e-12, abs=1e-12)
        assert r == pytest.approx(env.compute_reward(obs, u, prev))
        assert n.normalise("ee_position", obs["ee_position"]) == pytest.approx(pos_n)
        rewards.append(r)
    env.reset(seed=5)
    for _ in range(10):
        rewards.append(env.step(env.action_space.sample())[1])
    assert max(rewards) <= 0.0


def test_reward_near_zero_at_goal(env):
    env.reset(seed=6)
    obs = env.set_joint_angles(env.goal_joint_angles)
    assert np.linalg.norm(obs["ee_position"] - obs["goal_position"]) < 1e-3
    obs, r, terminated, truncated, info = env.step(np.zeros(7))
    assert not terminated
    assert info["position_error"] < 0.005 and info["orientation_error"] < 1.0
    assert -1e-3 < r <= 0.0


def test_compute_reward_batched(env):
    obs, _ = env.reset(seed=7)
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    u = np.full((2, 7), 0.2)
    r = env.compute_reward(batch, u, None)
    assert r.shape == (2,) and r[0] == pytest.approx(env.compute_reward(obs, u[0], None))


# ------------------------------------------------------------------ task sampling


def test_goal_and_start_distribution(env):
    for seed in range(20):
        obs, info = env.reset(seed=100 + seed)
        g = obs["goal_position"]
        assert 0.3 - 1e-9 <= math.hypot(g[0], g[1]) <= 0.8 + 1e-9 and g[0] >= 0.0
        assert 0.2 <= g[2] <= 0.8
        q = obs["joint_angles"]
        assert -1.5 <= q[0] <= 1.5
        assert np.all(np.abs(q[1:] - P.NEUTRAL[1:]) <= 0.2 + 1e-9)
        states = p.getJointStates(env._robot, list(range(7)), physicsClientId=env._cid)
        assert all(s[1] == 0.0 for s in states)
        assert not info["collision"]
        # the goal is reachable: its IK solution reproduces it
        reached = env.set_joint_angles(env.goal_joint_angles)
        assert np.linalg.norm(reached["ee_position"] - g) < P.GOAL_POS_TOL
        assert P.rotation_angle_deg(reached["ee_orientation"], obs["goal_orientation"]) < 5.0
        assert np.all(env.goal_joint_angles >= P.JOINT_LOW)
        assert np.all(env.goal_joint_angles <= P.JOINT_HIGH)
        assert P.rotation_angle_deg(obs["goal_orientation"], P.DOWN_QUAT) <= 3 * 45.0


# ------------------------------------------------------------------ episode end


def test_truncation_after_episode_steps(env):
    env.reset(seed=8)
    for t in range(1, 51):
        obs, r, terminated, truncated, info = env.step(np.zeros(7))
        assert not terminated
        assert truncated == (t == 50)


def test_terminates_before_floor_collision(env):
    t, terminated, truncated, info = _drive(env, [0, 0.6, 0, 0.6, 0, 0, 0])
    assert terminated and not truncated and info["collision"]
    floor = _floor_distances(env)
    assert floor and min(floor) > 0.0  # within 5 cm, but not touching
    assert not [c for c in p.getContactPoints(env._robot, env._plane, physicsClientId=env._cid)
                if c[3] not in (-1, 0)]
    qdot = [s[1] for s in p.getJointStates(env._robot, list(range(7)), physicsClientId=env._cid)]
    assert qdot == [0.0] * 7


def test_terminates_before_self_collision(env):
    t, terminated, truncated, info = _drive(env, [0, 0, 0, 0, 0, -0.6, 0])  # fold the wrist
    assert terminated and info["collision"]
    d = _self_distances(env)
    assert min(d) > 0.0 and min(d) < 2 * env.safety_margin


class _FullCheck(P.PandaReachEnv):
    """The reference: every pair checked after every substep, the joints read when needed."""

    prune_safety_check = False

    def _joint_state(self):
        self._state = None
        return super()._joint_state()


class _TightBound(P.PandaReachEnv):
    """Speed bound without headroom: broken in most steps, so the pruned check re-bases."""

    rebases = 0

    @staticmethod
    def _speed_bound(u, qdot):
        return np.maximum(np.abs(u), np.abs(qdot)) + 1e-3

    def _pair_rates(self, bound):
        type(self).rebases += 1
        return super()._pair_rates(bound)


@pytest.mark.parametrize("pruned", [P.PandaReachEnv, _TightBound])
def test_pruned_safety_check_matches_full_check(pruned):
    fast, full = pruned(), _FullCheck()
    rng = np.random.default_rng(0)
    terminations = steps = 0
    try:
        for ep in range(6):
            fast.reset(seed=ep)
            full.reset(seed=ep)
            direction = rng.choice([-0.6, 0.6], 7)
            for _ in range(50):
                u = np.clip(direction + rng.normal(0, 0.1, 7), -0.6, 0.6)
                a, b = fast.step(u), full.step(u)
                steps += 1
                assert _equal_obs(a[0], b[0]) and a[1:4] == b[1:4]
                if a[2] or a[3]:
                    terminations += a[2]
                    break
    finally:
        fast.close()
        full.close()
    assert terminations >= 3
    if pruned is _TightBound:
        assert _TightBound.rebases - steps > steps // 2  # the speed bound was broken in most steps


def test_joint_state_kept_from_the_last_substep_is_dropped_on_teleports():
    a, b = P.PandaReachEnv(), _FullCheck()
    rng = np.random.default_rng(1)
    try:
        for env in (a, b):
            env.reset(seed=3)
        for t in range(20):
            u = rng.uniform(-1, 1, 7)
            if t % 5 == 2:
                q = P.NEUTRAL + rng.uniform(-0.2, 0.2, 7)
                assert _equal_obs(a.set_joint_angles(q), b.set_joint_angles(q))
            if t % 5 == 4:  # IK moves the arm and puts it back
                for env in (a, b):
                    env.solve_ik(np.array([0.5, 0.1, 0.4]), P.DOWN_QUAT)
            ra, rb = a.step(u), b.step(u)
            assert _equal_obs(ra[0], rb[0]) and ra[1:4] == rb[1:4]
    finally:
        a.close()
        b.close()


def test_pair_levers_bound_how_fast_distances_change(env):
    """|d(q') - d(q)| <= sum_j lever_j |q'_j - q_j| for every checked pair (the pruned
    check's premise), over random poses and small joint moves."""
    rng = np.random.default_rng(4)
    levers = env._levers

    def distances():
        return np.array([min((pt[8] for pt in env._distance_points(a, b, 2.0)), default=np.nan)
                         for a, b in env._pairs])

    tight = 0.0
    for _ in range(30):
        q = np.clip(P.NEUTRAL + rng.uniform(-1.0, 1.0, 7), P.JOINT_LOW, P.JOINT_HIGH)
        env.set_joint_angles(q)
        d0 = distances()
        dq = rng.normal(0.0, 0.02, 7) * (rng.random(7) < 0.5)
        env.set_joint_angles(np.clip(q + dq, P.JOINT_LOW, P.JOINT_HIGH))
        change = np.abs(distances() - d0)
        bound = levers @ np.abs(np.clip(q + dq, P.JOINT_LOW, P.JOINT_HIGH) - q)
        ok = ~np.isnan(change)
        assert np.all(change[ok] <= bound[ok] + 1e-5)  # GJK's own noise: a few micrometres
        tight = max(tight, float(np.max(change[ok] / np.maximum(bound[ok], 1e-12))))
    assert tight > 0.5  # and not loose by more than 2x somewhere
