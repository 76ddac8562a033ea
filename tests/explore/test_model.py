"""Dirichlet forward model, closed-form KL against Monte Carlo, information gain."""

import math

import numpy as np
import pytest

from lssm_cli.explore.model import DirichletModel, digamma, dirichlet_kl, expected_information_gain

EULER = 0.5772156649015329


def test_digamma_known_values():
    np.testing.assert_allclose(digamma([1.0, 0.5, 2.0]), [-EULER, -EULER - 2 * math.log(2), 1 - EULER], atol=1e-13)
    x = np.array([0.01, 0.3, 1.7, 6.0, 45.2, 1e4])
    np.testing.assert_allclose(digamma(x + 1) - digamma(x), 1 / x, rtol=1e-12, atol=1e-14)


def _log_dirichlet_pdf(theta, a):
    return (
        math.lgamma(a.sum()) - sum(math.lgamma(x) for x in a) + ((a - 1) * np.log(theta)).sum(-1)
    )


@pytest.mark.parametrize(
    "beta, gamma",
    [([2.0, 3.0, 1.5], [1.0, 1.0, 1.0]), ([0.8, 4.0, 2.5, 1.2], [1.3, 2.0, 2.0, 0.9]), ([5.0, 1.0], [4.0, 1.0])],
)
def test_dirichlet_kl_matches_monte_carlo(beta, gamma):
    beta, gamma = np.array(beta), np.array(gamma)
    rng = np.random.default_rng(0)
    theta = rng.dirichlet(beta, size=400_000)
    samples = _log_dirichlet_pdf(theta, beta) - _log_dirichlet_pdf(theta, gamma)
    mc, se = samples.mean(), samples.std() / math.sqrt(len(samples))
    closed = float(dirichlet_kl(beta, gamma))
    assert abs(closed - mc) < 4 * se + 1e-4, (closed, mc, se)
    assert dirichlet_kl(gamma, gamma) == pytest.approx(0.0, abs=1e-12)


def test_expected_information_gain_is_the_predictive_mean_of_posterior_kls():
    rng = np.random.default_rng(1)
    alpha = 0.01
    counts = rng.integers(0, 5, size=(4, 6))
    counts[0] = 0
    got = expected_information_gain(counts, alpha)
    for row, g in zip(counts, got):
        gam = row + alpha
        pred = gam / gam.sum()
        kls = [float(dirichlet_kl(gam + np.eye(6)[j], gam)) for j in range(6)]
        assert g == pytest.approx(float(pred @ kls), rel=1e-9)


def test_information_gain_shrinks_with_data_and_is_exactly_permutation_invariant():
    alpha = 0.01
    ig = expected_information_gain(np.array([[n, 0, 0, 0, 0] for n in range(0, 200, 7)]), alpha)
    assert np.all(np.diff(ig) < 0)
    rows = np.array([[0, 13, 0, 2, 0], [2, 0, 0, 0, 13], [0, 0, 13, 0, 2]])
    ig = expected_information_gain(rows, alpha)
    assert ig[0] == ig[1] == ig[2]  # bit-identical, so ties are exact


def test_conjugate_update_and_predictive():
    m = DirichletModel(4, 2, alpha=0.01)
    np.testing.assert_allclose(m.predictive, 0.25)
    m.update(1, 0, 3)
    m.update(1, 0, 3)
    m.update(1, 0, 2)
    np.testing.assert_allclose(m.predictive[1, 0], (np.array([0, 0, 1, 2]) + 0.01) / (3 + 4 * 0.01))
    np.testing.assert_allclose(m.predictive[1, 1], 0.25)
    rows = m.updated_rows(1, np.array([0, 1]), np.array([3, 0]))
    np.testing.assert_allclose(rows[0], (np.array([0, 0, 1, 3]) + 0.01) / (4.04))
    np.testing.assert_allclose(rows[1], (np.array([1, 0, 0, 0]) + 0.01) / (1.04))
    c = m.copy()
    c.update(0, 0, 0)
    assert m.counts[0, 0, 0] == 0 and c.counts[0, 0, 0] == 1
    with pytest.raises(ValueError):
        m.predictive[0, 0, 0] = 1.0
