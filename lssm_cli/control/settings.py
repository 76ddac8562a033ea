"""The settings of the controllers ``lssm fit-policy`` trains: MBAC (thesis chapter 3,
Table A.4) and the SAC baseline (Table A.5).

Torch-free, so the CLI takes its options' defaults and help from these fields. As config
trees (``--set``, ``--print-config``): ``preset`` and ``mbac.<param>``; ``sac.<param>``.
MBAC settings resolve as field defaults, the size preset, the preset the data's env
chooses (``lssm_cli.config.presets.ENV_PRESETS``: the drone's), overrides.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from lssm_cli.config.loader import format_validation_error
from lssm_cli.config.presets import MBAC_PRESETS, env_preset, env_preset_values
from lssm_cli.config.tree import Tree
from lssm_cli.errors import ConfigError, UsageError


class MBACParams(BaseModel):
    """Hyperparameters of the actor-critic (Table A.4, Panda column by default)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    hidden: int = Field(256, ge=1, description="Width of the policy and value networks.")
    layers: int = Field(2, ge=1, description="Hidden layers of the policy and value networks (tanh).")
    batch_size: int = Field(256, ge=1, description="Imagined rollouts per update.")
    horizon: int = Field(10, ge=1, description="Imagined rollout horizon H (policy and value).")
    gamma: float = Field(0.99, gt=0, le=1, description="Discount factor.")
    policy_lr: float = Field(1e-4, gt=0, description="Adam learning rate of the policy.")
    value_lr: float = Field(3e-4, gt=0, description="Adam learning rate of the value function.")
    target_rate: float = Field(5e-3, gt=0, le=1, description="Target network rate alpha in eq. 3.10.")
    value_horizon: int = Field(0, ge=0, description="Imagined steps the value is trained on (eq. 3.9's targets): the policy's rollout continued past its horizon H with the same policy, the extra steps outside the policy's objective; 0: H. The value is then also trained on the states where the objective bootstraps it (step H and beyond), which with value_horizon = H it only extrapolates to.")
    critic: Literal["value", "mc"] = Field("value", description="value: eq. 3.13 with V; mc: Monte Carlo sum over the horizon.")
    prev_actions: int = Field(0, ge=0, description="Previous actions the policy and value also see (eq. 3.14); 0: pi(u | z, goal).")
    action_range: Literal["full", "data"] = Field("full", description="Range of the policy's commands: full: [-1, 1]; data: per command the 0.5-99.5 percent range of the data's actions (sub-commands pooled with ramp), so the policy cannot pick actions where the model never saw any.")
    ramp: int = Field(0, ge=0, description="Actions made of this many sub-commands (the drone: 8 of 9 ms per 72 ms step, figure 3.4): the policy emits one command and the action ramps linearly from the last sub-command of the previous action to it, as the exploration data do; 0: the policy emits the whole action.")
    reward: Literal["head", "decoded"] = Field("head", description="What scores imagined steps: head: the model's reward head (eq. 3.6); decoded: the env's own reward (eq. 3.16 for panda-sim, its feature_reward) of the decoded next state, clipped to the normalised range, and the actions: the goal-distance terms the head learns poorly when action penalties dominate the data's rewards.")
    action_weight: float = Field(1.0, ge=0, description="reward=decoded: weight of the reward's action terms (eq. 3.16: 0.25 |u|^2 + |u - u_prev|^2) in the policy's training objective only; the reported reward keeps them whole. Below 1 the goal's pull outweighs the penalties of moving.")
    state_cost: Literal["squared", "root"] = Field("squared", description="reward=decoded: the state's part of the policy's objective: squared: the reward's own (eq. 3.16: squared pose errors, whose pull vanishes near the goal); root: the square root of that cost, sqrt(c + eps^2) - eps, which pulls with a constant force down to eps (a pose-error norm). The reported reward keeps its form.")
    root_eps: float = Field(0.01, gt=0, description="state_cost=root: below this error (normalised units) the objective turns quadratic again.")
    clip_reward: bool = Field(True, description="Clip imagined rewards to the range seen in the data, so the policy gains nothing where the reward head extrapolates (reward=head only).")
    clip_value: bool = Field(True, description="Clip bootstrapped values to the discounted sums of that range.")
    hindsight_goals: float = Field(0.0, ge=0, le=1, description="Share of imagined rollouts whose goal is one the recorded robot reached within hindsight_steps after the rollout's start state (the env's achieved_goal) instead of the recorded goal: goals at every reachable distance, holding position included.")
    hindsight_steps: int = Field(40, ge=0, description="How far after the start state (env steps) a hindsight goal may lie.")
    init_std: float = Field(0.5, gt=0, description="Initial policy standard deviation (before tanh).")
    min_std: float = Field(0.01, gt=0, description="Smallest policy standard deviation.")
    log_every: int = Field(50, ge=1, description="Steps between metrics lines.")
    checkpoint_every: int = Field(200, ge=1, description="Steps between checkpoints.")
    threads: int = Field(0, ge=0, description="torch CPU threads (0: torch's default).")

    @model_validator(mode="after")
    def _value_horizon(self) -> "MBACParams":
        if 0 < self.value_horizon < self.horizon:
            raise ValueError(f"value_horizon ({self.value_horizon}) must be 0 or at least horizon ({self.horizon})")
        if self.value_horizon and self.critic == "mc":
            raise ValueError("value_horizon trains the value function, which critic=mc does not have")
        return self


