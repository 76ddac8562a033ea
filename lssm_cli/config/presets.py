"""Named presets: every section's preset values in one registry.

A setting is defined once, as a field of its section's pydantic model (its default and
description); a preset holds only the values that differ from those defaults. Settings
resolve in this order: field defaults, the size preset (``small`` or ``thesis``), the
preset an env chooses by its id (``ENV_PRESETS``), a config file, ``--set``.
"""

from __future__ import annotations

from typing import Any

MODEL_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "slds-dvbf": {
        "small": dict(z_dim=8, s_dim=4, num_systems=4, hidden=32, blocks=1, lstm_hidden=32,
                      temp_init=2.0, temp_anneal_steps=20, kl_samples=4),
        "thesis": dict(z_dim=64, s_dim=64, num_systems=64, hidden=256, blocks=2, lstm_hidden=256),
    },
    "dvbf-fusion": {  # the SLDS-DVBF's sizes, one base system, a vestigial s (it enters nothing)
        "small": dict(z_dim=8, s_dim=1, hidden=32, blocks=1, lstm_hidden=4),
        "thesis": dict(z_dim=64, s_dim=1, hidden=256, blocks=2, lstm_hidden=4),
    },
    "rssm": {
        "small": dict(z_dim=8, h_dim=32, hidden=32, blocks=1),
        "thesis": dict(z_dim=64, h_dim=256, hidden=256, blocks=2),
    },
    "lstm": {
        "small": dict(h_dim=32, hidden=32, blocks=1, open_loop=5),
        "thesis": dict(h_dim=256, hidden=256, blocks=2, open_loop=10),
    },
}
"""Model hyperparameters per model kind and size: ``small`` (tests, the CPU demo) and
``thesis`` (Table A.4, Panda column)."""

TRAIN_PRESETS: dict[str, dict[str, Any]] = {
    "small": dict(batch_size=16, min_window=16, max_window=24, lr=1e-3, lr_decay_steps=500, log_every=25,
                  checkpoint_every=100, val_windows=32, threads=1),
    "thesis": dict(batch_size=256, min_window=40, max_window=80, lr=3e-4),
}
"""Model training settings per size (the model's preset names them)."""

MBAC_PRESETS: dict[str, dict[str, Any]] = {
    "small": dict(hidden=64, batch_size=64, horizon=5, gamma=0.95, policy_lr=1e-3, value_lr=1e-3, target_rate=0.01,
                  log_every=25, checkpoint_every=100, threads=1),
    "thesis": dict(),
}
"""Actor-critic settings per size (the field defaults are Table A.4's Panda column)."""

TIME_VARYING_SIZES: dict[str, tuple[int, int]] = {"pendulum-tv": (16, 32), "reacher-tv": (16, 32), "cheetah-tv": (32, 64)}
"""Table A.3: the SLDS-DVBF's dimensions of z and s on the time-varying suite tasks."""

for _env, (_z, _s) in TIME_VARYING_SIZES.items():
    # Table A.3 (z, s, beta 0.1, batch 256) with the networks of A.1.2 (256-wide residual MLPs,
    # an LSTM of 256) and its sigmoid mixing for time-varying dynamics (A.1.3); the number of
    # base systems A.3 does not give (the thesis preset's 64). Baselines: their thesis sizes,
    # the same z. Adam from 5e-4 (A.1.2), decayed 0.97 every 2000 steps.
    MODEL_PRESETS["slds-dvbf"][_env] = {**MODEL_PRESETS["slds-dvbf"]["thesis"], "z_dim": _z, "s_dim": _s,
                                        "mixing": "sigmoid", "beta": 0.1}
    MODEL_PRESETS["dvbf-fusion"][_env] = {**MODEL_PRESETS["dvbf-fusion"]["thesis"], "z_dim": _z}
    MODEL_PRESETS["rssm"][_env] = {**MODEL_PRESETS["rssm"]["thesis"], "z_dim": _z}
    MODEL_PRESETS["lstm"][_env] = dict(MODEL_PRESETS["lstm"]["thesis"])
    TRAIN_PRESETS[_env] = {**TRAIN_PRESETS["thesis"], "batch_size": 256, "lr": 5e-4, "lr_decay_rate": 0.97,
                           "lr_decay_steps": 2000}

# Table A.2's maze column (z 32, s 16, beta 0.1, batch 256; the Concrete temperatures 0.75 and 2
# annealed 0.97 every 100 steps are the field defaults) with A.1.2's networks, its backward
# LSTM for q_meas(s) and an initial network on the first 3 observations, A.1.3's sigmoid mixing
# (used for the maze); the base systems, which A.2 does not give, as the time-varying presets.
# Windows are whole episodes (A.2: 20 steps).
MODEL_PRESETS["slds-dvbf"]["maze-3ball"] = {**MODEL_PRESETS["slds-dvbf"]["pendulum-tv"], "z_dim": 32, "s_dim": 16,
                                            "s_meas": "backward", "init_steps": 3}
