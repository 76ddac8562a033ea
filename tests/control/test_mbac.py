import numpy as np
import pytest
import torch

from lssm_cli.control.mbac import (
    MBACAgent,
    MBACParams,
    MBACRuntime,
    discounted_return,
    extend_rollout,
    fit_policy,
    imagine_rollout,
    n_step_targets,
    soft_update,
)
from lssm_cli.control.scripted import make_policy
from lssm_cli.data.store import DatasetWriter
from lssm_cli.envs import default_robot_config, make_env
from lssm_cli.models.slds import SLDSDVBF, SLDSParams
from lssm_cli.models.train import FitConfig, fit
from lssm_cli.run.collect import CollectSpec, collect, episode_seeds, run_episode
from lssm_cli.run.policy_eval import evaluate_policy

torch.set_num_threads(1)


def _agent(**over):
    torch.manual_seed(0)
    model = SLDSDVBF(SLDSParams(**SLDSDVBF.presets["small"]), obs_dim=4, act_dim=2, goal_dim=3)
    return MBACAgent(model, MBACParams(hidden=16, **over))


def test_n_step_targets_match_a_hand_computation():
    r = torch.tensor([[1.0, 2.0, 3.0]])
    v = torch.tensor([10.0])
    g = 0.9
    y = n_step_targets(r, v, g)
    expected = [1 + g * 2 + g**2 * 3 + g**3 * 10, 2 + g * 3 + g**2 * 10, 3 + g * 10]
    torch.testing.assert_close(y, torch.tensor([expected]))
    torch.testing.assert_close(discounted_return(r, v, g), torch.tensor([expected[0]]))
    torch.testing.assert_close(discounted_return(r, None, g), torch.tensor([1 + g * 2 + g**2 * 3]))


def test_target_network_moves_by_the_stated_rate():
    agent = _agent()
    with torch.no_grad():
        for p in agent.value.parameters():
            p.fill_(1.0)
        for p in agent.target.parameters():
            p.fill_(3.0)
    soft_update(agent.target, agent.value, 0.01)
    for p in agent.target.parameters():
        torch.testing.assert_close(p, torch.full_like(p, 0.01 * 1.0 + 0.99 * 3.0))


def test_target_network_starts_as_the_value_function_and_is_not_trained():
    agent = _agent()
    for t, v in zip(agent.target.parameters(), agent.value.parameters()):
        torch.testing.assert_close(t, v)
        assert not t.requires_grad


def _ramp_agent(**over):
    torch.manual_seed(0)
    model = SLDSDVBF(SLDSParams(**SLDSDVBF.presets["small"]), obs_dim=4, act_dim=6, goal_dim=3)
    return MBACAgent(model, MBACParams(hidden=16, ramp=3, **over))


def test_ramped_actions_go_linearly_from_the_last_sub_command_to_the_policy_command():
    agent = _ramp_agent()
    assert agent.command_dim == 2 and agent.policy.act_dim == 2
    z0, goal = torch.randn(5, agent.model.state_dim), torch.randn(5, 3)
    u_last = torch.rand(5, 6) * 2 - 1
    _, actions, _, _ = imagine_rollout(agent, z0, goal, horizon=3, u_last=u_last)
    assert actions.shape == (5, 3, 6)
    subs = actions.view(5, 3, 3, 2)  # (batch, step, sub-command, command)
    starts = torch.cat([u_last.view(5, 1, 3, 2)[:, :, -1], subs[:, :-1, -1]], 1)  # last sub-command before each step
    for j in range(3):
        torch.testing.assert_close(subs[:, :, j], starts + (j + 1) / 3 * (subs[:, :, -1] - starts))
    assert actions.abs().max() <= 1
    # gradients reach the policy through the ramp
    rewards = imagine_rollout(agent, z0, goal, horizon=3, u_last=u_last)[2]
    rewards.sum().backward()
    assert agent.policy.net[0].weight.grad.abs().sum() > 0


def test_a_ramp_must_divide_the_action():
    from lssm_cli.errors import ConfigError

    with pytest.raises(ConfigError, match="ramp=4"):
        _agent(ramp=4)


