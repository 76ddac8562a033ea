"""Model-free baseline: stable-baselines3 SAC on the lssm envs (thesis 3.6.2, Table A.5).

SAC itself is stable-baselines3's; this module only adapts the env and the checkpoints:

* Observations: ``Normaliser.flatten`` of every stream of the robot config (goal streams
  included), as float32, and the last ``frame_stack`` (3) of them concatenated, oldest
  first (velocities are not observed; 3.6.2). At reset the stack is filled with copies of
  the reset observation.
* Actions: SAC acts in [-1, 1]^n (a symmetric box, as SB3 expects) and the wrapper maps them
  affinely to the env's physical limits, ``low + (a + 1) / 2 * (high - low)``.
* Reward, termination and truncation: the env's, unchanged (SB3 bootstraps over time-limit
  truncations).
* With ``her``: the env's goal view (``lssm_cli.envs.goal.GoalObservation``: the stacked
  normalised state streams, goal streams left out, and the achieved and desired goal) for
  SB3's ``MultiInputPolicy`` and ``HerReplayBuffer``; the actor sees the three concatenated
  in SB3's key order (achieved goal, desired goal, observation).

Checkpoints are lssm checkpoints (``save_checkpoint``: tensors and JSON only, read with
``weights_only=True``): the state dict of the SB3 actor (``model.policy.actor``) and meta
describing the spaces and the actor's architecture, from which the actor is rebuilt at load
time. SB3's own ``.zip`` (cloudpickle) is never written or read.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from lssm_cli.config import Normaliser, RobotConfig
from lssm_cli.control.settings import SACParams, resolve_sac
from lssm_cli.envs import default_robot_config, env_class, make_env, resolve_env_id
from lssm_cli.envs.goal import FrameStack, GoalObservation, observed_goal_vectors
from lssm_cli.errors import LssmError, MissingExtraError, UsageError
from lssm_cli.models.checkpoint import (
    Checkpoint,
    CheckpointError,
    SACAction,
    SACActor,
    SACPolicyMeta,
    read_checkpoint,
    save_checkpoint,
)
from lssm_cli.models.trainer import TrainingLog

KIND = "sac-policy"
FRAME_STACK = SACParams.model_fields["frame_stack"].default

ACTIVATIONS = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "elu": torch.nn.ELU}


def require_sb3():
    """stable_baselines3, or MissingExtraError naming the extra that installs it."""
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        raise MissingExtraError("SAC", "sac", "stable-baselines3>=2.3") from None
    return stable_baselines3


# ---------------------------------------------------------------------------- spaces


def to_physical(a: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Normalised actions in [-1, 1] (clipped) to physical units in [low, high]."""
    a = np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)
    return np.clip(low + (a + 1.0) * 0.5 * (high - low), low, high)


def _features(normaliser: Normaliser, obs: Mapping[str, np.ndarray]) -> np.ndarray:
    return normaliser.flatten(obs).astype(np.float32)


def _obs_space(dim: int) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)


def _act_space(dim: int) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape=(dim,), dtype=np.float32)


class StackedFeatures(gymnasium.Wrapper):
    """An lssm env seen by SAC: stacked normalised flat features, actions in [-1, 1].

    Observations are ``Normaliser.flatten`` of all streams (goal included, float32), the
    last ``frame_stack`` concatenated oldest first; ``reset`` fills the stack with copies
    of the reset observation. Actions in [-1, 1] are clipped and scaled to the action
    limits of the robot config (the env's limits). Rewards, terminations, truncations and infos are the env's.
    """

    def __init__(self, env: gymnasium.Env, frame_stack: int = FRAME_STACK,
                 robot_config: RobotConfig | None = None):
        robot = robot_config if robot_config is not None else env.unwrapped.robot_config
        super().__init__(NormalisedActions(env, robot))  # actions in [-1, 1] to the limits
        self.robot_config = robot
        self.normaliser = Normaliser(robot)
        self.stack = FrameStack(frame_stack)
        self.feature_dim = sum(robot.step_feature_dim(s) for s in robot.streams)
        self.observation_space = _obs_space(self.feature_dim * self.stack.k)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self.stack.reset(_features(self.normaliser, obs)), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.stack.push(_features(self.normaliser, obs)), reward, terminated, truncated, info


