"""The 3-ball maze: spaces, seeding, bounces and collisions flagged when they happen, no ball
leaves the maze or passes a wall, and the store records what the positions hide."""

import numpy as np
import pytest

from lssm_cli.envs import make_env
from lssm_cli.envs.balls import wall_normals
from lssm_cli.envs.maze import WALLS, MazeEnv
from lssm_cli.errors import ConfigError

R = MazeEnv.RADIUS
ZERO = np.zeros(6, np.float32)


def _placed(p, v, **kwargs):
    env = MazeEnv(damping=0.0, **kwargs)
    env.reset(seed=0)
    env.p, env.v = np.array(p, float), np.array(v, float)
    return env


def test_spaces_and_infos():
    env = make_env("maze-3ball")
    obs, info = env.reset(seed=1)
    assert env.observation_space["position"].shape == (6,) and env.action_space.shape == (6,)
    assert set(obs) == {"position"} and env.observation_space.contains(obs)
    keys = {f"{q}{i}" for q in ("velocity_x", "velocity_y", "wall", "collision") for i in range(3)} | {"wall", "collision"}
    assert set(info) == keys
    assert not any(info[k] for k in keys if "velocity" not in k)  # no contact before a step
    u = env.unwrapped
    assert np.all(np.abs(u.v) <= 1.0)
    for i in range(3):  # the start is free: no wall, no other ball touched
        assert u.free(u.p[2 * i:2 * i + 2])
        for j in range(i):
            assert np.hypot(*(u.p[2 * i:2 * i + 2] - u.p[2 * j:2 * j + 2])) >= 2 * R


def test_gymnasium_check_env_passes_without_warnings():
    import warnings

    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(MazeEnv(), skip_render_check=True)


def test_determinism_by_seed():
    def run(seed, **kw):
        env = MazeEnv(**kw)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(7)
        out = [obs["position"]]
        for _ in range(30):
            obs, *_ = env.step(rng.uniform(-1, 1, 6))
            out.append(obs["position"])
        return np.array(out)

    assert np.array_equal(run(3), run(3))
    assert not np.allclose(run(3), run(4))
    assert not np.allclose(run(3)[0], run(3, warmup_steps=5)[0])  # the warm-up moves the start


@pytest.mark.parametrize("e", [1.0, 0.7])
def test_a_ball_bounces_off_an_inner_wall_when_it_gets_there(e):
    # ball 0 rises at 1 m/s towards the lower face of the wall at y = 0.37 (from x = -1 to 0.3):
    # its edge is 0.12 below it, 2.4 steps of 0.05 m; the other balls sit still, far away
    env = _placed([0.0, 0.17, 0.8, 0.0, -0.8, -0.2], [0.2, 1.0, 0, 0, 0, 0], restitution=e)
    flags, vy = [], []
    for _ in range(5):
        *_, info = env.step(ZERO)
        flags.append([info[f"wall{i}"] for i in range(3)])
        vy.append(info["velocity_y0"])
    assert flags == [[False] * 3, [False] * 3, [True, False, False], [False] * 3, [False] * 3]
    assert vy[:2] == [1.0, 1.0] and vy[2:] == pytest.approx([-e] * 3)
    assert env.v[0] == pytest.approx(0.2)  # along the wall: unchanged
    assert env.p[1] < 0.37 - R  # below the wall, where it came from


def test_two_balls_exchange_momentum_when_they_meet():
    # balls 0 and 1 head-on along y = 0, 0.34 apart (0.18 between their edges), closing at 2 m/s
    env = _placed([-0.17, 0.0, 0.17, 0.0, 0.8, 0.8], [1.0, 0.0, -1.0, 0.0, 0.0, 0.0])
    flags, vx = [], []
    for _ in range(4):
        *_, info = env.step(ZERO)
        flags.append([info[f"collision{i}"] for i in range(3)] + [info["collision"]])
        vx.append((info["velocity_x0"], info["velocity_x1"]))
    assert flags == [[False] * 4, [True, True, False, True], [False] * 4, [False] * 4]
    assert vx[0] == (1.0, -1.0) and vx[1] == pytest.approx((-1.0, 1.0))
    assert env.p[0] < -0.17 and env.p[2] > 0.17  # back where they came from


def test_long_random_rollouts_stay_in_the_maze_and_flag_every_velocity_change():
    env, rng = MazeEnv(), np.random.default_rng(0)
    coast = MazeEnv(damping=0.0)  # no force, no friction: velocities change only in contacts
    walls = collisions = 0
    for seed in range(4):
        for e, actions in ((env, lambda: rng.uniform(-1, 1, 6)), (coast, lambda: ZERO)):
            obs, _ = e.reset(seed=seed)
            prev, v = obs["position"].reshape(3, 2), e.v.copy()
            before = np.stack([wall_normals(prev, w)[0] for w in WALLS])
            for _ in range(150):
                obs, *_, info = e.step(actions())
                p = obs["position"].reshape(3, 2)
                assert np.all(np.abs(p) <= 1 - R + 1e-12)
                dist = np.stack([wall_normals(p, w)[0] for w in WALLS])  # (walls, balls)
                assert dist.min() > 0.9 * R  # never inside or deep in a wall
                # never across one: a path that meets a wall is at least as long as the two distances
                assert np.all(np.linalg.norm(p - prev, axis=1) < before + dist)
                flagged = np.array([info[f"wall{i}"] or info[f"collision{i}"] for i in range(3)])
                if e is coast:
                    changed = ~np.isclose(e.v, v).reshape(3, 2).all(1)
                    assert np.array_equal(changed, flagged)
                walls += sum(info[f"wall{i}"] for i in range(3))
                collisions += info["collision"]
                assert info["wall"] == any(info[f"wall{i}"] for i in range(3))
                prev, v, before = p, e.v.copy(), dist
    assert walls > 100 and collisions > 10  # the rollouts did bounce


def test_the_substeps_must_be_short_enough_for_the_walls():
    with pytest.raises(ConfigError, match="substeps"):
        MazeEnv(max_speed=3.0, substeps=1)
    with pytest.raises(ConfigError, match="restitution"):
        MazeEnv(restitution=1.5)


def test_collect_records_the_hidden_quantities(tmp_path):
    from typer.testing import CliRunner

    from lssm_cli.cli.main import app
    from lssm_cli.data import DatasetReader, read_header

    out = tmp_path / "m.h5"
    r = CliRunner().invoke(app, ["collect", "--env", "maze-3ball", "--episodes", "3", "--seed", "0", "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert read_header(out).env_id == "lssm/Maze3Ball-v0"
    with DatasetReader(out) as d:
        eps = [d.episode(i) for i in range(3)]
    for ep in eps:
        assert ep.observations["position"].shape == (21, 6) and ep.actions.shape == (20, 6)
        assert len(ep.infos) == 14 and all(len(v) == 21 for v in ep.infos.values())
        assert ep.infos["wall1"].dtype == bool and ep.infos["velocity_x2"].dtype == np.float64
        walls = np.stack([ep.infos[f"wall{i}"] for i in range(3)])
        assert np.array_equal(ep.infos["wall"], walls.any(0))
    replay = MazeEnv()
    obs, info = replay.reset(seed=int(eps[1].seed))
    for t, a in enumerate(eps[1].actions, 1):  # the store holds what the env reported
        obs, *_, info = replay.step(a)
        assert np.array_equal(obs["position"], eps[1].observations["position"][t])
        assert all(eps[1].infos[k][t] == v for k, v in info.items())
