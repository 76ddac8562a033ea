"""The GoalEnv view of panda-sim and drone-sim (``envs.goal``): SB3's checker passes, and
``compute_reward`` is the env's reward, for one step and vectorised, for relabelled goals too."""

import numpy as np
import pytest

from lssm_cli.envs import make_env
from lssm_cli.envs.goal import GoalObservation, observed_goal_vectors, stack_infos
from lssm_cli.errors import UsageError

env_checker = pytest.importorskip("stable_baselines3.common.env_checker")


@pytest.mark.parametrize("name", ["panda-sim", "drone-sim"])
def test_sb3_checker_rejects_the_env_and_passes_its_goal_view(name, capsys):
    raw = make_env(name)
    with pytest.raises(AssertionError, match="achieved_goal"):  # it has compute_reward, so SB3 takes it for a goal env
        env_checker.check_env(raw, warn=False)
    env = GoalObservation(make_env(name), frame_stack=3)
    env_checker.check_env(env, warn=False)  # raises on any violation
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    assert obs["observation"].shape == (3 * env.feature_dim,) and obs["observation"].dtype == np.float32
    raw.close()
    env.close()


def _episode(env, steps, seed):
    """(achieved goals, desired goals, infos, rewards) of ``steps`` random steps."""
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        rows.append((obs["achieved_goal"], obs["desired_goal"], info, r))
        if term or trunc:
            break
    achieved, desired, infos, rewards = map(list, zip(*rows))
    return np.stack(achieved), np.stack(desired), np.array(infos, dtype=object), np.array(rewards)


@pytest.mark.parametrize("name", ["panda-sim", "drone-sim"])
def test_compute_reward_is_the_step_reward_one_by_one_and_vectorised(name):
    env = GoalObservation(make_env(name))
    env.action_space.seed(1)
    achieved, desired, infos, rewards = _episode(env, 12, seed=4)
    for a, d, info, r in zip(achieved, desired, infos, rewards):
        assert env.compute_reward(a, d, info) == r
    assert np.array_equal(env.compute_reward(achieved, desired, infos), rewards)
    # the smoothness term (panda) and the velocity term (drone) count: the reward is not one of the goals alone
    assert not np.array_equal(env.compute_reward(achieved, desired, np.roll(infos, 1)), rewards)
    env.close()


def test_relabelled_panda_goals_get_the_reward_lssm_relabelling_gives():
    env = GoalObservation(make_env("panda-sim"))
    env.action_space.seed(2)
    achieved, _, infos, _ = _episode(env, 10, seed=5)
    future = achieved[-1]  # HER's "final" goal for every step
    base = env.unwrapped
    n = base.normaliser
    for t in range(len(achieved)):
        obs = {"ee_position": achieved[t, :3], "ee_orientation": achieved[t, 3:],
               "goal_position": future[:3], "goal_orientation": future[3:]}
        u = n.denormalise_action(infos[t]["reward_action"])
        prev = None if t == 0 else n.denormalise_action(infos[t]["reward_prev_action"])
        assert env.compute_reward(achieved[t], future, infos[t]) == pytest.approx(base.compute_reward(obs, u, prev), abs=1e-12)
    # at the goal only the action terms of eq. 3.16 are left
    u, prev = infos[-1]["reward_action"], infos[-1]["reward_prev_action"]
    assert env.compute_reward(future, future, infos[-1]) == -(0.25 * np.sum(u**2) + np.sum((u - prev) ** 2))
    env.close()


def test_goal_vectors_at_run_time_come_from_the_observation():
    raw = make_env("panda-sim")
    obs, _ = raw.reset(seed=3)
    obs, *_ = raw.step(raw.action_space.sample())
    achieved, desired = observed_goal_vectors(raw.unwrapped.achieved_goal, raw.unwrapped.robot_config, obs)
    want = raw.unwrapped.goal_vectors(obs)
    assert np.array_equal(achieved, want[0]) and np.array_equal(desired, want[1])
    raw.close()


def test_an_env_without_a_goal_view_and_infos_without_the_reward_inputs_are_refused():
    with pytest.raises(UsageError, match="no goal-env view"):
        GoalObservation(make_env("point-mass"))
    with pytest.raises(UsageError, match="copy_info_dict"):
        stack_infos(np.array([{}, {}], dtype=object), ("reward_action",))
