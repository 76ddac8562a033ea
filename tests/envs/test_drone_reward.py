"""drone-sim's eq. 3.15 on the normalised features of a robot config (MBAC's
``reward=decoded``, issue 14): the same value as the env's reward of the same measurements,
in every configuration's frames; refused in one line where the config cannot give it."""

from pathlib import Path

import numpy as np
import pytest
import torch

from lssm_cli.config import Normaliser, load_robot_config
from lssm_cli.control.mbac import MBACParams, reward_function
from lssm_cli.envs import DRONE_SIM_ID
from lssm_cli.envs import drone as D
from lssm_cli.errors import UsageError

ROBOTS = Path(__file__).resolve().parents[2] / "examples" / "robots"


def _flight(yaw: bool, steps: int = 25):
    """(raw observation, action) of a flight from a hover with random commands, heading
    turned (a multiple of 90 degrees, or any with yaw) so body and cage frames differ."""
    env = D.DroneSimEnv(yaw=yaw)
    rng = np.random.default_rng(3)
    env.reset(seed=5, options={"start": [0.2, -0.4, 1.5 if yaw else np.pi / 2], "start_height": 0.7})
    out = []
    for _ in range(steps):
        a = rng.uniform(-0.6, 0.6, env.action_space.shape)
        obs, *_ = env.step(a)
        out.append((obs, a, env.compute_reward(obs, a)))
    return out


@pytest.mark.parametrize("config", ["drone-mocapvel", "drone-mocapvel-yaw"])
def test_decoded_reward_of_the_features_is_the_envs_reward(config):
    robot = load_robot_config(ROBOTS / f"{config}.yaml")
    norm = Normaliser(robot)
    fn = reward_function(MBACParams(reward="decoded"), DRONE_SIM_ID, robot)
    for obs, a, want in _flight(robot.action_dim == 32):
        x, g, u = norm.flatten(obs, goal=False), norm.flatten(obs, goal=True), norm.normalise_action(a)
        assert fn(torch.as_tensor(x)[None], torch.as_tensor(g)[None], torch.as_tensor(u)[None], torch.as_tensor(u)[None])[0].item() \
            == pytest.approx(want, rel=1e-9, abs=1e-9)  # float64 in torch
        got32 = fn(*(torch.as_tensor(v, dtype=torch.float32)[None] for v in (x, g, u, u)))[0].item()
        assert got32 == pytest.approx(want, rel=1e-5, abs=1e-5)
        assert fn(x, g, u, u) == pytest.approx(want, rel=1e-9)  # numpy


def test_decoded_reward_without_a_velocity_stream_uses_the_position_stack():
    """Mocap observes no velocity: its velocity term comes from the step's first and last
    motion-capture positions, within a few mm/s of the filtered mocap velocity."""
    robot = load_robot_config(ROBOTS / "drone-mocap.yaml")
    norm = Normaliser(robot)
    fn = reward_function(MBACParams(reward="decoded"), DRONE_SIM_ID, robot)
    env = D.DroneSimEnv()
    for obs, a, want in _flight(False):
        got = fn(norm.flatten(obs, goal=False), norm.flatten(obs, goal=True), norm.normalise_action(a), 0 * a)
        p = obs["mocap_pose"][:, :3]
        v = (p[-1] - p[0]) / (7 * 0.009)
        assert got == pytest.approx(env.reward_fn(p[-1], v, 0.0, a, obs["goal_pose"]), rel=1e-9)
        assert got == pytest.approx(want, abs=0.02)


def test_decoded_reward_pulls_to_the_goal_in_the_cage_frame():
    """The gradient of the reward with respect to the decoded drone-frame position points
    to the goal in the drone's frame (R^T (p_goal - p)), here for a craft turned by 90 degrees."""
    robot = load_robot_config(ROBOTS / "drone-mocapvel.yaml")
    norm = Normaliser(robot)
    fn = reward_function(MBACParams(reward="decoded"), DRONE_SIM_ID, robot)
    obs, a, _ = _flight(False, 3)[-1]
    x = torch.as_tensor(norm.flatten(obs, goal=False)).requires_grad_(True)
    g = torch.as_tensor(norm.flatten(obs, goal=True))
    fn(x[None], g[None], torch.zeros(1, 24, dtype=torch.float64), torch.zeros(1, 24, dtype=torch.float64)).sum().backward()
    pos = slice(63, 66)  # the latest of the 8 measurements of 9 features
    r = D.quat_to_matrix(obs["mocap_pose"][-1, 3:])
    want = r.T @ (obs["goal_pose"][:3] - obs["mocap_pose"][-1, :3])
    grad = x.grad[pos].numpy() * 2 / (2 * 2.2) * np.array([1, 1, 2.2 / 1.2])  # d/dp_body = d/dx_n * 2 / (hi - lo)
    np.testing.assert_allclose(grad, 2 * want, rtol=1e-4, atol=1e-6)


def test_a_config_without_motion_capture_is_refused_in_one_line():
    robot = load_robot_config(ROBOTS / "drone-lidarvel.yaml")
    with pytest.raises(UsageError, match="^mbac.reward=decoded: the robot config has no stream 'mocap_pose'.*mbac.reward=head$"):
        reward_function(MBACParams(reward="decoded"), DRONE_SIM_ID, robot)
