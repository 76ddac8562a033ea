"""The shared ball physics: walls reflect with restitution, balls exchange momentum."""

import numpy as np
import pytest

from lssm_cli.envs.balls import bounce_in_box, bounce_off_walls, clip_speed, collide_balls, wall_normals

WALL = np.array([-0.5, 0.4, 0.5, 0.46])  # a horizontal wall


@pytest.mark.parametrize("e", [1.0, 0.6])
def test_a_side_of_the_box_reverses_the_velocity_scaled_by_restitution(e):
    p, v = np.array([[0.95, 0.0], [0.0, 0.0]]), np.array([[2.0, 0.3], [0.1, 0.1]])
    hit = bounce_in_box(p, v, 0.08, e)
    assert hit.tolist() == [True, False]
    assert v[0] == pytest.approx([-e * 2.0, 0.3]) and v[1].tolist() == [0.1, 0.1]
    assert p[0, 0] == pytest.approx(0.92 - e * 0.03)  # 0.03 past the contact, reflected and scaled


@pytest.mark.parametrize("e", [1.0, 0.5])
def test_an_inner_wall_reverses_the_normal_velocity_only(e):
    # centre 0.05 below the wall's lower face, radius 0.08: 0.03 deep, moving up and right
    p, v = np.array([[0.0, 0.35], [0.0, -0.5]]), np.array([[0.4, 1.0], [0.0, 1.0]])
    hit = bounce_off_walls(p, v, 0.08, WALL[None], e)
    assert hit.tolist() == [True, False]
    assert v[0] == pytest.approx([0.4, -e * 1.0])
    assert np.hypot(*v[0]) < np.hypot(0.4, 1.0) or e == 1.0
    assert p[0] == pytest.approx([0.0, 0.32 - e * 0.03])
    assert v[1].tolist() == [0.0, 1.0] and p[1].tolist() == [0.0, -0.5]


def test_a_corner_reflects_along_the_diagonal():
    d = 0.07 / np.sqrt(2)  # centre 0.07 from the corner (0.5, 0.4), on the diagonal
    p, v = np.array([[0.5 + d, 0.4 - d]]), np.array([[-1.0, 1.0]])
    assert bounce_off_walls(p, v, 0.08, WALL[None], 1.0).tolist() == [True]
    assert v[0] == pytest.approx([1.0, -1.0])
    dist, _ = wall_normals(p, WALL)
    assert dist[0] == pytest.approx(0.09)


def test_a_moving_ball_never_bounces_off_a_wall_it_leaves():
    p, v = np.array([[0.0, 0.35]]), np.array([[0.0, -1.0]])  # overlapping, already moving away
    assert bounce_off_walls(p, v, 0.08, WALL[None], 1.0).tolist() == [True]
    assert v[0].tolist() == [0.0, -1.0]


def test_an_elastic_head_on_collision_swaps_the_velocities():
    p, v = np.array([[0.0, 0.0], [0.15, 0.0], [0.9, 0.9]]), np.array([[1.0, 0.0], [-0.5, 0.0], [0.2, 0.0]])
    hit = collide_balls(p, v, 0.08, 1.0)
    assert hit.tolist() == [True, True, False]
    assert v[:2] == pytest.approx(np.array([[-0.5, 0.0], [1.0, 0.0]]))
    assert p[1, 0] - p[0, 0] == pytest.approx(0.16)  # moved apart to touching
    assert v[2].tolist() == [0.2, 0.0]


@pytest.mark.parametrize("e", [1.0, 0.3])
def test_collisions_conserve_momentum_and_scale_the_approach_by_restitution(e):
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = rng.normal(size=2)
        n /= np.linalg.norm(n)
        p = np.array([[0.0, 0.0], 0.12 * n])
        v = rng.normal(size=(2, 2))
        v[1] -= (1.0 + (v[1] - v[0]) @ n) * n  # approaching along n
        before, t = (v[1] - v[0]) @ n, np.array([-n[1], n[0]])
        momentum, energy, tangential = v.sum(0), (v**2).sum(), v @ t
        assert collide_balls(p, v, 0.08, e).tolist() == [True, True]
        assert v.sum(0) == pytest.approx(momentum)
        assert (v[1] - v[0]) @ n == pytest.approx(-e * before)
        assert v @ t == pytest.approx(tangential)  # the impulse acts along the line of centres
        assert (v**2).sum() == pytest.approx(energy) if e == 1.0 else (v**2).sum() < energy


def test_clip_speed_keeps_the_direction():
    v = clip_speed(np.array([[3.0, 4.0], [0.3, 0.4]]), 2.0)
    assert v == pytest.approx(np.array([[1.2, 1.6], [0.3, 0.4]]))