class NormalisedActions(gymnasium.ActionWrapper):
    """Actions in [-1, 1], clipped and scaled to the robot config's limits (``to_physical``):
    under ``StackedFeatures`` and under the goal view of HER (``GoalObservation``)."""

    def __init__(self, env: gymnasium.Env, robot_config: RobotConfig):
        super().__init__(env)
        self.action_low = np.asarray(robot_config.action_low, dtype=np.float64)
        self.action_high = np.asarray(robot_config.action_high, dtype=np.float64)
        self.action_space = _act_space(self.action_low.size)

    def action(self, action):
        return to_physical(action, self.action_low, self.action_high)


class SafetyStopsAsTruncations(gymnasium.Wrapper):
    """The env's terminations reported as truncations (``info["safety_stop"]`` True), so
    SB3 bootstraps over them as over the time limit: with rewards that are all negative
    (eq. 3.16) a terminal safety stop ends the costs, and SAC learns to provoke it."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated:
            info = {**info, "safety_stop": True}
        return obs, reward, False, truncated or terminated, info


def _training_env(env_id: str, robot: RobotConfig, hp: Mapping[str, Any]):
    """The env SAC trains in and SAC's HER arguments ({} without ``her``)."""
    env = make_env(env_id, robot_config=robot)
    if hp["safety_stop"] == "truncation":
        env = SafetyStopsAsTruncations(env)
    if not hp["her"]:
        return StackedFeatures(env, hp["frame_stack"], robot), {}
    from stable_baselines3 import HerReplayBuffer

    try:
        venv = GoalObservation(NormalisedActions(env, robot), hp["frame_stack"], robot)
    except UsageError:
        env.close()
        raise
    kwargs = {"n_sampled_goal": hp["her_goals"], "goal_selection_strategy": hp["her_strategy"],
              "copy_info_dict": True}  # the reward needs the step's actions, kept in its info
    return venv, {"replay_buffer_class": HerReplayBuffer, "replay_buffer_kwargs": kwargs}


def _observation_meta(robot: RobotConfig, venv, hp: Mapping[str, Any]) -> dict[str, Any]:
    """What the actor's input is, for ``SACRuntime`` and for people."""
    if not hp["her"]:
        return {"streams": [s.name for s in robot.streams], "feature_dim": venv.feature_dim,
                "dim": venv.feature_dim * hp["frame_stack"], "dtype": "float32",
                "layout": "Normaliser.flatten of all streams (goal included) per frame, "
                "frames concatenated oldest first; reset fills the stack with the first frame"}
    goal_dim = int(venv.observation_space["desired_goal"].shape[0])
    return {"streams": [s.name for s in robot.streams if not s.goal], "feature_dim": venv.feature_dim,
            "goal_streams": [s.name for s in robot.streams if s.goal], "goal_dim": goal_dim,
            "dim": 2 * goal_dim + venv.feature_dim * hp["frame_stack"], "dtype": "float32",
            "layout": "achieved goal, desired goal (the goal streams' raw layout; at run time the env's "
            "achieved_goal of the observation and the observed goal), then Normaliser.flatten of the "
            "state streams per frame, frames concatenated oldest first"}


# ---------------------------------------------------------------------------- params


def resolve_params(params: Mapping[str, Any] | None) -> dict[str, Any]:
    """``resolve_sac`` as a plain dict (what the checkpoint records)."""
    return resolve_sac(dict(params or {})).model_dump()


# ---------------------------------------------------------------------------- training


def _make_callback(on_progress, t0: float, log: TrainingLog, snapshot=None, save_every: int = 0):
    from stable_baselines3.common.callbacks import BaseCallback

    class Progress(BaseCallback):
        """Sums episode returns (the env's rewards) and reports after collection rounds."""

        def __init__(self):
            super().__init__()
            self.returns: list[float] = []
            self._ret = 0.0
            self._reported = (0, -1)

        def _on_step(self) -> bool:
            self._ret += float(self.locals["rewards"][0])
            if self.locals["dones"][0]:
                self.returns.append(self._ret)
                self._ret = 0.0
            return True

        def _on_rollout_start(self) -> None:
            # after the previous round's updates: the actor as it acts from here on
            if save_every and self.num_timesteps and self.num_timesteps % save_every == 0:
                snapshot(self.num_timesteps, self.returns)

        def _on_rollout_end(self) -> None:
            if len(self.returns) > self._reported[0]:
                self.report()

        def report(self) -> None:
            """Log a record and call ``on_progress`` unless this step was reported already."""
            if self.num_timesteps == self._reported[1]:
                return
            self._reported = (len(self.returns), self.num_timesteps)
            recent = self.returns[-100:]
            info = {
                "episodes": len(self.returns),
                "return_mean": float(np.mean(recent)) if recent else None,
                "return_last": self.returns[-1] if self.returns else None,
            }
            log.write(self.num_timesteps, info)
            if on_progress is not None:
                on_progress(self.num_timesteps, {**info, "wall_s": time.perf_counter() - t0})

    return Progress()


