"""Goal relabellers built from the datasets' env, handed to the model trainer."""

import pytest

from lssm_cli.data.sequences import Sequences
from lssm_cli.errors import UsageError
from lssm_cli.models.train import FitConfig, fit
from lssm_cli.run.relabel import env_relabeller


def test_the_trainer_relabels_with_the_env_relabeller_and_builds_no_env_itself(tmp_path, write_dataset):
    data = write_dataset(tmp_path / "d.h5", 6, steps=20)
    config = FitConfig(train={"relabel_goals": 0.5, "log_every": 2})
    with pytest.raises(UsageError, match="relabel_goals needs a relabeller"):
        fit([data], tmp_path / "m.ckpt", config, steps=2)
    assert not (tmp_path / "m.ckpt").exists()
    built = []

    def relabeller(*args):
        built.append(env_relabeller(*args))
        return built[-1]

    r = fit([data], tmp_path / "m.ckpt", config, steps=2, make_relabeller=relabeller)
    assert r.steps == 2 and len(built) == 1
    goal_relabeller, env = built[0]
    assert goal_relabeller.share == 0.5 and goal_relabeller.goals == ["goal_position", "goal_orientation"]
    assert env.unwrapped.compute_reward == goal_relabeller.compute_reward


def test_env_relabeller_refuses_an_unknown_env(tmp_path, write_dataset):
    data = write_dataset(tmp_path / "d.h5", 2, steps=5, env_id="real-robot")
    with pytest.raises(UsageError, match="env 'real-robot' is not known here"):
        env_relabeller([data], Sequences.from_datasets([data]), 0.5)