def test_rollout_gradients_reach_the_policy_through_the_model():
    agent = _agent()
    z0 = torch.randn(8, agent.model.state_dim)
    goal = torch.randn(8, 3)
    torch.manual_seed(1)
    states, actions, rewards, _ = imagine_rollout(agent, z0, goal, horizon=4)
    assert states.shape == (8, 5, agent.model.state_dim) and actions.shape == (8, 4, 2) and rewards.shape == (8, 4)
    assert bool((actions.abs() <= 1).all())
    rewards.sum().backward()
    through_model = [p.grad.clone() for p in agent.policy.parameters()]
    assert all(float(g.abs().sum()) > 0 for g in through_model)
    assert all(p.grad is None for p in agent.model.parameters()), "the model must stay frozen"
    # cutting the path through the model's transition changes the policy gradient: it did flow there
    agent.policy.zero_grad()
    real_imagine = agent.model.imagine
    agent.model.imagine = lambda s, u, sample=True: real_imagine(s, u.detach(), sample)
    torch.manual_seed(1)
    _, _, rewards2, _ = imagine_rollout(agent, z0, goal, horizon=4)
    torch.testing.assert_close(rewards2, rewards.detach())
    rewards2.sum().backward()
    cut = [p.grad for p in agent.policy.parameters()]
    assert any(not torch.allclose(a, b) for a, b in zip(through_model, cut))


@pytest.fixture(scope="module")
def point_mass_run(tmp_path_factory):
    """Random data on the point mass, a small SLDS-DVBF, and an MBAC policy trained on it."""
    d = tmp_path_factory.mktemp("pm")
    robot = default_robot_config("point-mass")
    with DatasetWriter(d / "pm.h5", robot_config=robot, env_id="lssm/PointMass-v0", policy="random", seed=0, durable=False) as w:
        collect(w, CollectSpec("point-mass", robot, "random", {}, 0), 150)
    fit([d / "pm.h5"], d / "m.ckpt", FitConfig(train={"log_every": 200}), steps=800, seed=0)
    fit_policy(d / "m.ckpt", [d / "pm.h5"], d / "p.ckpt", steps=400, seed=0)
    return d


def _mean_return(policy, n=30):
    env = make_env("point-mass")
    rets = []
    for i in range(n):
        seed, rng = episode_seeds(123, i)
        rets.append(run_episode(env, policy, seed, rng).rewards.sum())
    return float(np.mean(rets)), env


class _Oracle:
    name = "oracle"

    def __init__(self, env):
        self.env = env

    def params(self):
        return {}

    def reset(self, rng, obs):
        pass

    def act(self, obs):
        return np.array([self.env.unwrapped.optimal_action()])


def test_mbac_reaches_near_optimal_return_on_the_point_mass(point_mass_run):
    mbac, _ = _mean_return(MBACRuntime.from_checkpoint(point_mass_run / "p.ckpt"))
    rand, _ = _mean_return(make_policy("random", [-1.0], [1.0]))
    env = make_env("point-mass")
    oracle = _Oracle(env)
    rets = []
    for i in range(30):
        seed, rng = episode_seeds(123, i)
        rets.append(run_episode(env, oracle, seed, rng).rewards.sum())
    best = float(np.mean(rets))
    # measured: random -12.3, oracle -0.55, MBAC -0.72 (98% of the gap closed)
    assert (mbac - rand) / (best - rand) > 0.9, (rand, mbac, best)


def test_policy_resume_continues(point_mass_run, tmp_path):
    import shutil

    p = tmp_path / "p.ckpt"
    shutil.copy(point_mass_run / "p.ckpt", p)
    r = fit_policy(point_mass_run / "m.ckpt", [point_mass_run / "pm.h5"], p, steps=410, resume=True)
    assert r.start_step == 400 and r.steps == 410


def test_a_non_finite_policy_objective_stops_the_fit_naming_the_checkpoint_left(point_mass_run, tmp_path, monkeypatch):
    from lssm_cli.control import mbac
    from lssm_cli.errors import LssmError
    from lssm_cli.models.checkpoint import read_checkpoint

    calls = []
    real = mbac.discounted_return

    def nan_from_step_3(rewards, last_value, gamma):
        calls.append(1)
        return real(rewards, last_value, gamma) * (float("nan") if len(calls) > 3 else 1.0)

    monkeypatch.setattr(mbac, "discounted_return", nan_from_step_3)
    out = tmp_path / "p.ckpt"
    with pytest.raises(LssmError, match=f"^policy objective became nan at step 3: the optimisation diverged "
                                        f"\\(the data is finite\\); the checkpoint at {out} keeps step 2$"):
        fit_policy(point_mass_run / "m.ckpt", [point_mass_run / "pm.h5"], out, steps=10, overrides={"checkpoint_every": 2})
    assert read_checkpoint(out).meta.step == 2


