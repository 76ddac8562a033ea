"""The Bayesian forward model of section 4.3: per (state, action) a Categorical over next
states with a symmetric Dirichlet(alpha) prior, alpha = 0.01 (appendix A.3.3), updated in
closed form (conjugacy), and the closed-form Dirichlet KL behind information gain (eq. 4.9).

All logarithms are natural (nats), as everywhere in ``lssm_cli.explore``.
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_ALPHA = 0.01


class DirichletModel:
    """Counts ``N[s, a, s']`` and the posterior predictive
    ``p(s' | s, a) = (N[s, a, s'] + alpha) / (N[s, a] + S alpha)``.

    Counts are integers, so row totals are exact and a row's predictive does not depend on
    the order its transitions arrived in. The predictive array is kept up to date row by row.

    Args:
        num_states, num_actions: S and A.
        alpha: the symmetric Dirichlet concentration of the prior.
        counts: optional (S, A, S) counts to start from (a resumed run).
    """

    def __init__(self, num_states: int, num_actions: int, alpha: float = DEFAULT_ALPHA, counts=None):
        self.num_states, self.num_actions, self.alpha = num_states, num_actions, float(alpha)
        shape = (num_states, num_actions, num_states)
        self.counts = np.zeros(shape, dtype=np.int64) if counts is None else np.array(counts, dtype=np.int64)
        if self.counts.shape != shape:
            raise ValueError(f"counts have shape {self.counts.shape}, expected {shape}")
        self.total = self.counts.sum(axis=2)
        self._pred = self.rows(self.counts, self.total)

    def rows(self, counts: np.ndarray, total: np.ndarray) -> np.ndarray:
        """Predictive rows (..., S) of count rows (..., S) with totals (...)."""
        return (counts + self.alpha) / (np.asarray(total, dtype=np.float64)[..., None] + self.num_states * self.alpha)

    @property
    def predictive(self) -> np.ndarray:
        """(S, A, S) posterior predictive; read-only view, do not modify."""
        v = self._pred.view()
        v.setflags(write=False)
        return v

    def update(self, s: int, a: int, s2: int, n: int = 1) -> None:
        """Add ``n`` observations of ``s --a--> s2`` (the conjugate update)."""
        self.counts[s, a, s2] += n
        self.total[s, a] += n
        self._pred[s, a] = self.rows(self.counts[s, a], self.total[s, a])

    def set_counts(self, counts: np.ndarray) -> None:
        """Replace all counts (in place, so views of the predictive stay valid)."""
        self.counts[:] = counts
        self.total[:] = self.counts.sum(axis=2)
        self._pred[:] = self.rows(self.counts, self.total)

    def updated_rows(self, s: int, a: np.ndarray, s2: np.ndarray) -> np.ndarray:
        """Predictive rows (K, S) of (s, a[k]) after one more observation of s2[k] each."""
        a, s2 = np.asarray(a), np.asarray(s2)
        c = self.counts[s, a].copy()
        c[np.arange(len(a)), s2] += 1
        return self.rows(c, self.total[s, a] + 1)

    def copy(self) -> "DirichletModel":
        return DirichletModel(self.num_states, self.num_actions, self.alpha, self.counts)


# -- special functions (no scipy) -------------------------------------------------------

_lgamma = np.vectorize(math.lgamma, otypes=[np.float64])
_SHIFTS = np.arange(10, dtype=np.float64)


def digamma(x) -> np.ndarray:
    """The digamma function psi(x) for x > 0: psi(x) = psi(x + 10) - sum_{k<10} 1/(x + k),
    then the asymptotic series at x + 10 >= 10 (absolute error below 1e-14)."""
    x = np.asarray(x, dtype=np.float64)
    shift = (1.0 / (x[..., None] + _SHIFTS)).sum(-1)
    y = x + 10.0
    inv2 = 1.0 / (y * y)
    series = inv2 * (
        1 / 12 - inv2 * (1 / 120 - inv2 * (1 / 252 - inv2 * (1 / 240 - inv2 * (1 / 132 - inv2 * (691 / 32760 - inv2 / 12)))))
    )
    return np.log(y) - 0.5 / y - series - shift


def dirichlet_kl(beta, gamma) -> np.ndarray:
    """KL(Dir(beta) || Dir(gamma)) over the last axis, in closed form:
    ln G(b0) - sum ln G(b_i) - ln G(g0) + sum ln G(g_i) + sum (b_i - g_i)(psi(b_i) - psi(b0))."""
    beta, gamma = np.asarray(beta, dtype=np.float64), np.asarray(gamma, dtype=np.float64)
    b0, g0 = beta.sum(-1), gamma.sum(-1)
    return (
        _lgamma(b0)
        - _lgamma(beta).sum(-1)
        - _lgamma(g0)
        + _lgamma(gamma).sum(-1)
        + ((beta - gamma) * (digamma(beta) - digamma(b0)[..., None])).sum(-1)
    )


def expected_information_gain(counts: np.ndarray, alpha: float = DEFAULT_ALPHA) -> np.ndarray:
    """Information gain of one more observation of each count row (..., S) in expectation
    over the posterior predictive (eq. 4.9, ``E_{s'}[KL(p(theta | d + s') || p(theta | d))]``).

    With gamma = N + alpha and gamma_0 its sum, adding s' = j changes only gamma_j and
    KL = ln gamma_0 - ln gamma_j + psi(gamma_j + 1) - psi(gamma_0 + 1). Rows are sorted
    before the final sum so that rows which are permutations of each other (the same counts
    on other next states) give bit-identical values and ties stay exact.
    """
    counts = np.asarray(counts)
    s_n = counts.shape[-1]
    g0 = counts.sum(-1).astype(np.float64) + s_n * alpha  # exact for integer counts
    gam = np.sort(counts, axis=-1) + alpha
    kl = np.log(g0)[..., None] - np.log(gam) + digamma(gam + 1.0) - digamma(g0 + 1.0)[..., None]
    return (gam / g0[..., None] * kl).sum(-1)
