"""Blahut-Arimoto against textbook capacities, T-step channels, and grid empowerment."""

import math

import numpy as np
import pytest

from lssm_cli.explore.empowerment import blahut_arimoto, empowerment, empowerment_map, t_step_channels
from lssm_cli.explore.grid import parse_grid

LN2 = math.log(2)


def h2(p):
    return -(p * math.log2(p) + (1 - p) * math.log2(1 - p))


@pytest.mark.parametrize("n", [2, 3, 5, 16])
def test_noiseless_channel_capacity_is_log_of_outputs(n):
    res = blahut_arimoto(np.eye(n))
    assert res.capacity == pytest.approx(math.log(n), abs=1e-12)
    np.testing.assert_allclose(res.source, np.full(n, 1 / n))


def test_noiseless_channel_with_merged_outputs():
    # 6 inputs onto 3 distinct outputs (inputs 0,1 -> y0; 2,3,4 -> y1; 5 -> y2)
    c = np.zeros((6, 3))
    c[[0, 1], 0] = c[[2, 3, 4], 1] = c[5, 2] = 1.0
    res = blahut_arimoto(c)
    assert res.capacity == pytest.approx(math.log(3), abs=1e-6)
    out = res.source @ c
    np.testing.assert_allclose(out, np.full(3, 1 / 3), atol=1e-4)


@pytest.mark.parametrize("p", [0.0001, 0.05, 0.11, 0.3, 0.45])
def test_binary_symmetric_channel_is_one_minus_entropy_bits(p):
    bsc = np.array([[1 - p, p], [p, 1 - p]])
    assert blahut_arimoto(bsc).capacity / LN2 == pytest.approx(1 - h2(p), abs=1e-9)


@pytest.mark.parametrize("p", [0.1, 0.3, 0.6])
def test_z_channel_against_closed_form(p):
    z = np.array([[1.0, 0.0], [p, 1 - p]])
    expected = math.log2(1 + (1 - p) * p ** (p / (1 - p)))
    res = blahut_arimoto(z, tol=1e-13, max_iter=100_000)
    assert res.capacity / LN2 == pytest.approx(expected, abs=1e-9)


def test_useless_channel_has_zero_capacity():
    assert blahut_arimoto(np.full((4, 3), 1 / 3)).capacity == pytest.approx(0.0, abs=1e-15)


def test_stopping_rule_and_iteration_cap():
    rng = np.random.default_rng(0)
    c = rng.dirichlet(np.full(6, 0.3), size=(20,))
    res = blahut_arimoto(c, tol=1e-6, max_iter=1000)
    capped = blahut_arimoto(c, tol=0.0, max_iter=7)
    assert 1 <= res.iterations < 1000 and capped.iterations == 7
    tight = blahut_arimoto(c, tol=1e-13, max_iter=100_000)
    assert res.capacity <= tight.capacity + 1e-12  # I(q_k) increases to the capacity
    assert tight.capacity - res.capacity < 1e-3


def test_batch_gives_the_same_numbers_as_one_at_a_time():
    rng = np.random.default_rng(1)
    chans = rng.dirichlet(np.full(7, 0.2), size=(9, 11))  # 9 channels, 11 inputs, 7 outputs
    chans[3] = np.eye(11, 7, k=0) + 1e-3
    chans[3] /= chans[3].sum(-1, keepdims=True)
    batch = blahut_arimoto(chans)
    for i, c in enumerate(chans):
        one = blahut_arimoto(c)
        assert one.iterations == batch.iterations[i]
        assert one.capacity == batch.capacity[i]
        np.testing.assert_array_equal(one.source, batch.source[i])
    assert len(set(batch.iterations.tolist())) > 1  # problems really stopped at their own iteration


def test_channels_with_zeros_stay_finite():
    c = np.array([[0.5, 0.5, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    res = blahut_arimoto(c)
    assert np.isfinite(res.capacity) and res.capacity == pytest.approx(math.log(3), abs=1e-6)


def test_warm_start_reaches_the_same_capacity():
    rng = np.random.default_rng(2)
    c = rng.dirichlet(np.full(5, 0.5), size=(8,))
    exact = blahut_arimoto(c, tol=1e-14, max_iter=200_000)
    warm = blahut_arimoto(c, tol=1e-14, max_iter=200_000, init=exact.source)
    assert warm.iterations < 5 and warm.capacity == pytest.approx(exact.capacity, abs=1e-12)


def _compose(p, s, horizon):
    chan = p[s]
    for _ in range(1, horizon):
        chan = np.einsum("ix,xay->iay", chan, p).reshape(-1, p.shape[2])
    return chan


@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_t_step_channels_with_replaced_rows_match_explicit_models(horizon):
    rng = np.random.default_rng(3)
    s_n, a_n = 6, 3
    p = rng.dirichlet(np.full(s_n, 0.4), size=(s_n, a_n))
    start = 2
    rows = np.array([[[2, 1], [4, 0]], [[2, 0], [-1, -1]], [[5, 2], [2, 2]]])
    new = rng.dirichlet(np.ones(s_n), size=(3, 2))
    got = t_step_channels(p, start, horizon, rows, new)
    assert got.shape == (3, a_n**horizon, s_n)
    for k in range(3):
        pk = p.copy()
        for j in range(2):
            if rows[k, j, 0] >= 0:
                pk[rows[k, j, 0], rows[k, j, 1]] = new[k, j]
        np.testing.assert_allclose(got[k], _compose(pk, start, horizon), atol=1e-15)
    np.testing.assert_allclose(got.sum(-1), 1.0, atol=1e-12)
    # sequence order: index sum_t a_t A^(T-t), a_1 most significant
    np.testing.assert_allclose(t_step_channels(p, start, horizon)[0], _compose(p, start, horizon), atol=1e-15)


def _reachable(world, s, horizon):
    frontier = {s}
    for _ in range(horizon):
        frontier = {int(world.successor[x, a]) for x in frontier for a in range(world.num_actions)}
    return len(frontier)


ROOMS = """\
#########
#S..#...#
#...#...#
#.......#
#...#...#
#########
"""


@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_deterministic_grid_empowerment_is_log_of_reachable_states(horizon):
    w = parse_grid(ROOMS)
    emp = empowerment_map(w.transition_matrix(), horizon)
    expected = np.log([_reachable(w, s, horizon) for s in range(w.num_states)])
    np.testing.assert_allclose(emp, expected, atol=1e-6)
    # "stay" is an action, so reaching within T steps equals reaching in exactly T steps
    assert len(set(np.round(emp, 6))) >= 3
    assert empowerment(w.transition_matrix(), w.start, horizon) == pytest.approx(expected[w.start], abs=1e-6)
