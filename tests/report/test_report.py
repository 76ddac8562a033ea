"""``lssm report``: every input kind renders to one self-contained HTML page holding the
figures and tables it should; comparisons name the better checkpoint; the command reads
only and writes only --out."""

import json
import os
import shutil
import subprocess
from html.parser import HTMLParser

import numpy as np
import pytest
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.errors import MissingExtraError, UsageError
from lssm_cli.report.build import build_report, render, write_report
from lssm_cli.report.settings import ReportParams
from tests.conftest import EXAMPLES, synthetic_episode

pytest.importorskip("matplotlib")
pytest.importorskip("jinja2")

runner = CliRunner()
FAST = ReportParams(episodes=2, horizons=[1, 3], filter_steps=5, samples=2, max_windows=16, predictions=1, trajectories=2)



class Page(HTMLParser):
    """What a rendered report holds: its figures (and whether each embeds an SVG or a PNG
    data URL), tables with their captions, section headings, marked rows, outside references."""

    def __init__(self, html: str):
        super().__init__()
        self.figures, self.tables, self.headings, self.marked, self.outside, self.tags = [], [], [], [], [], []
        self._open: list[str] = []
        self._text: list[str] | None = None
        self._row: list[str] | None = None
        self.feed(html)
        self.close()

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append(tag)
        if tag not in ("meta", "img", "br", "path", "use", "rect", "circle", "line", "stop", "polyline", "polygon", "ellipse", "image"):
            self._open.append(tag)
        if tag == "figure":
            self.figures.append(set())
        if self.figures and "figure" in self._open and tag in ("svg", "img"):
            self.figures[-1].add("svg" if tag == "svg" else "png" if a.get("src", "").startswith("data:image/png;base64,") else "other")
        if tag == "table":
            self.tables.append("")
        if tag in ("h2", "h3", "h4", "caption"):
            self._text = []
        if tag == "tr" and "marked" in (a.get("class") or ""):
            self._row = []
        for key in ("src", "href", "xlink:href"):
            v = a.get(key, "")
            if v and not v.startswith(("#", "data:")):
                self.outside.append(v)

    def handle_endtag(self, tag):
        if tag in self._open:
            while self._open and self._open.pop() != tag:
                pass
        if tag in ("h2", "h3", "h4") and self._text is not None:
            self.headings.append("".join(self._text).strip())
            self._text = None
        if tag == "caption" and self._text is not None:
            self.tables[-1] = "".join(self._text).strip()
            self._text = None
        if tag == "tr" and self._row is not None:
            self.marked.append(" ".join(self._row))
            self._row = None

    def handle_data(self, data):
        if self._text is not None:
            self._text.append(data)
        if self._row is not None:
            self._row.append(data.strip())