def _policy_meta(model, venv, env_id: str, robot: RobotConfig, hp: Mapping[str, Any], seed: int, trained: int,
                 returns: list[float], wall: float) -> SACPolicyMeta:
    """The ``sac-policy`` checkpoint meta of ``model``'s actor after ``trained`` env steps."""
    import stable_baselines3

    actor = model.policy.actor
    return SACPolicyMeta(
        env_id=env_id,
        robot_config=json.loads(robot.to_json()),
        hyperparameters=dict(hp),
        seed=int(seed),
        env_steps=int(trained),
        episodes=len(returns),
        return_mean_last100=float(np.mean(returns[-100:])) if returns else None,
        wall_time_s=wall,
        frame_stack=hp["frame_stack"],
        observation=_observation_meta(robot, venv, hp),
        action=SACAction(
            dim=len(robot.action_low),
            low=list(robot.action_low),
            high=list(robot.action_high),
            layout="policy acts in [-1, 1]; physical = low + (a + 1) / 2 * (high - low)",
        ),
        actor=SACActor(
            library="stable_baselines3",
            class_="stable_baselines3.sac.policies.Actor",
            policy="stable_baselines3.sac.policies.SACPolicy",
            net_arch=list(actor.net_arch),
            activation=hp["activation"],
            obs_dim=int(spaces.flatdim(venv.observation_space)),
            act_dim=int(venv.action_space.shape[0]),
            use_sde=bool(actor.use_sde),
            log_std_init=float(actor.log_std_init),
            clip_mean=float(actor.clip_mean),
        ),
        library_versions={
            "stable_baselines3": stable_baselines3.__version__,
            "gymnasium": gymnasium.__version__,
        },
    )


def snapshot_path(out: Path, env_steps: int) -> Path:
    """Where ``save_every`` puts the actor after ``env_steps``: ``policy.ckpt`` ->
    ``policy-20000.ckpt`` beside it."""
    return out.with_name(f"{out.stem}-{env_steps}{out.suffix}")