def test_policy_conditioned_on_previous_actions():
    """Eq. 3.14: the condition carries the last k actions, shifted in as the rollout goes."""
    agent = _agent(prev_actions=3)
    z0 = torch.randn(5, agent.model.state_dim)
    goal = torch.randn(5, 3)
    prev = torch.randn(5, 3 * 2)
    _, actions, _, conds = imagine_rollout(agent, z0, goal, horizon=4, prev=prev)
    assert conds.shape == (5, 5, 3 + 6)
    torch.testing.assert_close(conds[:, 0, 3:], prev)
    torch.testing.assert_close(conds[:, 2, 3:], torch.cat([prev[:, 4:], actions[:, 0], actions[:, 1]], -1))
    torch.testing.assert_close(conds[:, 4, -2:], actions[:, 3])


def test_an_extended_rollout_is_one_rollout_of_the_summed_length():
    """value_horizon's continuation: the previous-action window and the last action carry over."""
    agent = _agent(prev_actions=2)
    z0, goal, prev, u_last = torch.randn(5, agent.model.state_dim), torch.randn(5, 3), torch.randn(5, 4), torch.randn(5, 2)
    torch.manual_seed(3)
    whole = imagine_rollout(agent, z0, goal, 7, prev, u_last)
    torch.manual_seed(3)
    part = imagine_rollout(agent, z0, goal, 3, prev, u_last)
    for a, b in zip(whole, extend_rollout(agent, part, goal, prev, 4)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_a_longer_value_horizon_trains_the_value_on_more_steps_and_leaves_the_policy_step(point_mass_run, tmp_path):
    """value_horizon > horizon changes the value's targets only: after one update the policy
    is the one value_horizon = 0 gives, the value is not."""
    nets = {}
    for vh in (0, 12):
        fit_policy(point_mass_run / "m.ckpt", [point_mass_run / "pm.h5"], tmp_path / f"p{vh}.ckpt", steps=1, seed=0,
                   overrides={"value_horizon": vh})
        agent = MBACRuntime.from_checkpoint(tmp_path / f"p{vh}.ckpt").agent
        nets[vh] = agent.policy.state_dict(), agent.value.state_dict()
    for k, w in nets[0][0].items():
        torch.testing.assert_close(nets[12][0][k], w, rtol=0, atol=0)
    assert any(not torch.equal(nets[12][1][k], w) for k, w in nets[0][1].items())


def test_a_value_horizon_shorter_than_the_policys_is_refused():
    from lssm_cli.control.settings import resolve_params
    from lssm_cli.errors import ConfigError

    with pytest.raises(ConfigError, match="value_horizon"):
        resolve_params("small", {"horizon": 10, "value_horizon": 5})
    assert resolve_params("small", {"horizon": 10, "value_horizon": 10}).value_horizon == 10
    with pytest.raises(ConfigError, match="critic=mc"):
        resolve_params("small", {"critic": "mc", "value_horizon": 10})


def test_start_states_carry_the_actions_before_them(panda_config, make_episode):
    from lssm_cli.control.mbac import filtered_start_states
    from lssm_cli.data.sequences import Sequences

    ep = make_episode(panda_config, 6, np.random.default_rng(0))
    data = Sequences.from_episodes(panda_config, [ep])
    model = SLDSDVBF(SLDSParams(**SLDSDVBF.presets["small"]), data.obs_dim, data.act_dim, data.goal_dim)
    states, goals, prev, last = filtered_start_states(model, data, prev_actions=2)
    assert states.shape[0] == goals.shape[0] == prev.shape[0] == last.shape[0] == 6
    u = torch.from_numpy(data.u[0])
    torch.testing.assert_close(prev[0], torch.zeros(14))
    torch.testing.assert_close(prev[3], torch.cat([u[1], u[2]]))
    torch.testing.assert_close(last[0], torch.zeros(7))
    torch.testing.assert_close(last[3], u[2])


def test_batched_start_states_equal_filtering_each_episode_alone(panda_config, make_episode):
    from lssm_cli.control.mbac import filtered_start_states
    from lssm_cli.data.sequences import Sequences

    rng = np.random.default_rng(1)
    eps = [make_episode(panda_config, n, rng) for n in (6, 9, 6, 4, 9, 6)]  # lengths interleaved
    data = Sequences.from_episodes(panda_config, eps)
    torch.manual_seed(0)
    model = SLDSDVBF(SLDSParams(**SLDSDVBF.presets["small"]), data.obs_dim, data.act_dim, data.goal_dim)
    states, goals, prev, last = filtered_start_states(model, data, prev_actions=1)
    alone = [filtered_start_states(model, data.subset([i]), prev_actions=1) for i in range(len(data))]
    # batches group episodes by length, in order of first appearance: 6 (0, 2, 5), 9 (1, 4), 4 (3)
    expect = [torch.cat([alone[i][j] for i in (0, 2, 5, 1, 4, 3)]) for j in range(4)]
    torch.testing.assert_close(states, expect[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(goals, expect[1])
    torch.testing.assert_close(prev, expect[2])
    torch.testing.assert_close(last, expect[3])


def _pool_actions_episode_by_episode(data, prev_actions, k):
    """The start-state pool's action windows as ``filtered_start_states`` built them one
    episode and one step at a time (the reference for its batched copies)."""
    from lssm_cli.control.mbac import pool_order

    prevs, lasts = [], []
    for t, chunk in pool_order(data, k):
        for i in chunk:
            u = data.u[i]
            padded = np.concatenate([np.zeros((prev_actions, u.shape[1]), np.float32), u])
            prevs.append(torch.from_numpy(np.stack([padded[j : j + prev_actions].reshape(-1) for j in range(k - 1, t)])))
            lasts.append(torch.from_numpy(np.concatenate([np.zeros_like(u[:1]), u])[k - 1 : t]))
    return torch.cat(prevs), torch.cat(lasts)


@pytest.mark.parametrize("prev_actions, init_steps", [(0, 1), (1, 1), (3, 1), (2, 3)])
def test_start_state_action_windows_are_the_episode_by_episode_ones(panda_config, make_episode, prev_actions, init_steps):
    from lssm_cli.control.mbac import filtered_start_states
    from lssm_cli.data.sequences import Sequences

    rng = np.random.default_rng(3)
    data = Sequences.from_episodes(panda_config, [make_episode(panda_config, n, rng) for n in (6, 9, 6, 4, 9)])
    params = SLDSParams(**{**SLDSDVBF.presets["small"], "init_steps": init_steps})
    model = SLDSDVBF(params, data.obs_dim, data.act_dim, data.goal_dim)
    _, _, prev, last = filtered_start_states(model, data, prev_actions=prev_actions)
    ref_prev, ref_last = _pool_actions_episode_by_episode(data, prev_actions, init_steps)
    assert prev.dtype == ref_prev.dtype and last.dtype == ref_last.dtype
    assert torch.equal(prev, ref_prev) and torch.equal(last, ref_last)


def test_hindsight_goal_pool_is_the_pose_reached_at_each_start(panda_config, make_episode):
    from lssm_cli.config.normalise import Normaliser
    from lssm_cli.control.mbac import achieved_goal_pool, filtered_start_states
    from lssm_cli.data.sequences import Sequences
    from lssm_cli.envs.panda import PandaReachEnv

    rng = np.random.default_rng(2)
    eps = [make_episode(panda_config, n, rng) for n in (5, 7, 5)]
    data = Sequences.from_episodes(panda_config, eps)
    data.raw = eps
    model = SLDSDVBF(SLDSParams(**SLDSDVBF.presets["small"]), data.obs_dim, data.act_dim, data.goal_dim)
    states, *_ = filtered_start_states(model, data)
    goals, ends = achieved_goal_pool(data, PandaReachEnv.achieved_goal)
    assert goals.shape == (len(states), data.goal_dim)
    norm = Normaliser(panda_config)
    order = [(0, s) for s in range(5)] + [(2, s) for s in range(5)] + [(1, s) for s in range(7)]  # by length
    for j, (e, s) in enumerate(order):
        obs = {k: v[s] for k, v in eps[e].observations.items()}
        want = norm.flatten({"goal_position": obs["ee_position"], "goal_orientation": obs["ee_orientation"]}, goal=True)
        torch.testing.assert_close(goals[j], torch.as_tensor(want, dtype=torch.float32))
    assert ends.tolist() == [4] * 5 + [9] * 5 + [16] * 7


def test_fit_policy_with_hindsight_goals(tmp_path, write_dataset):
    data = write_dataset(tmp_path / "d.h5", 4, steps=12)
    model = tmp_path / "m.ckpt"
    fit([data], model, FitConfig(params={"z_dim": 4}, train={"batch_size": 4, "min_window": 6, "max_window": 8}), 2)
    out = fit_policy(model, [data], tmp_path / "p.ckpt", 3, overrides={"hindsight_goals": 0.5, "hindsight_steps": 5})
    assert out.steps == 3 and np.isfinite(out.metrics["imagined_return"])


def test_clipped_rollout_rewards_stay_in_the_range_seen():
    agent = _agent()
    z0 = torch.randn(16, agent.model.state_dim) * 3
    goal = torch.randn(16, 3)
    torch.manual_seed(2)
    _, _, free, _ = imagine_rollout(agent, z0, goal, horizon=4)
    lo, hi = float(free.detach().quantile(0.3)), float(free.detach().quantile(0.7))
    torch.manual_seed(2)
    _, _, clipped, _ = imagine_rollout(agent, z0, goal, horizon=4, reward_range=(lo, hi))
    assert float(clipped.detach().min()) >= lo and float(clipped.detach().max()) <= hi
    torch.testing.assert_close(clipped, free.clamp(lo, hi))


@pytest.mark.parametrize("over", [{}, {"switching": "concrete", "init_steps": 3}], ids=["gaussian", "concrete-init3"])
def test_a_policy_acts_through_the_fast_filter_as_through_the_reference_filter(tmp_path, mbac_checkpoint, over):
    """collect --policy -p deterministic=1 and evaluate: the same actions as filter_step's."""
    from lssm_cli.control.runtime import make_collection_policy
    from lssm_cli.models.deploy import FastFilter, ReferenceFilter

    path = mbac_checkpoint(tmp_path / "p.ckpt", **over)
    fast = make_collection_policy(str(path), default_robot_config("panda-sim"), {"deterministic": "1"})
    ref = MBACRuntime.from_checkpoint(path, deterministic=True, fast_filter=False)
    assert isinstance(fast.filter, FastFilter) and isinstance(ref.filter, ReferenceFilter)
    env = make_env("panda-sim")
    worst, moved = 0.0, 0.0
    for i in range(2):
        seed, _ = episode_seeds(0, i)
        obs, _ = env.reset(seed=seed)
        fast.reset(np.random.default_rng(i), obs)
        ref.reset(np.random.default_rng(i), obs)
        for _ in range(30):
            a, b = fast.act(obs), ref.act(obs)
            worst, moved = max(worst, float(np.abs(a - b).max())), max(moved, float(np.abs(a).max()))
            obs, *_ = env.step(a.astype(np.float32))
    env.close()
    assert worst < 1e-5 and moved > 1e-2, (worst, moved)


@pytest.mark.parametrize("model", ["rssm", "lstm"])
def test_models_without_a_fast_filter_act_through_filter_step(tmp_path, mbac_checkpoint, model):
    from lssm_cli.control.runtime import load_policy
    from lssm_cli.models.deploy import ReferenceFilter

    policy = load_policy(mbac_checkpoint(tmp_path / "p.ckpt", model=model))
    assert isinstance(policy.filter, ReferenceFilter)
    summary, _ = evaluate_policy(policy, make_env("panda-sim"), episodes=1)
    assert np.isfinite(summary["return_mean"])


def test_a_version_1_policy_checkpoint_loads_and_acts(tmp_path):
    """A policy checkpoint as format version 1 wrote it (recorded metadata, weights of the
    architecture it describes) loads through the migration."""
    import json
    from pathlib import Path

    from lssm_cli.control.mbac import build_agent
    from lssm_cli.control.runtime import load_policy
    from lssm_cli.models.checkpoint import parse_meta

    text = (Path(__file__).parents[1] / "models" / "data" / "v1-mbac-policy.json").read_text()
    torch.manual_seed(0)
    weights = build_agent(parse_meta(json.loads(text)), "v1").state_dict()
    path = tmp_path / "old.ckpt"
    torch.save({"meta": text, "model": weights, "optimizer": None, "rng": torch.get_rng_state()}, path)
    policy = load_policy(path)
    assert policy.meta.env_id == "lssm/PointMass-v0" and policy.meta.format_version == 1
    env = make_env("point-mass")
    obs, _ = env.reset(seed=0)
    policy.reset(np.random.default_rng(0), obs)
    assert -1 <= policy.act(obs)[0] <= 1
