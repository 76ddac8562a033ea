"""Latent state-space models: the SLDS-DVBF (chapter 2) and the DVBF-Fusion, RSSM and LSTM baselines,
sharing one interface (``base.LatentModel``), data pipeline, trainer and evaluator."""

from __future__ import annotations

import importlib

from lssm_cli.errors import UsageError

MODELS = {
    "slds-dvbf": "lssm_cli.models.slds:SLDSDVBF",
    "dvbf-fusion": "lssm_cli.models.slds:DVBFFusion",
    "rssm": "lssm_cli.models.rssm:RSSM",
    "lstm": "lssm_cli.models.lstm:LSTMModel",
}
"""Model kinds selectable with ``--model``."""


def model_class(name: str):
    """The ``LatentModel`` subclass registered as ``name``."""
    if name not in MODELS:
        raise UsageError(f"unknown model {name!r}; known: {', '.join(MODELS)}")
    module, cls = MODELS[name].split(":")
    return getattr(importlib.import_module(module), cls)