def train_sac(
    env: str,
    env_steps: int,
    out: Path,
    seed: int = 0,
    robot_config: RobotConfig | None = None,
    params: dict | None = None,
    on_progress: Callable[[int, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Train stable-baselines3 SAC for ``env_steps`` env steps and save the actor to ``out``.

    ``env`` is an lssm env name (``panda-sim``) or id; ``robot_config`` replaces its builtin
    config. The env is wrapped in ``StackedFeatures`` (normalised flat features of all
    streams, goal included, last ``frame_stack`` = 3 stacked; actions in [-1, 1] scaled to
    the limits; the env's reward).

    Hyperparameters (``params`` overrides any; Table A.5): ``batch_size`` 256, ``net_arch``
    [512, 512] for the policy and the two critics, ``gamma`` 0.99, ``ent_coef`` 0.001
    (fixed, not tuned), ``learning_rate`` 3e-4, ``tau`` 5e-3 (target network rate),
    ``learning_starts`` 1000 (replay buffer initial size: the first 1000 steps use uniform
    random actions, no updates), ``buffer_size`` 60,000. Table A.5's "collect 200 env steps
    every 100 iterations" maps to SB3's ``train_freq=(200, "step"), gradient_steps=100``:
    rounds of 200 env steps with the current policy, each followed by 100 gradient updates
    (one update per two env steps). The budget is exact: when ``env_steps`` is not a
    multiple of ``train_freq`` the last round is shorter and followed by proportionally
    fewer updates. Beyond Table A.5 (rl-zoo's reach settings, README "Control"): ``ent_coef``
    ``auto`` learns the entropy coefficient towards ``target_entropy``; ``her`` relabels goals;
    ``safety_stop`` ``truncation`` bootstraps over the env's safety terminations
    (``SafetyStopsAsTruncations``); ``save_every`` also saves the actor every that many env steps (after that round's
    updates) to ``snapshot_path(out, steps)``, e.g. ``policy-20000.ckpt``.

    Seeded by ``seed`` (SB3 seeds python, numpy, torch, the action space and the env's
    first reset). After every collection round that finished episodes and at the end, a
    record in ``metrics.jsonl`` beside ``out`` (``TrainingLog``: ``algo`` sac, ``step`` the
    env steps, ``episodes``, ``return_mean`` of the last 100 episodes, ``return_last``) and
    ``on_progress(step, info)`` with those and ``wall_s``. The actor is saved at the end:
    interrupted, it leaves ``out`` as it was. ``out`` is the checkpoint file (an existing
    directory gets ``policy.ckpt`` inside). Returns a summary:
    ``path``, ``env_steps``, ``episodes``, ``return_mean``, ``wall_time_s``, ``steps_per_s``
    (``learn_sac`` also returns the SB3 model).
    """
    return learn_sac(env, env_steps, out, seed, robot_config, params, on_progress)[1]


def learn_sac(
    env: str,
    env_steps: int,
    out: Path,
    seed: int = 0,
    robot_config: RobotConfig | None = None,
    params: dict | None = None,
    on_progress: Callable[[int, dict[str, Any]], None] | None = None,
):
    """``train_sac`` that also returns the trained SB3 ``SAC`` model (its env closed):
    ``(model, summary)``."""
    require_sb3()
    from stable_baselines3 import SAC

    env_id = resolve_env_id(env)
    env_steps = int(env_steps)
    if env_steps < 1:
        raise UsageError(f"env_steps must be >= 1, got {env_steps}")
    hp = resolve_params(params)
    robot = robot_config if robot_config is not None else default_robot_config(env_id)
    out = Path(out)
    if out.is_dir():
        out = out / "policy.ckpt"
    out.parent.mkdir(parents=True, exist_ok=True)

    venv, her = _training_env(env_id, robot, hp)
    log = TrainingLog(out, 0, {"algo": "sac"})
    try:
        model = SAC(
            "MultiInputPolicy" if hp["her"] else "MlpPolicy",
            venv,
            learning_rate=hp["learning_rate"],
            buffer_size=hp["buffer_size"],
            learning_starts=hp["learning_starts"],
            batch_size=hp["batch_size"],
            tau=hp["tau"],
            gamma=hp["gamma"],
            train_freq=(hp["train_freq"], "step"),
            gradient_steps=hp["gradient_steps"],
            ent_coef=hp["ent_coef"],
            target_entropy=hp["target_entropy"],
            policy_kwargs={"net_arch": list(hp["net_arch"]),
                           "activation_fn": ACTIVATIONS[hp["activation"]]},
            seed=int(seed),
            device="cpu",
            verbose=0,
            **her,
        )
        # a logger of our own: SB3's default makes an empty SB3-<date> folder in the temp dir per learn()
        from stable_baselines3.common.logger import Logger

        model.set_logger(Logger(folder=None, output_formats=[]))
        t0 = time.perf_counter()

        def snapshot(steps: int, returns: list[float]) -> None:
            meta = _policy_meta(model, venv, env_id, robot, hp, seed, steps, returns, time.perf_counter() - t0)
            save_checkpoint(snapshot_path(out, steps), meta, model.policy.actor)

        cb = _make_callback(on_progress, t0, log, snapshot, hp["save_every"])
        rounds, rest = divmod(env_steps, hp["train_freq"])
        if rounds:
            model.learn(total_timesteps=rounds * hp["train_freq"], callback=cb)
        if rest:
            # exact budget: a last, shorter round with proportionally fewer updates
            from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

            model.train_freq = TrainFreq(rest, TrainFrequencyUnit.STEP)
            model.gradient_steps = int(round(hp["gradient_steps"] * rest / hp["train_freq"]))
            model.learn(total_timesteps=rest, callback=cb, reset_num_timesteps=not rounds)
        wall = time.perf_counter() - t0
        cb.report()
        trained = int(model.num_timesteps)
    finally:
        venv.close()
        log.close()

    returns = cb.returns
    meta = _policy_meta(model, venv, env_id, robot, hp, seed, trained, returns, wall)
    actor = model.policy.actor
    save_checkpoint(out, meta, actor)
    return model, {
        "path": str(out),
        "env_steps": trained,
        "episodes": len(returns),
        "return_mean": meta.return_mean_last100,
        "wall_time_s": wall,
        "steps_per_s": trained / wall if wall > 0 else math.inf,
    }


# ---------------------------------------------------------------------------- runtime


def build_policy(meta: SACPolicyMeta):
    """An SB3 ``SACPolicy`` (eval mode, random weights) with the spaces and architecture
    of a ``sac-policy`` checkpoint's meta."""
    require_sb3()
    from stable_baselines3.sac.policies import SACPolicy

    a = meta.actor
    if a.use_sde:
        raise LssmError("sac-policy checkpoints with gSDE are not supported")
    policy = SACPolicy(
        _obs_space(a.obs_dim),
        _act_space(a.act_dim),
        lr_schedule=lambda _: 0.0,
        net_arch=a.net_arch,
        activation_fn=ACTIVATIONS[a.activation],
        log_std_init=a.log_std_init,
        clip_mean=a.clip_mean,
    )
    policy.set_training_mode(False)
    return policy


class SACRuntime:
    """A trained SAC actor as a ``CollectionPolicy``: raw dict observations in, physical
    actions out, with the frame stack of training.

    ``deterministic`` acts with tanh of the Gaussian mean (SB3's deterministic action);
    otherwise actions are sampled from the squashed Gaussian with a torch generator seeded
    from the ``rng`` given to ``reset``.
    """

    name = "sac"

    def __init__(self, policy, meta: SACPolicyMeta, deterministic: bool = True,
                 path: str | None = None):
        self.policy = policy
        self.actor = policy.actor
        self.meta = meta
        self.deterministic = bool(deterministic)
        self.path = path
        self.robot_config = meta.robot
        self.normaliser = Normaliser(self.robot_config)
        self.stack = FrameStack(meta.frame_stack)
        # HER: the actor also sees the achieved and the desired goal, from the observation
        self.goal_streams = meta.observation.get("goal_streams")
        self.achieved_goal = env_class(meta.env_id).achieved_goal if self.goal_streams else None
        self.action_low = np.asarray(meta.action.low, dtype=np.float64)
        self.action_high = np.asarray(meta.action.high, dtype=np.float64)
        self._gen = torch.Generator().manual_seed(0)
        self.last_stacked: np.ndarray | None = None
        self._fresh = False

    @classmethod
    def from_checkpoint(cls, source: str | Path | Checkpoint, deterministic: bool = True) -> "SACRuntime":
        """Rebuild the SB3 actor from the meta of a checkpoint (a file, or one already read)
        and load its weights (no unpickling)."""
        ck = read_checkpoint(source, kind=KIND)
        meta, path = ck.meta, ck.path
        try:
            policy = build_policy(meta)
            policy.actor.load_state_dict(ck.model_state, strict=True)
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise CheckpointError(f"{path}: damaged {KIND} checkpoint ({msg})") from None
        return cls(policy, meta, deterministic=deterministic, path=str(path))

    def params(self) -> dict[str, Any]:
        return {
            "checkpoint": self.path,
            "deterministic": self.deterministic,
            "env_steps": self.meta.env_steps,
        }

    def reset(self, rng: np.random.Generator, observation: Mapping[str, np.ndarray]) -> None:
        self._gen = torch.Generator().manual_seed(int(rng.integers(0, 2**63 - 1)))
        self.last_stacked = self.stack.reset(self._frame(observation))
        self._fresh = True

    def _frame(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        if not self.goal_streams:
            return _features(self.normaliser, observation)
        return self.normaliser.flatten(observation, goal=False).astype(np.float32)

    def _input(self, stacked: np.ndarray, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The actor's input: the stack, with HER after the goals (SB3's key order)."""
        if not self.goal_streams:
            return stacked
        achieved, desired = observed_goal_vectors(self.achieved_goal, self.robot_config, observation)
        return np.concatenate([achieved, desired, stacked]).astype(np.float32)

    def act_normalised(self, stacked: np.ndarray) -> np.ndarray:
        """Action in [-1, 1] for a stacked feature vector (SB3's ``predict`` path when
        deterministic)."""
        if self.deterministic:
            a, _ = self.policy.predict(stacked, deterministic=True)
            return np.asarray(a)
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(stacked, dtype=np.float32)).reshape(1, -1)
            mean, log_std, _ = self.actor.get_action_dist_params(x)
            eps = torch.randn(mean.shape, generator=self._gen, dtype=mean.dtype)
            a = torch.tanh(mean + log_std.exp() * eps)
        return self.policy.unscale_action(a.numpy().reshape(-1))

    def act(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        if self.last_stacked is None:
            raise LssmError("SACRuntime.act called before reset")
        if self._fresh:  # the reset observation is already the newest frame
            self._fresh = False
            stacked = self.last_stacked
        else:
            stacked = self.stack.push(self._frame(observation))
        self.last_stacked = stacked
        return to_physical(self.act_normalised(self._input(stacked, observation)), self.action_low, self.action_high)
