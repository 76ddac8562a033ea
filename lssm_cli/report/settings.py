"""The settings of ``lssm report``: the budgets of the evaluations a report runs, kept small
so that a report takes seconds. Torch-free, so the CLI takes its options from these fields;
as a config tree (``--set``, ``--print-config``): ``report.<setting>``."""

from __future__ import annotations

from typing import Annotated, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field

from lssm_cli.data.store import SEED_MAX


class ReportParams(BaseModel):
    """What a report evaluates and draws (``lssm evaluate`` runs the same protocols, with
    larger defaults)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    evaluate: bool = Field(True, description="Run evaluations: models on data (open-loop prediction), policies in their env; false: only what the files hold.")
    episodes: int = Field(5, ge=1, le=10_000, description="Policy evaluation episodes on fixed seeds (fly-to-marker always flies its nine pairs).")
    horizons: list[Annotated[int, Field(ge=1)]] = Field([1, 5, 10], min_length=1, description="Model: prediction horizons (steps) of the k-step error.")
    filter_steps: int = Field(10, ge=1, description="Model: observations filtered before predicting open loop.")
    samples: int = Field(5, ge=1, le=10_000, description="Model: sampled rollouts per evaluation window.")
    max_windows: int = Field(64, ge=0, description="Model: evaluation windows at most (0: all).")
    seed: int = Field(0, ge=0, le=SEED_MAX, description="Seed of the evaluations (rollout samples, episode seeds).")
    predictions: int = Field(2, ge=0, le=20, description="Model: prediction plots (thesis figures 2.9/3.8), one per evaluation window drawn.")
    trajectories: int = Field(3, ge=0, le=20, description="Episodes drawn per dataset stream, and policy trajectories against their goals.")
    probes: Optional[list[str]] = Field(None, description="Model: latent probes (lssm evaluate --probe) of these keys of the episodes' infos; none: every per-step scalar info the data records (time aside), at most 6; []: none.")
    figures: Literal["svg", "png"] = Field("svg", description="How figures are embedded: inline SVG, or base64 PNG (smaller for dense plots).")


def report_tree() -> dict:
    """The config tree of ``lssm report``: one section, ``report``."""
    return {"report": ReportParams}
