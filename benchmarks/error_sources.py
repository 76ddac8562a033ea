"""Where panda-sim's reaching error comes from, in centimetres (issue 14, "where the error
comes from").

Run: python benchmarks/error_sources.py MODEL.ckpt HELDOUT.h5 [--policy POLICY.ckpt] [--episodes 20]

1. The floor set by the model: the end-effector position decoded from the filtered state
   (posterior means) against the recorded one, on episodes the model never saw, by the
   end effector's distance from the goal.
2. Open-loop error: from states filtered over at least ``--filter-steps`` observations
   (every 10th step of each episode), the position predicted 1, 5 and 10 steps ahead under the recorded actions (the model's
   mean transitions), against the recording; beside it the error of assuming the arm stays
   where it is (static).
3. Imagination against reality (with ``--policy``): from the same first observation, the
   policy's final distance to the goal after the episode's 50 steps inside the model
   (decoded) and in the env, on ``--episodes`` fixed seeds.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from lssm_cli.config import Normaliser
from lssm_cli.config.robot import RobotConfig
from lssm_cli.control.mbac import MBACRuntime, imagine_rollout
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
    start = 0
    for s in robot.streams:
        if s.goal:
            continue
        width = robot.step_feature_dim(s)
        if s.name == "ee_position":
            return slice(start, start + width)
        start += width
    raise SystemExit("the model's robot config has no ee_position stream")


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


@torch.no_grad()
def imagination_gap(policy_path: str, episodes: int, seed: int = 7) -> dict:
    policy = MBACRuntime.from_checkpoint(policy_path)
    agent, norm = policy.agent, policy.norm
    cut = _ee_slice(policy.robot_config)
    env = make_env("panda-sim", robot_config=policy.robot_config)
    imagined, real = [], []
    for i in range(episodes):
        env_seed, rng = episode_seeds(seed, i)
        ep = run_episode(env, policy, env_seed, rng)
        obs0 = {k: v[0] for k, v in ep.observations.items()}
        x = torch.as_tensor(norm.flatten(obs0, goal=False), dtype=torch.float32)[None]
        g = torch.as_tensor(norm.flatten(obs0, goal=True), dtype=torch.float32)[None]
        belief = agent.model.filter_step(agent.model.initial_belief(1), torch.zeros(1, agent.model.act_dim), x)
        states, *_ = imagine_rollout(agent, belief.state, g, ep.num_steps, policy_noise=False, model_noise=False)
        ee = norm.denormalise("ee_position", agent.model.decode(states[:, -1])[0][..., cut].numpy())[0]
        imagined.append(float(np.linalg.norm(ee - obs0["goal_position"]) * 100))
        real.append(float(ep.infos["position_error"][-1] * 100))
    env.close()
    return {"episodes": episodes, "final_distance_in_model_cm": _stats(np.array(imagined)),
            "final_distance_in_env_cm": _stats(np.array(real))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("data")
    ap.add_argument("--policy")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--filter-steps", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, meta = load_model(args.model)
    model.eval()
    data = Sequences.from_datasets([args.data], robot=meta.robot, keep_raw=True)
    out = {"model": args.model, "data": args.data, "episodes": len(data.ids), **model_floor(model, data, args.filter_steps)}
    if args.policy:
        out["imagination_vs_env"] = imagination_gap(args.policy, args.episodes)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
