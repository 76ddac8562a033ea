"""`lssm evaluate` on a model's own training data evaluates its held-out episodes by default."""

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.data import DatasetWriter
from lssm_cli.data.sequences import Sequences, split_record
from lssm_cli.errors import UsageError
from lssm_cli.evaluate.split import evaluation_split
from lssm_cli.models.checkpoint import ModelDims, ModelMeta
from lssm_cli.models.checkpoint import read_checkpoint

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def trained(tmp_path, write_dataset):
    data = write_dataset(tmp_path / "train.h5", episodes=10)
    ckpt = tmp_path / "m.ckpt"
    r = invoke("fit-model", data, "--out", ckpt, "--steps", 2, "--set", "train.val_fraction=0.3", "-q")
    assert r.exit_code == 0, r.output
    return data, ckpt, read_checkpoint(ckpt).meta


def test_the_checkpoint_records_its_split_per_file(trained):
    data, _, meta = trained
    (rec,) = meta.split["files"]
    seqs = Sequences.from_datasets([data])
    train, val = seqs.split(0.3, meta.seed)
    assert rec["path"] == str(data.resolve()) and rec["episodes"] == 10
    assert rec["val"] == val.ids and rec["train"] == train.ids and len(rec["val"]) == meta.val_episodes


def test_evaluate_defaults_to_the_held_out_episodes_and_says_so(trained):
    data, ckpt, meta = trained
    args = ("evaluate", ckpt, "--data", data, "--filter-steps", 5, "--horizons", "2", "--samples", 2, "--json")
    r = invoke(*args)
    assert r.exit_code == 0, r.output
    split = json.loads(r.stdout)["split"]
    assert split == {"name": "val", "episodes": meta.val_episodes, "total_episodes": 10}
    assert f"held-out (validation) episodes: {meta.val_episodes} of 10 (--split val)" in r.stderr
    for name, n in (("train", meta.train_episodes), ("all", 10)):
        r = invoke(*args, "--split", name)
        assert r.exit_code == 0, r.output
        assert json.loads(r.stdout)["split"] == {"name": name, "episodes": n, "total_episodes": 10}
    r = invoke(*args, "--split", "test")
    assert r.exit_code == 2 and "'--split'" in r.output and "'test' is not one of 'val', 'train', 'all'" in r.output


def test_other_data_is_evaluated_whole_and_a_copy_is_recognised(tmp_path, trained, panda_config, make_episode):
    data, _, meta = trained
    copy = tmp_path / "copy.h5"
    shutil.copy(data, copy)
    chosen = evaluation_split(Sequences.from_datasets([copy]), meta)
    assert chosen.name == "val" and chosen.data.ids == meta.split["files"][0]["val"]
    other = tmp_path / "other.h5"
    with DatasetWriter(other, robot_config=panda_config, env_id="lssm/PandaReach-v0", policy="ou", seed=7) as w:
        rng = np.random.default_rng(1)
        for _ in range(3):
            w.add(make_episode(panda_config, 20, rng))
    chosen = evaluation_split(Sequences.from_datasets([other]), meta)
    assert (chosen.name, chosen.episodes, chosen.warnings) == ("all", 3, [])
    with pytest.raises(UsageError, match="no training episodes"):
        evaluation_split(Sequences.from_datasets([other]), meta, "train")
    both = evaluation_split(Sequences.from_datasets([data, other]), meta)  # held out: val of one, all of the other
    assert both.name == "val" and both.episodes == meta.val_episodes + 3


def test_episodes_added_after_the_fit_count_as_held_out(trained, panda_config, make_episode):
    data, _, meta = trained
    with DatasetWriter(data, robot_config=panda_config, env_id="lssm/PandaReach-v0", policy="random", mode="append") as w:
        w.add(make_episode(panda_config, 20, np.random.default_rng(5)))
    chosen = evaluation_split(Sequences.from_datasets([data]), meta)
    assert chosen.data.ids == meta.split["files"][0]["val"] + [10] and chosen.total_episodes == 11


def test_checkpoints_without_a_split_record_fall_back_with_a_warning(trained):
    data, _, meta = trained
    old = meta.model_copy(update={"split": None})
    chosen = evaluation_split(Sequences.from_datasets([data]), old)
    assert chosen.name == "all" and chosen.episodes == 10
    assert len(chosen.warnings) == 1 and "no train/validation split" in chosen.warnings[0]
    with pytest.raises(UsageError, match="use split 'all'"):
        evaluation_split(Sequences.from_datasets([data]), old, "val")


def test_nothing_held_out_means_all_with_a_warning(tmp_path, write_dataset):
    data = write_dataset(tmp_path / "d.h5", episodes=3)
    seqs = Sequences.from_datasets([data])
    train, val = seqs.split(0.0, 0)
    meta = ModelMeta(model="slds-dvbf", fit_config={}, dims=ModelDims(obs=1, act=1, goal=0, state=1), step=0, seed=0,
                     robot_config=json.loads(seqs.robot.to_json()), split=split_record(train, val))
    chosen = evaluation_split(seqs, meta)
    assert chosen.name == "all" and "none held out" in chosen.warnings[0]
    with pytest.raises(UsageError, match="no held-out episodes"):
        evaluation_split(seqs, meta, "val")
