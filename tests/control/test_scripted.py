"""The scripted collection policies: the reaching exploration policy on panda-sim."""

import numpy as np
import pytest

from lssm_cli.control.runtime import make_collection_policy
from lssm_cli.envs import default_robot_config, make_env
from lssm_cli.errors import UsageError
from lssm_cli.run.collect import episode_seeds, run_episode

pytest.importorskip("pybullet")


@pytest.fixture(scope="module")
def panda():
    robot = default_robot_config("panda-sim")
    env = make_env("panda-sim", robot_config=robot)
    yield env, robot
    env.close()


def _episodes(env, policy, n=4, seed=3):
    return [run_episode(env, policy, *episode_seeds(seed, i)) for i in range(n)]


def test_reach_brings_the_end_effector_to_the_goal(panda):
    env, robot = panda
    eps = _episodes(env, make_collection_policy("reach", robot))
    final = [ep.infos["position_error"][-1] * 100 for ep in eps]
    start = [ep.infos["position_error"][0] * 100 for ep in eps]
    assert np.median(final) < 5.0 and max(final) < 10.0, final
    assert min(start) > 15.0  # the goals were not where the arm started
    low, high = np.asarray(robot.action_low), np.asarray(robot.action_high)
    for ep in eps:  # inside the action limits
        assert np.all(ep.actions >= low - 1e-6) and np.all(ep.actions <= high + 1e-6)


def test_reach_is_deterministic_for_a_seed_and_mixes_random_episodes(panda):
    env, robot = panda
    a = _episodes(env, make_collection_policy("reach", robot, {"fraction": 0.5}), n=6)
    b = _episodes(env, make_collection_policy("reach", robot, {"fraction": 0.5}), n=6)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.actions, y.actions)
    final = np.array([ep.infos["position_error"][-1] * 100 for ep in a])
    assert final.min() < 10.0 and final.max() > 15.0  # some episodes reach, some do not
    c = _episodes(env, make_collection_policy("reach", robot, {"fraction": 0.5}), n=6, seed=4)
    assert not np.array_equal(a[0].actions, c[0].actions)


def test_reach_needs_the_goal_joints_and_valid_params():
    robot = default_robot_config("point-mass")
    with pytest.raises(UsageError, match="goal_joint_angles"):
        run_episode(make_env("point-mass", robot_config=robot), make_collection_policy("reach", robot), *episode_seeds(0, 0))
    with pytest.raises(UsageError, match="fraction"):
        make_collection_policy("reach", robot, {"fraction": 2})
