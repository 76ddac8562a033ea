"""MBAC's ``reward=decoded``: imagined steps scored by the env's own reward of the decoded
next state (issue 14: the reward head's goal-distance part is noise at the quick start's
budget)."""

import numpy as np
import pytest
import torch

from lssm_cli.config import Normaliser, builtin_robot_config
from lssm_cli.control.mbac import (
    MBACParams,
    MBACRuntime,
    filtered_start_states,
    fit_policy,
    imagined_goal_distance,
    reward_function,
)
from lssm_cli.data.sequences import Sequences
from lssm_cli.data.store import DatasetWriter
from lssm_cli.envs import DRONE_SIM_ID, PANDA_REACH_ID, POINT_MASS_ID, default_robot_config, make_env
from lssm_cli.errors import UsageError
from lssm_cli.models.train import FitConfig, fit
from lssm_cli.run.collect import CollectSpec, collect

torch.set_num_threads(1)


def test_the_decoded_reward_of_panda_features_is_the_envs_reward():
    robot = builtin_robot_config("panda-sim")
    norm = Normaliser(robot)
    fn = reward_function(MBACParams(reward="decoded"), PANDA_REACH_ID, robot)
    env = make_env("panda-sim")
    try:
        rng = np.random.default_rng(0)
        for _ in range(5):
            obs, _ = env.reset(seed=int(rng.integers(1000)))
            obs = {**obs, "ee_position": obs["ee_position"] + rng.normal(0, 0.1, 3)}  # away from the goal
            action, prev = rng.uniform(-0.6, 0.6, (2, 7))
            want = env.unwrapped.compute_reward(obs, action, prev)
            x = torch.as_tensor(norm.flatten(obs, goal=False), dtype=torch.float32)[None]
            g = torch.as_tensor(norm.flatten(obs, goal=True), dtype=torch.float32)[None]
            u, up = (torch.as_tensor(norm.normalise_action(a), dtype=torch.float32)[None] for a in (action, prev))
            got = float(fn(x, g, u, up)[0])
            assert got == pytest.approx(want, rel=1e-5, abs=1e-5)
    finally:
        env.close()


def test_action_weight_scales_only_the_action_terms_of_the_training_reward():
    """eq. 3.16 = -(|dp|^2 + mean |do|^2) - (0.25 |u|^2 + |u - u_prev|^2): ``action_weight``
    multiplies the second part, computed here by hand."""
    robot = builtin_robot_config("panda-sim")
    gen = torch.Generator().manual_seed(0)
    from lssm_cli.control.mbac import feature_slices

    dim = lambda goal: max(c.stop for c in feature_slices(robot, goal).values())  # noqa: E731
    x, g = torch.randn(4, dim(False), generator=gen), torch.randn(4, dim(True), generator=gen)
    u, up = torch.rand(4, 7, generator=gen) * 2 - 1, torch.rand(4, 7, generator=gen) * 2 - 1
    full = reward_function(MBACParams(reward="decoded"), PANDA_REACH_ID, robot)
    light = reward_function(MBACParams(reward="decoded", action_weight=0.25), PANDA_REACH_ID, robot)
    action_terms = 0.25 * (u**2).sum(-1) + ((u - up) ** 2).sum(-1)
    torch.testing.assert_close(light(x, g, u, up), full(x, g, u, up) + 0.75 * action_terms)
    torch.testing.assert_close(light(x, g, 0 * u, 0 * up), full(x, g, 0 * u, 0 * up))  # the goal's pull is whole


