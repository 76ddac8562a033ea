"""Collection on Ray (``lssm collect --ray``): the same dataset, bit for bit, as one process and
``--workers``; a killed worker loses and repeats no episode. Starting Ray takes 10-20 s on 2
busy cores: these tests are slow, on one local instance (``ray.init(num_cpus=2)``) shared by
the module, and skipped where Ray is absent."""

import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.data import DatasetWriter, load_episodes
from lssm_cli.envs import default_robot_config, resolve_env_id
from lssm_cli.errors import MissingExtraError
from lssm_cli.run.collect import CollectSpec, RayEpisodes, collect, generate_episodes

ENV = resolve_env_id("point-mass")
SPEC = CollectSpec(env=ENV, robot_config=default_robot_config(ENV), policy="ou", policy_params={}, seed=7)


@pytest.fixture(scope="module")
def ray_instance():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def write(path, episodes):
    with DatasetWriter(path, robot_config=SPEC.robot_config, env_id=ENV, policy="ou", seed=SPEC.seed) as w:
        for ep in episodes:
            w.add(ep)
    return path


def assert_same_episodes(a, b):
    ea, eb = list(load_episodes(a)), list(load_episodes(b))
    assert len(ea) == len(eb)
    for x, y in zip(ea, eb):
        assert x.seed == y.seed
        for name in ("actions", "rewards", "terminations", "truncations"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
        assert x.observations.keys() == y.observations.keys() and x.infos.keys() == y.infos.keys()
        for k in x.observations:
            np.testing.assert_array_equal(x.observations[k], y.observations[k])
        for k in x.infos:
            np.testing.assert_array_equal(x.infos[k], y.infos[k])


@pytest.mark.slow
def test_ray_gives_the_dataset_one_process_and_two_workers_give(tmp_path, ray_instance):
    one = write(tmp_path / "one.h5", generate_episodes(SPEC, range(5)))
    pool = write(tmp_path / "pool.h5", generate_episodes(SPEC, range(5), workers=2))
    on_ray = write(tmp_path / "ray.h5", generate_episodes(SPEC, range(5), ray="local"))
    assert_same_episodes(one, pool)
    assert_same_episodes(one, on_ray)
    assert ray_instance.is_initialized()  # an instance it did not start is left running


@pytest.mark.slow
def test_a_killed_ray_worker_loses_and_repeats_no_episode(tmp_path, ray_instance):
    source = RayEpisodes(SPEC, actors=2)
    got = []
    for ep in source.episodes(range(6)):
        got.append(ep)
        if len(got) == 1:  # both actors hold queued episodes now: kill one mid-work
            ray_instance.kill(source.actors[0], no_restart=False)
    assert_same_episodes(write(tmp_path / "ray.h5", got), write(tmp_path / "one.h5", generate_episodes(SPEC, range(6))))


@pytest.mark.slow
def test_lssm_collect_ray_counts_each_episode_once_and_appends_like_workers(tmp_path, ray_instance):
    runner = CliRunner()
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    for path, extra in ((a, ["--ray", "local"]), (b, ["--workers", "2"])):
        for first in (True, False):  # a fresh dataset, then an append to it
            args = ["collect", "--env", "point-mass", "--episodes", "3", "--out", str(path), "--seed", "5",
                    "--policy", "ou", "--json", *extra, *([] if first else ["--append"])]
            r = runner.invoke(app, args)
            assert r.exit_code == 0, r.output
    assert '"episodes": 3' in r.stdout and '"total_episodes": 6' in r.stdout
    assert_same_episodes(a, b)


def test_without_ray_collecting_on_it_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'lssm\[ray\]'"):
        with DatasetWriter(tmp_path / "d.h5", robot_config=SPEC.robot_config, env_id=ENV, policy="ou", seed=7) as w:
            collect(w, SPEC, 2, ray="local")


@pytest.mark.slow
def test_train_collects_on_ray_with_the_same_data_and_metrics(tmp_path, ray_instance):
    """``lssm train --ray``: every collection of the loop (random, then the learned policy's)
    on the Ray instance gives the run the loop gives in one process."""
    from lssm_cli.run import loop

    params = loop.LoopParams(env_steps=100, initial_steps=60, collect_steps=20, iterations=10, initial_model_steps=20,
                             eval_every=20, eval_episodes=2)
    loop.run_loop("point-mass", tmp_path / "local", params)
    loop.run_loop("point-mass", tmp_path / "ray", params, ray="auto")
    assert ray_instance.is_initialized()  # the instance it joined is left running
    assert_same_episodes(tmp_path / "local" / "data.h5", tmp_path / "ray" / "data.h5")
    assert len(list(load_episodes(tmp_path / "ray" / "data.h5"))) == 5  # 3 random + 2 by the policy

    def cycles(out):
        import json

        return [{k: v for k, v in r.items() if k not in ("time", "seconds", "steps_per_s")}
                for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines()) if "cycle" in r]

    assert cycles(tmp_path / "ray") == cycles(tmp_path / "local") and cycles(tmp_path / "ray")
