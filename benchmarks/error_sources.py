"""Where panda-sim's reaching error comes from, in centimetres (issue 14, "where the error
comes from").

Run: python benchmarks/error_sources.py MODEL.ckpt HELDOUT.h5 [--policy POLICY.ckpt] [--episodes 20] [--reach-gain 0.4]
     [--settle 40] [--long-horizon 30] [--mc-steps 300]

1. The floor set by the model: the end-effector position decoded from the filtered state
   (posterior means) against the recorded one, on episodes the model never saw, by the
   end effector's distance from the goal.
2. Open-loop error: from states filtered over at least ``--filter-steps`` observations
   (every 10th step of each episode), the position predicted 1, 5 and 10 steps ahead under the recorded actions (the model's
   mean transitions), against the recording; beside it the error of assuming the arm stays
   where it is (static).
3. The reward head: on the held-out steps, its prediction against the recorded reward, and
   the goal-distance part of each (the reward minus eq. 3.16's action terms, which the
   recorded actions give): the part that pulls a policy to its goal.
4. A reaching controller in the model: a joint-space P controller towards the env's IK goal
   joint angles (gain ``--reach-gain``) runs ``--episodes`` episodes in the env; the same
   actions run open loop through the model from the first filtered state. Its final
   distance in the env against the model's prediction: what the model believes reaching
   actions do, and its eq. 3.16 return in both.
5. Imagination against reality (with ``--policy``): from the same first observation, the
   policy's final distance to the goal after the episode's 50 steps inside the model
   (decoded, ``imagined_goal_distance``) and in the env, on ``--episodes`` fixed seeds;
   the closest it came in each, and the median distance every 10 steps (a policy that
   gets close and drifts away again ends further than its closest).
6. The objective's optimum (with ``--policy``): from 64 held-out filtered states, the policy
   runs ``--settle`` steps in the model (mean transitions) to where it settles; from there
   open-loop commands are optimised by gradient ascent (Adam, starting from the policy's own)
   on (a) the policy's training objective, eq. 3.13 (its horizon H of imagined rewards plus
   gamma^H V, clipped by the ranges of the policy's training data as in training), and on (b) ``--long-horizon`` steps of imagined rewards alone. If (a) gains
   little where (b) gets much closer, the policy optimises its objective well and the value
   function's slope is what keeps it from the goal.
7. The value's calibration (with ``--policy``): from 256 held-out filtered states, rollouts
   as in training (H steps, the policy's and the model's noise); at z_H, where eq. 3.13
   reads the value, V(z_H) against the policy's own discounted return from there, the Monte
   Carlo sum of ``--mc-steps`` imagined rewards (mean of 3 rollouts), by the decoded
   distance to the goal at z_H. A V above its return is an optimistic critic; a return that
   hardly changes with the distance means the policy drifts back from closer states (then
   V^pi is flat there whatever the critic).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from lssm_cli.config import Normaliser
from lssm_cli.config.robot import RobotConfig
from lssm_cli.control.mbac import (
    MBACAgent,
    MBACParams,
    MBACRuntime,
    clip_ranges,
    discounted_return,
    feature_slices,
    filtered_start_states,
    imagine_rollout,
    imagined_goal_distance,
    reward_function,
)
from lssm_cli.data.sequences import Sequences
from lssm_cli.envs import make_env
from lssm_cli.models.train import load_model
from lssm_cli.run.collect import episode_seeds, run_episode

BINS = ((0.0, 0.10), (0.10, 0.30), (0.30, np.inf))
STRIDE = 10  # steps between the starts of open-loop predictions in an episode


def _stats(err_cm: np.ndarray) -> dict[str, float]:
    if err_cm.size == 0:
        return {"n": 0}
    return {"n": int(err_cm.size), "median": round(float(np.median(err_cm)), 2), "mean": round(float(err_cm.mean()), 2),
            "p90": round(float(np.percentile(err_cm, 90)), 2)}


def _ee_slice(robot: RobotConfig) -> slice:
    cut = feature_slices(robot, goal=False).get("ee_position")
    if cut is None:
        raise SystemExit("the model's robot config has no ee_position stream")
    return cut


@torch.no_grad()
def model_floor(model, data: Sequences, filter_steps: int, horizons=(1, 5, 10)) -> dict:
    norm, cut = Normaliser(data.robot), _ee_slice(data.robot)
    decode = lambda s: norm.denormalise("ee_position", model.decode(s)[0][..., cut].numpy())  # noqa: E731
    filt, by_bin = [], {b: [] for b in BINS}
    ahead = {h: [] for h in horizons}
    static = {h: [] for h in horizons}
    for i, ep_id in enumerate(data.ids):
        raw = data.raw[ep_id].observations
        ee, goal = np.asarray(raw["ee_position"]), np.asarray(raw["goal_position"])
        t = len(data.u[i])  # states of x_0..x_{T-1}, each having seen the actions before it
        x, u = torch.from_numpy(data.x[i][:t])[None], torch.from_numpy(data.u[i])[None]
        states = model.filter(x, u, sample=False)[0]
        err = np.linalg.norm(decode(states) - ee[: len(states)], axis=-1) * 100
        dist = np.linalg.norm(ee - goal, axis=-1)[: len(states)]
        filt.append(err)
        for lo, hi in BINS:
            by_bin[(lo, hi)].append(err[(dist >= lo) & (dist < hi)])
        for s in range(filter_steps - 1, t - max(horizons) + 1, STRIDE):  # the state after x_s, then u_s, u_{s+1}, ...
            state = states[s : s + 1]
            for h in range(1, max(horizons) + 1):
                state = model.imagine(state, u[:, s + h - 1], sample=False)
                if h in ahead:
                    ahead[h].append(float(np.linalg.norm(decode(state)[0] - ee[s + h]) * 100))
                    static[h].append(float(np.linalg.norm(ee[s] - ee[s + h]) * 100))
    name = lambda b: f"{b[0] * 100:.0f}-{b[1] * 100:.0f} cm" if np.isfinite(b[1]) else f">= {b[0] * 100:.0f} cm"  # noqa: E731
    return {"filtered_decoding_cm": _stats(np.concatenate(filt)),
            "filtered_decoding_by_distance_to_goal": {name(b): _stats(np.concatenate(v)) for b, v in by_bin.items()},
            "open_loop_cm": {str(h): _stats(np.array(v)) for h, v in ahead.items()},
            "static_cm": {str(h): _stats(np.array(v)) for h, v in static.items()}}


EQ316_ACTION_WEIGHTS = (0.25, 1.0)  # eq. 3.16: 0.25 |u_t|^2 + |u_t - u_{t-1}|^2 (normalised actions)


def _action_terms(u: torch.Tensor, u_prev: torch.Tensor) -> torch.Tensor:
    a, b = EQ316_ACTION_WEIGHTS
    return a * (u**2).sum(-1) + b * ((u - u_prev) ** 2).sum(-1)


@torch.no_grad()
def reward_head(model, data: Sequences) -> dict:
    """The reward head against the recorded rewards on ``data``: all of it and its
    goal-distance part (both with eq. 3.16's action terms of the recorded actions added back)."""
    z, g, _, last = filtered_start_states(model, data)
    k = getattr(model.params, "init_steps", 1)
    u = torch.from_numpy(np.concatenate([ui[k - 1 :] for ui in data.u]))
    r = torch.from_numpy(np.concatenate([ri[k - 1 :] for ri in data.r]))
    head = model.reward(z, u, g, last)
    act = _action_terms(u, last)
    corr = lambda a, b: round(float(np.corrcoef(a.numpy(), b.numpy())[0, 1]), 3)
    rmse = lambda a, b: round(float(((a - b) ** 2).mean().sqrt()), 3)
    return {"steps": len(r), "reward_corr": corr(head, r), "reward_rmse": rmse(head, r), "reward_std": round(float(r.std()), 3),
            "action_terms_share_of_variance": round(float(act.var() / r.var()), 3),
            "goal_part_corr": corr(head + act, r + act), "goal_part_rmse": rmse(head + act, r + act),
            "goal_part_std": round(float((r + act).std()), 3)}


@torch.no_grad()
def reaching_controller(model_path: str, episodes: int, gain: float, seed: int = 7) -> dict:
    """A joint-space P controller towards the env's IK goal joint angles, in the env and its
    actions open loop in the model (``imagine_rollout`` with ``commands``, eq. 3.16 scored
    by the model's decoded states: ``reward=decoded``)."""
    model, meta = load_model(model_path)
    model.eval()
    robot = meta.robot
    norm = Normaliser(robot)
    agent = MBACAgent(model, MBACParams(hidden=1, layers=1), reward_fn=reward_function(MBACParams(reward="decoded"), "panda-sim", robot))
    cut, goal_cut = _ee_slice(robot), feature_slices(robot, goal=True)["goal_position"]
    env = make_env("panda-sim", robot_config=robot)
    real, imagined, ret_env, ret_model = [], [], [], []
    for i in range(episodes):
        env_seed, _ = episode_seeds(seed, i)
        obs, _ = env.reset(seed=env_seed)
        x0 = torch.as_tensor(norm.flatten(obs, goal=False), dtype=torch.float32)[None]
        g = torch.as_tensor(norm.flatten(obs, goal=True), dtype=torch.float32)[None]
        us, total = [], 0.0
        for _ in range(env.unwrapped.episode_steps):
            u = np.clip(gain * (env.unwrapped.goal_joint_angles - obs["joint_angles"]), -0.6, 0.6)
            us.append(norm.normalise_action(u))
            obs, r, term, trunc, info = env.step(u)
            total += r
            if term or trunc:
                break
        belief = model.filter_step(model.initial_belief(1), torch.zeros(1, model.act_dim), x0)
        cmd = torch.as_tensor(np.array(us), dtype=torch.float32)[None]
        states, _, rewards, _ = imagine_rollout(agent, belief.state, g, len(us), commands=cmd, model_noise=False)
        d = (model.decode(states[:, -1])[0][..., cut] - g[:, goal_cut]).norm(dim=-1)
        real.append(info["position_error"] * 100)
        imagined.append(float(d[0]) * 100)
        ret_env.append(total)
        ret_model.append(float(rewards.sum()))
    env.close()
    return {"episodes": episodes, "gain": gain, "final_distance_in_env_cm": _stats(np.array(real)),
            "final_distance_in_model_cm": _stats(np.array(imagined)),
            "return_in_env": round(float(np.mean(ret_env)), 2), "return_in_model": round(float(np.mean(ret_model)), 2)}


@torch.no_grad()
def imagination_gap(policy_path: str, episodes: int, seed: int = 7) -> dict:
    policy = MBACRuntime.from_checkpoint(policy_path)
    agent, norm = policy.agent, policy.norm
    cut, goal_cut = _ee_slice(policy.robot_config), feature_slices(policy.robot_config, goal=True)["goal_position"]
    env = make_env("panda-sim", robot_config=policy.robot_config)
    imagined, real, model_path, env_path = [], [], [], []
    for i in range(episodes):
        env_seed, rng = episode_seeds(seed, i)
        ep = run_episode(env, policy, env_seed, rng)
        obs0 = {k: v[0] for k, v in ep.observations.items()}
        x = torch.as_tensor(norm.flatten(obs0, goal=False), dtype=torch.float32)[None]
        g = torch.as_tensor(norm.flatten(obs0, goal=True), dtype=torch.float32)[None]
        belief = agent.model.filter_step(agent.model.initial_belief(1), torch.zeros(1, agent.model.act_dim), x)
        d = imagined_goal_distance(agent, belief.state, g, ep.num_steps, cut, goal_cut)  # normalised units: metres
        imagined.append(float(d[0, -1]) * 100)
        real.append(float(ep.infos["position_error"][-1] * 100))
        model_path.append(d[0].numpy() * 100)
        env_path.append(np.asarray(ep.infos["position_error"]) * 100)
    env.close()
    steps = list(range(0, min(map(len, env_path)), 10))
    model_path, env_path = (np.stack([p[: steps[-1] + 1] for p in paths]) for paths in (model_path, env_path))
    return {"episodes": episodes, "final_distance_in_model_cm": _stats(np.array(imagined)),
            "final_distance_in_env_cm": _stats(np.array(real)),
            "closest_in_model_cm": _stats(model_path.min(1)), "closest_in_env_cm": _stats(env_path.min(1)),
            "median_distance_by_step_cm": {"steps": steps, **{k: [round(float(v), 1) for v in np.median(p[:, steps], 0)]
                                                             for k, p in (("model", model_path), ("env", env_path))}}}


def _policy_starts(policy_path: str, data: Sequences, starts: int):
    """The policy's agent and settings, the end-effector and goal-position slices, its
    training's clip ranges (by the ranges of its own datasets, as training clipped) and
    ``starts`` filtered start states of ``data`` spread over it (states, goals, prevs, lasts)."""
    policy = MBACRuntime.from_checkpoint(policy_path)
    agent, params = policy.agent, MBACParams(**policy.meta.params)
    cut, goal_cut = _ee_slice(policy.robot_config), feature_slices(policy.robot_config, goal=True)["goal_position"]
    torch.manual_seed(0)
    ranges = clip_ranges(Sequences.from_datasets(policy.meta.datasets, robot=policy.robot_config), params)
    with torch.no_grad():
        states, goals, prevs, lasts = filtered_start_states(agent.model, data, params.prev_actions)
        pick = torch.linspace(0, len(states) - 1, starts).long()
    return agent, params, (cut, goal_cut), ranges, (states[pick], goals[pick], prevs[pick], lasts[pick])


def objective_optimum(policy_path: str, data: Sequences, settle: int, long_horizon: int, iters: int = 300) -> dict:
    agent, params, (cut, goal_cut), (reward_range, value_range), (z0, g, prev0, last0) = _policy_starts(policy_path, data, 64)
    with torch.no_grad():
        settled, acts, _, conds = imagine_rollout(agent, z0, g, settle, prev0, last0, reward_range,
                                                  policy_noise=False, model_noise=False)
    z, u_last, prev = settled[:, -1], acts[:, -1], conds[:, -1, g.shape[1]:]

    def dist_cm(s: torch.Tensor) -> torch.Tensor:  # decoded end effector to goal; normalised units are metres
        return (agent.model.decode(s)[0][..., cut].clamp(-1, 1) - g[:, None, goal_cut]).norm(dim=-1) * 100

    def objective(horizon: int, value: bool, commands: torch.Tensor | None):
        s, a, r, c = imagine_rollout(agent, z, g, horizon, prev, u_last, reward_range, commands=commands,
                                     policy_noise=False, model_noise=False)
        return discounted_return(r, agent.value(s[:, -1], c[:, -1]).clamp(*value_range) if value else None, params.gamma), s, a

    out = {"starts": 64, "settle_steps": settle, "settled_distance_cm": round(float(dist_cm(z[:, None]).median()), 1)}
    for name, horizon, value in (("policy_objective", params.horizon, params.critic == "value"), ("rewards_only", long_horizon, False)):
        with torch.no_grad():  # the policy's own commands: the start of the search
            j0, s0, a0 = objective(horizon, value, None)
        raw = torch.atanh(((a0 - agent.command_mid) / agent.command_half).clamp(-0.999, 0.999)).requires_grad_(True)
        opt = torch.optim.Adam([raw], lr=0.05)
        for _ in range(iters):
            j, _, _ = objective(horizon, value, torch.tanh(raw))
            opt.zero_grad()
            (-j.mean()).backward()
            opt.step()
        with torch.no_grad():
            j1, s1, _ = objective(horizon, value, torch.tanh(raw))
        out[name] = {"horizon": horizon, "value": value, "objective_policy": round(j0.mean().item(), 4),
                     "objective_optimised": round(j1.mean().item(), 4),
                     "distance_policy_cm": round(float(dist_cm(s0)[:, -1].median()), 1),
                     "distance_optimised_cm": round(float(dist_cm(s1)[:, -1].median()), 1)}
    return out


def value_calibration(policy_path: str, data: Sequences, mc_steps: int, starts: int = 256, samples: int = 3) -> dict:
    agent, params, (cut, goal_cut), (reward_range, value_range), (z0, g, prev0, last0) = _policy_starts(policy_path, data, starts)
    with torch.no_grad():
        s, a, _, c = imagine_rollout(agent, z0, g, params.horizon, prev0, last0, reward_range)
        z, u_last, prev = s[:, -1], a[:, -1], c[:, -1, g.shape[1]:]
        value = agent.value(z, c[:, -1]).clamp(*value_range)
        mc = torch.stack([discounted_return(imagine_rollout(agent, z, g, mc_steps, prev, u_last, reward_range)[2], None,
                                            params.gamma) for _ in range(samples)]).mean(0)
        dist = ((agent.model.decode(z)[0][:, cut].clamp(-1, 1) - g[:, goal_cut]).norm(dim=-1) * 100).numpy()
    value, mc = value.numpy(), mc.numpy()
    rows = []
    for lo, hi in ((0, 5), (5, 10), (10, 15), (15, 20), (20, 30), (30, np.inf)):
        m = (dist >= lo) & (dist < hi)
        if m.any():
            rows.append({"distance_cm": [lo, hi], "states": int(m.sum()), "value": round(float(value[m].mean()), 3),
                         "return": round(float(mc[m].mean()), 3)})
    return {"starts": starts, "mc_steps": mc_steps, "value_mean": round(float(value.mean()), 3),
            "return_mean": round(float(mc.mean()), 3), "correlation": round(float(np.corrcoef(value, mc)[0, 1]), 3),
            "by_distance": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("data")
    ap.add_argument("--policy")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--filter-steps", type=int, default=10)
    ap.add_argument("--reach-gain", type=float, default=0.4, help="the reaching P controller's gain, (rad/s) per rad")
    ap.add_argument("--settle", type=int, default=40, help="model steps the policy runs before its objective is optimised")
    ap.add_argument("--long-horizon", type=int, default=30, help="imagined steps of the rewards-only optimisation")
    ap.add_argument("--mc-steps", type=int, default=300, help="imagined steps of the value's Monte Carlo check")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, meta = load_model(args.model)
    model.eval()
    data = Sequences.from_datasets([args.data], robot=meta.robot, keep_raw=True)
    out = {"model": args.model, "data": args.data, "episodes": len(data.ids), **model_floor(model, data, args.filter_steps),
           "reward_head": reward_head(model, data),
           "reaching_controller": reaching_controller(args.model, args.episodes, args.reach_gain)}
    if args.policy:
        out["imagination_vs_env"] = imagination_gap(args.policy, args.episodes)
        out["objective_optimum"] = objective_optimum(args.policy, data, args.settle, args.long_horizon)
        out["value_calibration"] = value_calibration(args.policy, data, args.mc_steps)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