class MBACFit(BaseModel):
    """The presets an MBAC fit starts from (the settings tree's root)."""

    model_config = ConfigDict(extra="forbid")

    preset: str = Field("small", description="MBAC sizes: small (CPU demo) or thesis (Table A.4, Panda).")


def resolve_params(preset: str, overrides: dict[str, Any], source: str = "policy config", env_id: str | None = None) -> MBACParams:
    """The preset's parameters, then those the preset of the data's env (``env_id``) sets,
    then ``overrides``, validated; errors start with ``source`` (what the overrides came from)."""
    if preset not in MBAC_PRESETS:
        raise UsageError(f"unknown preset {preset!r}; known: {', '.join(MBAC_PRESETS)}")
    try:
        return MBACParams(**{**MBAC_PRESETS[preset], **env_preset_values(env_id, "mbac"), **overrides})
    except ValidationError as e:
        raise ConfigError(f"{source}: {format_validation_error(e)}") from None


def mbac_tree() -> Tree:
    """The settings tree of an MBAC fit (``--set`` paths): preset, mbac."""
    return {"preset": MBACFit.model_fields["preset"], "mbac": MBACParams}


def mbac_settings(preset: str | None, params: MBACParams, env_id: str | None) -> dict[str, Any]:
    """An MBAC fit's resolved settings as ``--set`` names them, with the preset its env chose
    (``preset`` None: not known, as for a checkpoint's)."""
    return {"preset": preset, "env_preset": env_preset(env_id), "mbac": params.model_dump()}