def page(html: str) -> Page:
    p = Page(html)
    assert "script" not in p.tags and "link" not in p.tags and p.outside == [], "a report loads nothing from outside"
    assert all(kinds in ({"svg"}, {"png"}) for kinds in p.figures), p.figures
    return p


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A panda-sim dataset, a model fitted 2 and 150 steps on it (the latter clearly
    better), an MBAC policy on the first, a lava exploration run."""
    import torch

    from lssm_cli.config import builtin_robot_config
    from lssm_cli.control.mbac import fit_policy
    from lssm_cli.data import DatasetWriter
    from lssm_cli.models.train import FitConfig, fit

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("inputs")
    robot = builtin_robot_config("panda-sim")
    rng = np.random.default_rng(0)
    with DatasetWriter(root / "d.h5", robot_config=robot, env_id="lssm/PandaReach-v0", policy="random", seed=3) as w:
        for _ in range(4):
            w.add(synthetic_episode(robot, 20, rng))
    fit([root / "d.h5"], root / "short.ckpt", FitConfig(), steps=2)
    fit([root / "d.h5"], root / "long.ckpt", FitConfig(), steps=150)
    fit_policy(root / "short.ckpt", [root / "d.h5"], root / "p.ckpt", steps=2)
    r = runner.invoke(app, ["explore", "--env", str(EXAMPLES / "grids" / "lava.txt"), "--criterion", "novelty", "--steps", "40",
                            "--seed", "0", "--out", str(root / "ex.h5"), "-q"])
    assert r.exit_code == 0, r.output
    return root


def test_a_dataset_report_holds_its_streams_ranges_and_collection_runs(files):
    rep = build_report([files / "d.h5"], FAST)
    p = page(render(rep))
    assert p.headings[0] == "dataset d.h5"
    assert [f.title for f in rep.inputs[0].figures] == ["the first 2 episodes"] and len(p.figures) == 1  # a row per stream and the actions
    assert p.tables[:4] == ["collection runs", "sensor streams", "features against their configured normalisation ranges", "actions"]
    assert len(p.tables) == 4 + 2  # and the versions and this report's settings
    s = rep.summary()
    assert s["inputs"] == [{"kind": "dataset", "path": str(files / "d.h5"), "episodes": 4, "steps": 80, "return_mean": pytest.approx(s["inputs"][0]["return_mean"]),
                            "env": "lssm/PandaReach-v0", "robot": "panda-sim", "collections": 1, "lssm_version": s["versions"]["lssm"]}]
    # the synthetic values (standard normal) exceed some configured ranges: those rows are marked
    assert p.marked and all(row.split()[0] in {"joint_angles", "ee_position", "ee_orientation", "goal_position", "goal_orientation"} for row in p.marked)
    assert "seed" in render(rep) and ">3<" in render(rep)  # the collection run's seed


def test_a_model_report_holds_curves_kstep_errors_calibration_and_predictions(files):
    rep = build_report([files / "long.ckpt"], FAST, data=[files / "d.h5"])
    p = page(render(rep))
    assert p.headings == ["model long.ckpt", "versions and settings"]
    titles = [f.title for f in rep.inputs[0].figures]
    assert titles == ["training curves", "k-step prediction error", "calibration", "prediction, episode 0"]  # the first of the split
    assert len(p.figures) == 4
    assert p.tables[:3] == ["validation loss at the checkpoint", "open-loop prediction error (normalised observations)", "RMSE per stream: model / static"]
    # the latent probes of every per-step scalar the episodes' infos record (synthetic: random)
    assert p.tables[3] == "latent probes (held-out episodes)" and p.tables[4].startswith("hyperparameters (--set names)")
    probes = rep.summary()["inputs"][0]["probes"]
    assert set(probes) == {"position_error", "collision"} and probes["position_error"]["metric"] == "r2"
    assert set(probes["position_error"]["scores"]) == {"z", "s", "z,s", "observations"}
    ev = rep.summary()["inputs"][0]["evaluation"]
    assert set(ev["mse"]) == {"1", "3"} and ev["split"]["name"] == "val" and ev["mean_mse"] == pytest.approx(np.mean(list(ev["mse"].values())))
    none = build_report([files / "long.ckpt"], FAST.model_copy(update={"probes": []}), data=[files / "d.h5"])
    assert "latent probes (held-out episodes)" not in page(render(none)).tables


def test_a_model_not_evaluated_is_described_and_says_so(files, tmp_path):
    shutil.copy(files / "long.ckpt", tmp_path / "m.ckpt")
    rep = build_report([tmp_path / "m.ckpt"], FAST.model_copy(update={"evaluate": False}))
    assert rep.summary()["notes"] == ["model m.ckpt: not evaluated (report.evaluate=false)"]
    assert [f.title for f in rep.inputs[0].figures] == []  # no metrics.jsonl beside the copy, no evaluation


def test_a_policy_report_holds_its_evaluation_and_trajectories(files):
    rep = build_report([files / "p.ckpt"], FAST)
    p = page(render(rep))
    titles = [f.title for f in rep.inputs[0].figures]
    assert titles == ["training curves", "trajectory 0 against its goal", "trajectory 1 against its goal"]
    assert len(p.figures) == 3
    assert p.tables[1].startswith("evaluation in lssm/PandaReach-v0: 2 episodes")
    ev = rep.summary()["inputs"][0]["evaluation"]
    assert ev["protocol"] == "episodes" and ev["episodes"] == 2 and 0 <= ev["success_rate"] <= 1


def test_an_exploration_report_holds_heatmaps_and_actions(files):
    rep = build_report([files / "ex.h5"], FAST.model_copy(update={"figures": "png"}))
    p = page(render(rep))
    assert [f.title for f in rep.inputs[0].figures] == [
        "visitation heatmap", "visitation heatmap of the information-gain reference", "actions executed"]
    assert [kinds for kinds in p.figures] == [{"png"}] * 3
    s = rep.summary()["inputs"][0]
    assert s["criterion"] == "novelty" and s["steps"] == 40 and 0 < s["coverage"] <= 1


def test_a_comparison_of_two_models_names_the_better_one(files):
    from lssm_cli.run.evaluation import evaluate

    rep = build_report([files / "short.ckpt", files / "long.ckpt"], FAST.model_copy(update={"predictions": 0}), data=[files / "d.h5"])
    (c,) = rep.comparisons
    assert c.summary["metric"] == "mean prediction MSE" and c.summary["better"] == "lower"
    # the metric itself, measured again: the model fitted 150 steps predicts better than the one fitted 2
    mse = {}
    for name in ("short.ckpt", "long.ckpt"):
        m = evaluate(files / name, [files / "d.h5"], filter_steps=5, horizons=[1, 3], samples=2, max_windows=16).metrics
        mse[name] = np.mean(list(m["model"]["mse"].values()))
        assert c.summary["values"][str(files / name)] == pytest.approx(mse[name])
    assert mse["long.ckpt"] < 0.9 * mse["short.ckpt"]
    assert c.summary["best"] == str(files / "long.ckpt")
    assert c.summary["change"] == {str(files / "long.ckpt"): pytest.approx(mse["long.ckpt"] - mse["short.ckpt"])}
    p = page(render(rep))
    assert p.headings[0] == "comparison of 2 models"
    assert p.marked[0].startswith("long.ckpt ★ best")
    assert [f.title for f in c.figures] == ["training curves, overlaid", "k-step prediction error, overlaid"]


def test_train_run_report_has_the_run_and_its_dataset_model_and_policy(tmp_path):
    r = runner.invoke(app, ["train", "--env", "point-mass", "--out", str(tmp_path / "run"), "--env-steps", "120", "-q",
                            "--set", "loop.initial_steps=100", "--set", "loop.collect_steps=20", "--set", "loop.iterations=3",
                            "--set", "loop.initial_model_steps=5", "--set", "loop.eval_every=20", "--set", "loop.eval_episodes=1"])
    assert r.exit_code == 0, r.output
    rep = build_report([tmp_path / "run"], FAST.model_copy(update={"predictions": 0, "trajectories": 0, "figures": "png"}))
    p = page(render(rep))
    assert p.headings[:4] == ["train run run", "dataset data.h5", "model model.ckpt", "policy policy.ckpt"]
    run = rep.inputs[0]
    assert [f.title for f in run.figures] == ["return over environment steps"]
    assert run.tables[0].title == "cycles" and [row[1] for row in run.tables[0].rows] == ["100", "120"]
    s = rep.summary()["inputs"][0]
    assert s["env_steps"] == 120 and s["model"]["evaluation"]["data"] == [str(tmp_path / "run" / "data.h5")]
    assert s["policy"]["evaluation"]["episodes"] == 2


def test_cli_writes_only_out_and_prints_a_json_summary(files, tmp_path):
    before = {p: p.stat().st_mtime_ns for p in files.iterdir()}
    out = tmp_path / "r.html"
    args = ["report", str(files / "d.h5"), str(files / "ex.h5"), "--out", str(out), "--json", "--episodes", "1",
            "--set", "report.trajectories=1", "--set", "report.figures=png"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["out"] == str(out) and [i["kind"] for i in s["inputs"]] == ["dataset", "explore-run"]
    assert s["settings"]["report"]["episodes"] == 1 and s["figures"] == len(page(out.read_text()).figures) == 1 + 3
    assert {p: p.stat().st_mtime_ns for p in files.iterdir()} == before  # inputs untouched, nothing added
    assert sorted(os.listdir(tmp_path)) == ["r.html"]  # no temporary or lock file left
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and "already exists; pass --overwrite" in r.output
    assert runner.invoke(app, [*args, "--overwrite"]).exit_code == 0


@pytest.mark.parametrize("args, message", [
    (["{d}", "--out", "{d}"], "is also an input"),
    (["{d}", "--out", "{d}", "--overwrite"], "is also an input"),
    (["{d}", "--out", "{tmp}/r.html", "--set", "report.horizons=[0]"], "report.horizons"),
    (["{d}", "--out", "{tmp}/r.html", "--set", "report.size=1"], "report.size"),
    (["--out", "{tmp}/r.html"], "PATH"),
    (["{tmp}/missing.h5", "--out", "{tmp}/r.html"], "no such file"),
])
def test_cli_usage_errors_are_one_line(files, tmp_path, args, message):
    r = runner.invoke(app, ["report", *(a.format(d=files / "d.h5", tmp=tmp_path) for a in args)])
    assert r.exit_code in (1, 2) and message in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "r.html").exists()


def test_print_config_shows_the_budgets():
    r = runner.invoke(app, ["report", "--out", "x.html", "--print-config", "--json", "--set", "report.episodes=3"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["report"] == ReportParams(episodes=3).model_dump()


def test_a_missing_extra_is_one_line(files, tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_jinja(name, *args, **kwargs):
        if name == "jinja2":
            raise ImportError(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_jinja)
    with pytest.raises(MissingExtraError, match=r"pip install 'lssm\[report\]'"):
        build_report([files / "d.h5"], FAST)
    r = runner.invoke(app, ["report", str(files / "d.h5"), "--out", str(tmp_path / "r.html")])
    assert r.exit_code == 1 and r.output.strip() == "error: lssm report needs the 'report' extra: pip install 'lssm[report]' (jinja2 is not installed)"
    with pytest.raises(UsageError):
        build_report([], FAST)


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium (apt-get install chromium)")
def test_the_page_renders_in_a_headless_browser(files, tmp_path):
    from PIL import Image

    out = write_report(build_report([files / "d.h5", files / "short.ckpt", files / "long.ckpt"], FAST), tmp_path / "r.html")
    shot = tmp_path / "shot.png"
    subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--window-size=1200,3000",
                    f"--screenshot={shot}", out.as_uri()], check=True, capture_output=True, timeout=120)
    im = np.asarray(Image.open(shot).convert("L"), dtype=float)
    assert im.shape == (3000, 1200)
    assert im.std() > 20  # not a blank page: text, tables and figures
    rows = (np.abs(np.diff(im, axis=1)) > 30).sum(axis=1)
    assert (rows > 0).mean() > 0.3  # drawn over much of the page, not one line of an error


@pytest.mark.slow
def test_a_drone_policy_report_flies_to_markers_and_draws_the_quiver(tmp_path, mbac_checkpoint):
    policy = mbac_checkpoint(tmp_path / "p.ckpt", env="drone-sim")
    r = runner.invoke(app, ["collect", "--env", "drone-sim", "--episodes", "1", "--seed", "0", "--out", str(tmp_path / "fl.h5"), "-q"])
    assert r.exit_code == 0, r.output
    rep = build_report([policy, tmp_path / "fl.h5"], FAST.model_copy(update={"trajectories": 1, "figures": "png"}))
    assert [f.title for f in rep.inputs[0].figures] == ["position error of the flights", "flights from above", "policy quiver"]
    assert rep.inputs[0].tables[0].title.startswith("fly to marker") and rep.summary()["inputs"][0]["evaluation"]["flights"] == 9
    assert len(page(render(rep)).figures) == 3 + 1