MODEL_PRESETS["dvbf-fusion"]["maze-3ball"] = {**MODEL_PRESETS["dvbf-fusion"]["thesis"], "z_dim": 32}
MODEL_PRESETS["rssm"]["maze-3ball"] = {**MODEL_PRESETS["rssm"]["thesis"], "z_dim": 32}
MODEL_PRESETS["lstm"]["maze-3ball"] = dict(MODEL_PRESETS["lstm"]["thesis"])
TRAIN_PRESETS["maze-3ball"] = {**TRAIN_PRESETS["pendulum-tv"], "min_window": 20, "max_window": 20}

ENV_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "drone": {
        "mbac": dict(prev_actions=2, ramp=8, action_range="data", hindsight_goals=0.5, batch_size=128, horizon=10),
    },
    "panda": {
        "mbac": dict(reward="decoded", horizon=10, gamma=0.99, action_weight=0.25, hindsight_goals=0.5, hidden=256),
    },
}
"""Tuning for the data of one robot, per section, applied over the size preset.

``drone``: the policy also sees the last two actions, pi(u_{t+1} | z_t, u_t, u_{t-1})
(eq. 3.14): the 72 ms step leaves the policy one step to act (thesis 3.4.2). It emits one
command per step, which the action ramps to over its 8 sub-commands (``ramp``): the PID's
flights vary by 0.015 within a step and 0.3 between steps, and a policy free to set all 8
sub-commands switched them by 0.5-0.9 within every step, where the model has no data. Its
commands stay within the range of the data's (``action_range``): with the full range the
policy chose throttles of -0.95 and 1 that the PID's flights never show (-0.27 to 0.38 for
99% of them). Half the imagined rollouts aim for a pose the recording reached soon after
their start (``hindsight_goals``), so the policy learns to hold a position. Batch 128 as
Table A.4's drone column, but a horizon of 10 instead of its 5: on the same model and data
horizon 5 succeeded in 2 of 9 fly-to-marker flights, 10 in 8 of 9. Imagined steps keep the
reward head: eq. 3.15 of the decoded state (``reward=decoded``, which LiDARVel cannot give)
did as well and no better on MocapVel (4 of 9 flights at 8000 policy steps, final error
24.6 cm against the head's 26.2 cm; with ``state_cost=root`` 4 of 9 at 5000 steps, 20.9 cm;
README, Environments).

``panda``: imagined steps scored by eq. 3.16 of the decoded next state (``reward``): on the
quick start's random data the reward head's goal-distance part correlated 0.38 with the true
one (its action terms are 98% of the variance), so the policy had no pull to the goal;
Table A.4's horizon 10 and discount 0.99; the action terms of the reward weighted 0.25 in
the policy's objective (``action_weight``): over a 50-step episode eq. 3.16's action
penalties cost about what reaching gains (a controller that reaches 5.7 cm scores -15.9, a
policy that stops 34 cm away -15.7), and with 0.25 the policy ends closer and earns more of
the reported reward (README, "Where the error comes from"). Half the imagined rollouts aim
for a pose the recording reached up to 40 steps after their start (``hindsight_goals``): the
recorded data hold one goal per episode (about 1,200 at 60,000 env steps), the reached poses
one per step; continuing the 60,000-step loop's policy for 1,000 steps on its own model and
data took it from 17.2 to 14.5 cm (median over 50 evaluation episodes; 15.4 cm after 2,000
steps without hindsight goals) at the same return (README, "Where the error comes from at
the thesis's budget"). Policy and value networks 256 wide (``hidden``, the thesis preset's)
over the small preset's 64: on that run's model and data, 10,000 policy steps from scratch
ended 13.8 cm from the goal against 22.4 cm (median of 50 episodes; the loop's own policy,
30,400 steps of width 64: 14.8 cm); ``lssm train --env-steps 60000``, 3 seeds: 9.7 ± 0.8 cm
against 12.6 ± 2.2 (README, Benchmarks)."""

ENV_PRESET_OF: dict[str, str] = {
    "lssm/DroneSim-v0": "drone",
    "lssm/PandaReach-v0": "panda",
}
"""The preset of ``ENV_PRESETS`` that data recorded on an env id chooses."""


def env_preset(env_id: str | None) -> str | None:
    """The name of the preset the data of ``env_id`` choose (None: none, e.g. real-robot logs)."""
    return ENV_PRESET_OF.get(env_id or "")


def env_preset_values(env_id: str | None, section: str) -> dict[str, Any]:
    """The values the preset of ``env_id`` sets in ``section`` ({} without one)."""
    name = env_preset(env_id)
    return dict(ENV_PRESETS[name].get(section, {})) if name else {}
