"""Learned policies at run time: load a policy checkpoint and act in an environment.

Every policy kind implements the collector's ``CollectionPolicy`` protocol
(``lssm_cli.control.scripted``): ``name``, ``params()``, ``reset(rng, observation)`` and
``act(observation) -> action`` on raw observations and physical actions, so `lssm collect
--policy policy.ckpt` and `lssm evaluate policy.ckpt --env ...` treat them alike.

Checkpoint kinds (``meta["kind"]``): ``mbac-policy`` (model-based actor-critic, carries its
filter) and ``sac-policy`` (stable-baselines3 SAC actor weights, no pickle).
"""

from __future__ import annotations

from pathlib import Path

from lssm_cli.errors import LssmError, UsageError

POLICY_KINDS = {
    "mbac-policy": "lssm_cli.control.mbac:MBACRuntime",
    "sac-policy": "lssm_cli.control.sac:SACRuntime",
}


def policy_kind(path: str | Path) -> str:
    """The kind of the checkpoint at ``path`` (``model``, ``mbac-policy``, ``sac-policy``)."""
    from lssm_cli.models.checkpoint import read_checkpoint

    return str(read_checkpoint(path).meta.get("kind"))


def load_policy(path: str | Path, deterministic: bool = True):
    """A ``CollectionPolicy`` from a policy checkpoint; ``deterministic`` acts with the
    policy's mean, else samples (exploration while collecting)."""
    import importlib

    kind = policy_kind(path)
    if kind not in POLICY_KINDS:
        raise UsageError(f"{path}: holds a {kind} checkpoint, not a policy")
    module, cls = POLICY_KINDS[kind].split(":")
    try:
        runtime = getattr(importlib.import_module(module), cls)
    except ImportError as e:
        raise LssmError(f"{path}: cannot load a {kind}: {e}") from None
    return runtime.from_checkpoint(path, deterministic=deterministic)
