"""Exact filtering and open-loop prediction for a known linear-Gaussian system (numpy).

System, with u_t applied after observing y_t (the convention of ``lssm_cli.models.base``)::

    x_{t+1} = A x_t + B u_t + w_t,   w_t ~ N(0, Q)
    y_t     = C x_t + v_t,           v_t ~ N(0, R)
    x_0     ~ N(m0, P0)

The Kalman filter gives p(x_t | y_{0:t}, u_{0:t-1}) = N(m_t, P_t) exactly; the k-step
predictor propagates it without further observations. Under this model the predicted
mean C m_{t+k|t} is the minimum mean squared error prediction of y_{t+k}, so its MSE is
the floor any learned model can reach on data from the system.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LinearGaussianSystem:
    """Matrices of the system in the module doc (x: n, u: m, y: p dimensions)."""

    A: np.ndarray  # (n, n)
    B: np.ndarray  # (n, m)
    C: np.ndarray  # (p, n)
    Q: np.ndarray  # (n, n) process noise covariance
    R: np.ndarray  # (p, p) measurement noise covariance

    def simulate(self, x0: np.ndarray, u: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """States (T+1, n) and observations (T+1, p) from x0 under actions u (T, m)."""
        n, p = self.A.shape[0], self.C.shape[0]
        xs = np.empty((len(u) + 1, n))
        xs[0] = x0
        for t, ut in enumerate(u):
            w = rng.multivariate_normal(np.zeros(n), self.Q)
            xs[t + 1] = self.A @ xs[t] + self.B @ ut + w
        ys = xs @ self.C.T + rng.multivariate_normal(np.zeros(p), self.R, size=len(xs))
        return xs, ys


def kalman_update(sys: LinearGaussianSystem, m: np.ndarray, P: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Measurement update of the prior N(m, P) with y (batched over leading axes of m, y):

        S = C P C^T + R,  K = P C^T S^-1,  m' = m + K (y - C m),  P' = (I - K C) P
    (P' in Joseph form, (I - KC) P (I - KC)^T + K R K^T, for symmetry)."""
    C, R = sys.C, sys.R
    S = C @ P @ C.T + R
    K = np.linalg.solve(S, C @ P).T  # P C^T S^-1 (P, S symmetric)
    m = m + (y - m @ C.T) @ K.T
    IKC = np.eye(P.shape[-1]) - K @ C
    P = IKC @ P @ IKC.T + K @ R @ K.T
    return m, P


def kalman_time_update(sys: LinearGaussianSystem, m: np.ndarray, P: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Time update: m' = A m + B u,  P' = A P A^T + Q."""
    return m @ sys.A.T + u @ sys.B.T, sys.A @ P @ sys.A.T + sys.Q


def kalman_filter(
    sys: LinearGaussianSystem, y: np.ndarray, u: np.ndarray, m0: np.ndarray, P0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Filtered means (..., T, n) and covariances (T, n, n) of x_t given y_{0:t}, u_{0:t-1}.

    y: (..., T, p) observations; u: (..., T-1 or more, m) actions (u[..., t] after y[..., t]);
    m0: (n,) or (..., n), P0: (n, n) prior of x_0. The covariances do not depend on the
    data, so one sequence of them serves the whole batch."""
    T = y.shape[-2]
    m = np.broadcast_to(m0, y.shape[:-2] + (sys.A.shape[0],)).astype(float)
    P = np.asarray(P0, float)
    means, covs = [], []
    for t in range(T):
        if t > 0:
            m, P = kalman_time_update(sys, m, P, u[..., t - 1, :])
        m, P = kalman_update(sys, m, P, y[..., t, :])
        means.append(m)
        covs.append(P)
    return np.stack(means, -2), np.stack(covs)


def kalman_predict(
    sys: LinearGaussianSystem, m: np.ndarray, P: np.ndarray, u: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """k-step open-loop prediction from the filtered N(m, P) at time t under u_{t..t+H-1}
    (u: (..., H, m)): means (..., H, p) and covariances (H, p, p) of y_{t+1..t+H}:

        m_{t+k} = A m_{t+k-1} + B u_{t+k-1},  P_{t+k} = A P_{t+k-1} A^T + Q,
        E[y_{t+k}] = C m_{t+k},  Cov[y_{t+k}] = C P_{t+k} C^T + R."""
    means, covs = [], []
    for h in range(u.shape[-2]):
        m, P = kalman_time_update(sys, m, P, u[..., h, :])
        means.append(m @ sys.C.T)
        covs.append(sys.C @ P @ sys.C.T + sys.R)
    return np.stack(means, -2), np.stack(covs)