def test_root_state_cost_is_the_square_root_of_the_pose_cost_and_keeps_the_action_terms():
    """``state_cost=root``: eps - sqrt(c + eps^2) for the state cost c = |dp|^2 + mean |do|^2,
    so its gradient is near unit length away from the goal (constant pull), and zero at it."""
    robot = builtin_robot_config("panda-sim")
    from lssm_cli.control.mbac import feature_slices

    state, goal = feature_slices(robot, False), feature_slices(robot, True)
    dim = lambda goal: max(c.stop for c in feature_slices(robot, goal).values())  # noqa: E731
    gen = torch.Generator().manual_seed(1)
    x, g = torch.randn(4, dim(False), generator=gen), torch.randn(4, dim(True), generator=gen)
    u, up = torch.rand(4, 7, generator=gen) * 2 - 1, torch.rand(4, 7, generator=gen) * 2 - 1
    eps = 0.01
    root = reward_function(MBACParams(reward="decoded", state_cost="root", root_eps=eps, action_weight=0.5), PANDA_REACH_ID, robot)
    dp = x[:, state["ee_position"]] - g[:, goal["goal_position"]]
    do = x[:, state["ee_orientation"]] - g[:, goal["goal_orientation"]]
    c = (dp**2).sum(-1) + (do**2).mean(-1)
    action_terms = 0.25 * (u**2).sum(-1) + ((u - up) ** 2).sum(-1)
    torch.testing.assert_close(root(x, g, u, up), eps - torch.sqrt(c + eps**2) - 0.5 * action_terms)
    # at the goal: zero cost; 10 cm off in x alone: the pull is ~1 per unit of distance, not 2 d = 0.2
    at = x.clone()
    at[:, state["ee_position"]] = g[:, goal["goal_position"]]
    at[:, state["ee_orientation"]] = g[:, goal["goal_orientation"]]
    assert torch.allclose(root(at, g, 0 * u, 0 * up), torch.zeros(4), atol=1e-6)
    off = at.clone().requires_grad_(True)
    with torch.no_grad():
        off[:, state["ee_position"].start] += 0.1
    root(off, g, 0 * u, 0 * up).sum().backward()
    pull = -off.grad[:, state["ee_position"].start]
    assert torch.allclose(pull, torch.full((4,), 0.1 / (0.01 + 1e-4) ** 0.5), rtol=1e-4)


def test_an_env_without_a_feature_reward_is_refused_in_one_line():
    robot = builtin_robot_config("drone-sim")
    with pytest.raises(UsageError, match="mbac.reward=decoded.*no feature_reward"):
        reward_function(MBACParams(reward="decoded"), None, robot)  # data of no known env (drone-sim has one)
    assert reward_function(MBACParams(), DRONE_SIM_ID, robot) is None  # the head needs none


def test_imagined_goal_distance_measures_decoded_features_against_the_goal():
    from lssm_cli.control.mbac import MBACAgent
    from lssm_cli.models.slds import SLDSDVBF, SLDSParams

    torch.manual_seed(0)
    model = SLDSDVBF(SLDSParams(**SLDSDVBF.presets["small"]), obs_dim=4, act_dim=2, goal_dim=3)
    agent = MBACAgent(model, MBACParams(hidden=16))
    z0, goal = torch.randn(3, model.state_dim), torch.randn(3, 3)
    d = imagined_goal_distance(agent, z0, goal, 4, slice(1, 3), slice(0, 2))
    assert d.shape == (3, 5)
    want = (model.decode(z0)[0][:, 1:3] - goal[:, :2]).norm(dim=-1)
    torch.testing.assert_close(d[:, 0], want.detach())


@pytest.mark.slow
def test_mbac_with_the_decoded_reward_reaches_the_goal_inside_the_model_on_the_point_mass(tmp_path):
    robot = default_robot_config("point-mass")
    with DatasetWriter(tmp_path / "pm.h5", robot_config=robot, env_id=POINT_MASS_ID, policy="random", seed=0, durable=False) as w:
        collect(w, CollectSpec("point-mass", robot, "random", {}, 0), 150)
    fit([tmp_path / "pm.h5"], tmp_path / "m.ckpt", FitConfig(train={"log_every": 200}), steps=800, seed=0)
    fit_policy(tmp_path / "m.ckpt", [tmp_path / "pm.h5"], tmp_path / "p.ckpt", steps=400, seed=0, overrides={"reward": "decoded"})
    agent = MBACRuntime.from_checkpoint(tmp_path / "p.ckpt").agent
    data = Sequences.from_datasets([tmp_path / "pm.h5"], robot=robot)
    z, g, prev, last = filtered_start_states(agent.model, data)
    first = torch.arange(0, len(z), len(data.u[0]))  # each episode's first state
    d = imagined_goal_distance(agent, z[first], g[first], 20, slice(0, 1), slice(0, 1), prev[first], last[first])
    start, end = float(d[:, 0].median()), float(d[:, -1].median())
    assert start > 0.3  # random starts and goals are far apart
    assert end < 0.1 and end < start / 4, f"the policy ends {end:.3f} from its goal in the model (start {start:.3f})"