class SACParams(BaseModel):
    """Hyperparameters of the stable-baselines3 SAC baseline (Table A.5, Panda).

    Table A.5's "collect 200 env steps every 100 iterations" is ``train_freq`` 200 and
    ``gradient_steps`` 100; ``activation`` is SB3's default (the thesis states none)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    batch_size: int = Field(256, ge=1, description="Transitions per gradient step.")
    net_arch: list[Annotated[int, Field(ge=1)]] = Field([512, 512], description="Hidden layer widths of the policy and of both critics, e.g. [512, 512].")
    gamma: float = Field(0.99, ge=0, le=1, description="Discount factor.")
    ent_coef: float | str = Field(0.001, description="Entropy coefficient: a number (fixed, Table A.5's 0.001), or auto (learned towards target_entropy, SB3's and rl-zoo's default; auto_0.1 starts it at 0.1).")
    target_entropy: float | Literal["auto"] = Field("auto", description="With ent_coef=auto: the policy entropy the coefficient is tuned towards; auto is -(action dimension), SB3's default; larger (e.g. -3.5 or 0) keeps more exploration.")
    learning_rate: float = Field(3e-4, gt=0, description="Adam learning rate.")
    tau: float = Field(5e-3, gt=0, le=1, description="Target network rate.")
    learning_starts: int = Field(1000, ge=0, description="Env steps of uniform random actions before the first update (the replay buffer's initial size).")
    buffer_size: int = Field(60_000, ge=1, description="Replay buffer capacity (env steps).")
    train_freq: int = Field(200, ge=1, description="Env steps per collection round with the current policy.")
    gradient_steps: int = Field(100, ge=0, description="Gradient updates after each collection round.")
    frame_stack: int = Field(3, ge=1, description="Observations stacked into the policy's input, oldest first (velocities are not observed; 3.6.2).")
    activation: Literal["relu", "tanh", "elu"] = Field("relu", description="Activation of the policy and critics: relu, tanh or elu.")
    safety_stop: Literal["terminal", "truncation"] = Field("terminal", description="What SAC's targets make of the env's safety terminations: terminal (the env's: no value after them, and with every reward below zero an early stop pays) or truncation (bootstrapped like the time limit, so crashing into the safety margin gains nothing). Evaluation is unchanged.")
    save_every: int = Field(0, ge=0, description="Also save the actor every this many env steps (a multiple of train_freq), beside the checkpoint: policy-20000.ckpt; 0: only at the end.")
    her: bool = Field(False, description="Hindsight relabelling (not in the thesis): train on the env's goal view (envs.goal.GoalObservation) with SB3's HerReplayBuffer.")
    her_goals: int = Field(4, ge=1, description="With her: relabelled goals per real one.")
    her_strategy: Literal["future", "final", "episode"] = Field("future", description="With her: how relabelled goals are chosen (future, final or episode).")

    @field_validator("net_arch", mode="before")
    @classmethod
    def _one_layer(cls, v: Any) -> Any:
        return [v] if isinstance(v, (int, float)) else v

    @model_validator(mode="after")
    def _snapshots_at_round_ends(self) -> "SACParams":
        if self.save_every % self.train_freq:
            raise ValueError(f"save_every ({self.save_every}) must be a multiple of train_freq ({self.train_freq}): "
                             "the actor changes only after each round")
        return self

    @field_validator("ent_coef")
    @classmethod
    def _ent_coef(cls, v: float | str) -> float | str:
        text = v if isinstance(v, str) else None
        try:
            if text == "auto":
                return v
            number = float(text[len("auto_"):] if text and text.startswith("auto_") else v)
        except ValueError:
            number = math.nan
        if not number >= 0 or (text is not None and text.startswith("auto_") and number == 0):
            raise ValueError(f"must be a number >= 0, auto or auto_<initial value > 0>, got {v!r}")
        return v if text is not None and text.startswith("auto_") else number

    @field_validator("activation", mode="before")
    @classmethod
    def _lower(cls, v: Any) -> Any:
        return v.lower() if isinstance(v, str) else v


def resolve_sac(params: dict[str, Any] | None) -> SACParams:
    """Table A.5 (``SACParams``' defaults) updated by ``params``, validated; unknown names
    and bad values are usage errors."""
    params = dict(params or {})
    unknown = sorted(set(params) - set(SACParams.model_fields))
    if unknown:
        raise UsageError(f"sac has no parameter {unknown[0]!r} (parameters: {', '.join(SACParams.model_fields)})")
    try:
        return SACParams(**params)
    except ValidationError as e:
        raise UsageError(f"sac: {format_validation_error(e)}") from None


def sac_tree() -> Tree:
    """The settings tree of a SAC fit (``--set`` paths): sac."""
    return {"sac": SACParams}


def section_legacy(section: str):
    """The old ``--set`` spelling of ``section``'s settings without the section
    (``horizon=5`` for ``mbac.horizon=5``)."""

    def legacy(key: str, value: Any) -> list[tuple[str, Any]] | None:
        return [(f"{section}.{key}", value)] if "." not in key else None

    return legacy
