"""``lssm report``'s work: the sections of its inputs, their comparisons, the versions of
everything, rendered by a jinja2 template (``templates/report.html.j2``, package data)
into one self-contained HTML file, written atomically."""

from __future__ import annotations

import datetime as _dt
import platform
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from lssm_cli._version import __version__
from lssm_cli.errors import MissingExtraError, UsageError
from lssm_cli.outputs import write_atomic
from lssm_cli.report.compare import comparisons
from lssm_cli.report.sections import Progress, Section, Table, kind_of, public, section
from lssm_cli.report.settings import ReportParams

PACKAGES = ("numpy", "torch", "h5py", "pydantic", "gymnasium", "pybullet", "matplotlib", "jinja2", "stable-baselines3")
"""Libraries whose versions a report lists (those installed)."""


@dataclass
class Report:
    """A report: one section per input (``inputs``), the ``comparisons`` of inputs of one
    kind, the versions of everything and the settings it was made with."""

    inputs: list[Section]
    comparisons: list[Section]
    settings: dict[str, Any]
    versions: Table
    created_at: str
    title: str = "lssm report"
    notes: list[str] = field(default_factory=list)

    def sections(self):
        """Every section, comparisons first, subsections after their parent."""
        for s in [*self.comparisons, *self.inputs]:
            yield from s.walk()

    def summary(self) -> dict[str, Any]:
        """What went in and what came out, plain JSON types (``--json``)."""
        return {
            "created_at": self.created_at,
            "inputs": [public(s.summary) for s in self.inputs],
            "comparisons": [c.summary for c in self.comparisons],
            "figures": sum(len(s.figures) for s in self.sections()),
            "tables": sum(len(s.tables) for s in self.sections()),
            "notes": [f"{s.title}: {n}" for s in self.sections() for n in s.notes],
            "settings": self.settings,
            "versions": dict(self.versions.rows),
        }


def versions() -> Table:
    """lssm, Python and the installed libraries of ``PACKAGES``."""
    rows = [["lssm", __version__], ["python", platform.python_version()]]
    for name in PACKAGES:
        try:
            rows.append([name, metadata.version(name)])
        except metadata.PackageNotFoundError:
            continue
    return Table("versions (of this report; each input lists its own)", ["package", "version"], rows)


def build_report(paths: Sequence[str | Path], params: ReportParams | None = None, data: Sequence[str | Path] = (),
                 on_progress: Progress | None = None) -> Report:
    """The report of ``paths`` (datasets, checkpoints, exploration runs, train run folders):
    a section each and a comparison per kind given twice or more. Models are evaluated on
    ``data``, else on the datasets among ``paths``, else on those they were trained on."""
    if not paths:
        raise UsageError("a report needs at least one input")
    _require_extras()
    params = params or ReportParams()
    kinds = [kind_of(p) for p in paths]
    datasets = list(data) or [p for p, (k, _) in zip(paths, kinds) if k == "dataset"]
    inputs = [section(p, params, datasets, on_progress, known) for p, known in zip(paths, kinds)]
    return Report(inputs, comparisons(inputs, params), {"report": params.model_dump()}, versions(),
                  _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))


def _require_extras() -> None:
    """jinja2 and matplotlib (the ``report`` extra), one line when either is missing."""
    for module in ("jinja2", "matplotlib"):
        try:
            __import__(module)
        except ImportError:
            raise MissingExtraError("lssm report", "report", f"{module} is not installed") from None


def render(report: Report) -> str:
    """The HTML page of ``report``."""
    import jinja2

    env = jinja2.Environment(loader=jinja2.PackageLoader("lssm_cli.report", "templates"), autoescape=True,
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters["anchor"] = _anchor
    from markupsafe import Markup

    return env.get_template("report.html.j2").render(report=report, markup=Markup)


def _anchor(title: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in title.lower()).strip("-")


def write_report(report: Report, out: str | Path) -> Path:
    """Render ``report`` into ``out`` atomically; returns the path."""
    write_atomic(out, render(report))
    return Path(out)
