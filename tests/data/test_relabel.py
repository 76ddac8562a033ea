"""Goal relabelling of training windows (thesis 3.5.1) with the env's reward."""

import numpy as np
import torch

from lssm_cli.data.relabel import GoalRelabeller
from lssm_cli.data.sequences import Sequences


def test_relabelled_windows_get_the_new_goal_and_its_reward(panda_config, make_episode):
    from lssm_cli.envs import make_env

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    eps = [make_episode(panda_config, 12, rng) for _ in range(4)]
    for i, e in enumerate(eps):
        e.observations["goal_position"][:] = [0.1 * i, 0.5, 0.4]  # one goal per episode
        e.observations["goal_orientation"][:] = e.observations["goal_orientation"][0]
    seqs = Sequences.from_episodes(panda_config, eps)
    env = make_env("panda-sim")
    relabel = GoalRelabeller(panda_config, eps, env.unwrapped.compute_reward, share=1.0)
    episodes, starts, length = seqs.sample_spans(np.random.default_rng(1), 6, 5)
    batch = seqs.batch(list(zip(episodes, starts)), length)
    out = relabel(batch, episodes, starts, np.random.default_rng(2))
    for b, (e, s) in enumerate(zip(episodes, starts)):
        g_pos = relabel.norm.denormalise("goal_position", out.g[b, 0, :3].numpy())  # recover the donor from g
        donor = int(round(g_pos[0] / 0.1))
        assert 0 <= donor < 4 and np.allclose(g_pos, [0.1 * donor, 0.5, 0.4], atol=1e-6)
        assert torch.equal(out.g[b], out.g[b, :1].expand_as(out.g[b]))  # the same goal all window long
        obs = {k: v[s + 1 : s + 1 + length].copy() for k, v in eps[e].observations.items()}
        obs["goal_position"][:] = [0.1 * donor, 0.5, 0.4]
        obs["goal_orientation"][:] = eps[donor].observations["goal_orientation"][0]
        prev = eps[e].actions[s - 1 : s + length - 1] if s > 0 else np.concatenate([np.zeros((1, 7)), eps[e].actions[: length - 1]])
        expect = env.unwrapped.compute_reward(obs, eps[e].actions[s : s + length], prev)
        np.testing.assert_allclose(out.r[b].numpy(), expect, rtol=1e-5, atol=1e-5)
    assert torch.equal(out.x, batch.x) and torch.equal(out.u, batch.u)
    # the env's own rewards come back when the goal is the recorded one
    same = relabel.window(0, 3, 5, {k: eps[0].observations[k][0] for k in ("goal_position", "goal_orientation")})
    np.testing.assert_allclose(same[0], env.unwrapped.compute_reward(
        {k: v[4:9] for k, v in eps[0].observations.items()}, eps[0].actions[3:8], eps[0].actions[2:7]), rtol=1e-5)
    none = GoalRelabeller(panda_config, eps, env.unwrapped.compute_reward, share=0.0)(batch, episodes, starts, np.random.default_rng(2))
    assert torch.equal(none.r, batch.r) and torch.equal(none.g, batch.g)
    env.close()


def test_fit_model_relabels_goals_when_asked(tmp_path, write_dataset):
    from typer.testing import CliRunner

    from lssm_cli.cli.main import app

    data = write_dataset(tmp_path / "d.h5", 6, steps=20)
    r = CliRunner().invoke(app, ["fit-model", str(data), "--out", str(tmp_path / "m.ckpt"), "--steps", "4", "-q",
                                 "--set", "train.relabel_goals=0.5", "--set", "train.log_every=2"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["fit-model", str(data), "--out", str(tmp_path / "n.ckpt"), "--steps", "4", "-q",
                                 "--set", "train.relabel_goals=2"])
    assert r.exit_code == 2 and "relabel_goals" in r.output


def test_hindsight_goals_are_poses_the_window_reaches(panda_config, make_episode):
    from lssm_cli.envs import make_env

    rng = np.random.default_rng(0)
    eps = [make_episode(panda_config, 12, rng) for _ in range(3)]
    seqs = Sequences.from_episodes(panda_config, eps)
    env = make_env("panda-sim")
    relabel = GoalRelabeller(panda_config, eps, env.unwrapped.compute_reward, share=1.0, hindsight=1.0,
                             achieved_goal=env.unwrapped.achieved_goal)
    episodes, starts, length = seqs.sample_spans(np.random.default_rng(1), 8, 5)
    batch = seqs.batch(list(zip(episodes, starts)), length)
    out = relabel(batch, episodes, starts, np.random.default_rng(2))
    for b, (e, s) in enumerate(zip(episodes, starts)):
        g_pos = out.g[b, 0, :3].numpy()  # normalised (and clipped to the goal range) like the poses below
        reached = relabel.norm.normalise("goal_position", eps[e].observations["ee_position"][s + 1 : s + 1 + length])
        j = int(np.argmin(np.linalg.norm(reached - g_pos, axis=1)))  # after one of the window's actions
        np.testing.assert_allclose(g_pos, reached[j], atol=1e-5)  # one of the window's own poses
        # at that step the position and orientation errors vanish: the largest reward terms
        obs = {k: v[s + 1 + j : s + 2 + j].copy() for k, v in eps[e].observations.items()}
        obs["goal_position"][:] = obs["ee_position"]
        obs["goal_orientation"][:] = obs["ee_orientation"]
        prev = eps[e].actions[s + j - 1 : s + j] if s + j > 0 else np.zeros((1, 7))
        np.testing.assert_allclose(out.r[b, j].item(), env.unwrapped.compute_reward(obs, eps[e].actions[s + j : s + j + 1], prev)[0], rtol=1e-5, atol=1e-5)
    env.close()
    try:
        GoalRelabeller(panda_config, eps, env.unwrapped.compute_reward, share=1.0, hindsight=0.5)
    except Exception as err:
        assert "achieved_goal" in str(err)
    else:
        raise AssertionError("hindsight without achieved_goal must be refused")
