"""The switching box: each region's physics does what its doc says, walls bounce, infos
record what the position hides."""

import numpy as np
import pytest

from lssm_cli.envs import make_env
from lssm_cli.envs.switching_box import (
    DAMPING,
    HIGH_FRICTION,
    LOW_FRICTION,
    SPRING,
    SPRING_CENTRE,
    SwitchingBoxEnv,
    region,
)


def _coast(p, v, steps):
    env = SwitchingBoxEnv()
    env.reset(seed=0)
    env.p, env.v = np.array(p, float), np.array(v, float)
    out = [env.step(np.zeros(2, np.float32)) for _ in range(steps)]
    return env, out


def test_regions_by_x():
    assert [region(x) for x in (-0.9, -0.34, -0.2, 0.3, 0.34, 0.99)] == [0, 0, 1, 1, 2, 2]


def test_friction_differs_between_the_regions():
    # coasting along y, so x (and the region) stays put
    high, _ = _coast([-0.7, -0.5], [0.0, 0.5], 5)
    low, _ = _coast([0.0, -0.5], [0.0, 0.5], 5)
    assert high.v[1] == pytest.approx(0.5 * (1 - 0.05 * DAMPING[HIGH_FRICTION]) ** 5)
    assert low.v[1] == pytest.approx(0.5 * (1 - 0.05 * DAMPING[LOW_FRICTION]) ** 5)
    assert high.v[1] < 0.5 * low.v[1]


def test_the_spring_region_oscillates_about_its_centre():
    env, out = _coast([2 / 3, 0.3], [0.0, 0.0], 40)
    y = np.array([o[0]["position"][1] for o in out])
    assert all(o[4]["region"] == SPRING for o in out)
    assert y.min() < -0.2 and y.max() > 0.2  # through the centre and back (period 1.4 s = 28 steps)
    assert np.argmin(y) == pytest.approx(14, abs=2)
    assert env.p[0] == pytest.approx(SPRING_CENTRE[0])


def test_walls_reflect_position_and_velocity():
    _, out = _coast([0.0, 0.98], [0.0, 1.0], 1)
    obs, _, _, _, info = out[0]
    assert info["wall"] and obs["position"][1] <= 1.0
    assert obs["position"][1] == pytest.approx(2.0 - (0.98 + 0.05 * (1 - 0.05 * DAMPING[LOW_FRICTION])))
    assert info["velocity_y"] < 0
    _, (after,) = _coast([0.0, 0.0], [0.0, 0.1], 1)
    assert not after[4]["wall"]


def test_force_accelerates_and_observations_hide_velocity():
    env = make_env("switching-box", episode_steps=20)
    obs, info = env.reset(seed=3)
    assert set(obs) == {"position"} and obs["position"].shape == (2,)
    assert set(info) == {"velocity_x", "velocity_y", "region", "wall"}
    env.unwrapped.p, env.unwrapped.v = np.zeros(2), np.zeros(2)
    obs, *_, info = env.step(np.array([1.0, -1.0], np.float32))
    assert info["velocity_x"] == pytest.approx(0.05 * 4.0) and info["velocity_y"] == pytest.approx(-0.05 * 4.0)
    steps = 1
    while True:
        obs, _, _, truncated, info = env.step(env.action_space.sample())
        steps += 1
        assert np.all(np.abs(obs["position"]) <= 1.0)
        if truncated:
            break
    assert steps == 20


def test_collect_records_the_hidden_quantities(tmp_path):
    from typer.testing import CliRunner

    from lssm_cli.cli.main import app
    from lssm_cli.data import DatasetReader

    out = tmp_path / "b.h5"
    r = CliRunner().invoke(app, ["collect", "--env", "switching-box", "--episodes", "2", "--seed", "0",
                                 "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    with DatasetReader(out) as d:
        ep = d.episode(0)
    assert {"velocity_x", "velocity_y", "region", "wall"} <= set(ep.infos)
    assert len(ep.infos["region"]) == len(ep.observations["position"]) == 101
