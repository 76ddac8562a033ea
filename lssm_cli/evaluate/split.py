"""Which recorded episodes a model is evaluated on: by default the ones it never trained on.

A model checkpoint records its train/validation split (``sequences.split_record``: per file
its resolved path, fingerprint, episode count and the episode numbers on each side). When
the data include a file the model trained on (same path, or a copy: same fingerprint),
``val`` takes that file's validation episodes and any it gained since, ``train`` its
training episodes; a file the model never read counts as held out whole. ``all`` takes
every episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lssm_cli.data.sequences import Sequences, Source
from lssm_cli.errors import UsageError
from lssm_cli.models.checkpoint import ModelMeta
from lssm_cli.outputs import same_file

SPLITS = ("val", "train", "all")


@dataclass
class EvaluationSplit:
    """The episodes chosen (``data``), the split's name, counts, and warnings to show."""

    data: Sequences
    name: str
    episodes: int
    total_episodes: int
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "episodes": self.episodes, "total_episodes": self.total_episodes}

    def describe(self) -> str:
        what = {"val": "held-out (validation) episodes", "train": "training episodes", "all": "all episodes"}[self.name]
        return f"evaluating on {what}: {self.episodes} of {self.total_episodes}"


def _recorded(src: Source, files: list[dict[str, Any]]) -> dict[str, Any] | None:
    for f in files:
        if f.get("fingerprint") == src.fingerprint or same_file(src.path, f["path"]):
            return f
    return None


def evaluation_split(data: Sequences, meta: ModelMeta, split: str | None = None) -> EvaluationSplit:
    """The episodes of ``data`` (``Sequences.from_datasets``) to evaluate the model of
    checkpoint metadata ``meta`` on. ``split`` None: ``val`` when ``data`` holds episodes the
    model trained on and others, else ``all`` (with a warning when it trained on them all,
    or when the checkpoint predates split records and ``data`` is its training data)."""
    if split is not None and split not in SPLITS:
        raise UsageError(f"split must be val, train or all, got {split!r}")
    total = len(data)
    files = (meta.split or {}).get("files")
    if files is None:  # a checkpoint from before split records
        trained = [s.path for s in data.sources or [] if any(same_file(s.path, p) for p in meta.datasets)]
        if split in ("val", "train"):
            raise UsageError(f"split {split!r}: the checkpoint records no train/validation split (it predates them); use split 'all'")
        warnings = [f"the checkpoint records no train/validation split (it predates them), so the episodes of {', '.join(trained)} "
                    "include the ones it trained on"] if trained else []
        return EvaluationSplit(data, "all", total, total, warnings)
    keep: dict[str, list[int]] = {"val": [], "train": []}
    first = 0
    for src in data.sources or []:
        rec = _recorded(src, files)
        if rec is None:  # never read by the model: held out whole
            keep["val"] += range(first, first + src.episodes)
        else:
            keep["train"] += [first + i for i in rec["train"] if i < src.episodes]
            added = range(rec["episodes"], src.episodes)  # gained since the fit
            keep["val"] += [first + i for i in [*rec["val"], *added] if i < src.episodes]
        first += src.episodes
    warnings = []
    if split is None:
        split = "val" if keep["val"] and keep["train"] else "all"
        if not keep["val"]:
            warnings.append("the model trained on every episode of the data (none held out); evaluating on all of them")
    if split == "all":
        return EvaluationSplit(data, "all", total, total, warnings)
    chosen = sorted(set(keep[split]))
    if not chosen:
        raise UsageError(f"split {split!r}: the data hold no {'held-out' if split == 'val' else 'training'} episodes of this model; "
                         "use split 'all'")
    return EvaluationSplit(data.subset(chosen), split, len(chosen), total, warnings)
