"""Empowerment of a discrete forward model: the channel capacity of the T-step channel
``p(s_{T+1} | s, a_{1:T})`` (eq. 4.5), computed by Blahut-Arimoto (Arimoto 1972, Blahut 1972).

Everything is batched: ``blahut_arimoto`` solves a stack of channels at once (each problem
stops at its own iteration, so a batch gives the same numbers as solving one at a time) and
``t_step_channels`` builds the channels of many candidate models that differ from a base
predictive in a few rows (the "try an action, update a copy of the model" of Algorithm 2)
without copying the model; ``candidate_empowerment`` does both, in one compiled call where the
native library is built. Natural logarithms (nats) throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lssm_cli.explore import native as _native

BA_TOL = 1e-6
"""Stop when the capacity estimate changes by less than this between iterations (A.3.3)."""
BA_MAX_ITER = 1000
"""... or after this many iterations, whichever comes first (A.3.3)."""

_TINY = 1e-300


@dataclass
class BAResult:
    """Blahut-Arimoto solutions of a batch of channels.

    Attributes:
        capacity: (...) channel capacity estimates in nats, I(q) at the last iteration.
        source: (..., N) the capacity-achieving input distributions q (for empowerment:
            the source distribution omega(a_{1:T} | s) over action sequences).
        iterations: (...) Blahut-Arimoto updates done for each problem.
    """

    capacity: np.ndarray
    source: np.ndarray
    iterations: np.ndarray


def _start(init, batch: tuple[int, ...], n: int) -> np.ndarray:
    """Blahut-Arimoto's start distributions (*batch, n), C-contiguous and writable: uniform
    (the thesis's) or ``init`` normalised (a warm start)."""
    if init is None:
        return np.full((*batch, n), 1.0 / n)
    q = np.array(np.broadcast_to(init, (*batch, n)), dtype=np.float64, order="C")
    q /= q.sum(-1, keepdims=True)
    return q


def blahut_arimoto(
    channel, tol: float = BA_TOL, max_iter: int = BA_MAX_ITER, init=None, native: bool = True
) -> BAResult:
    """Capacity of discrete memoryless channels ``p(y | x)``, by default from the uniform input.

    Iterates ``D_i = KL(p(. | x_i) || r)``, ``r = q p``, ``q_i <- q_i exp(D_i) / Z``; the
    estimate after k updates is ``I(q_k) = sum_i q_i D_i``. A problem stops once
    ``|I(q_k) - I(q_{k-1})| < tol`` or at ``k = max_iter``.

    Args:
        channel: (..., N, M) rows are the output distributions of the N inputs.
        tol, max_iter: the stopping rule (defaults: appendix A.3.3).
        init: optional (..., N) positive input distributions to start from (a warm start;
            the result then differs from the uniform start by up to the error the stopping
            rule leaves).
        native: run the iterations in the compiled loop (``blahut_arimoto.cpp``; the same
            iterations, values equal to this numpy loop's to rounding) where it is built.

    Returns:
        BAResult with capacity (...), source (..., N), iterations (...).
    """
    c = np.asarray(channel, dtype=np.float64)
    if c.ndim < 2:
        raise ValueError(f"channel must have shape (..., N, M), got {c.shape}")
    batch, (n, m) = c.shape[:-2], c.shape[-2:]
    c = c.reshape(-1, n, m)
    b = len(c)
    capacity = np.empty(b)
    source = np.empty((b, n))
    iterations = np.zeros(b, dtype=np.int64)
    if b == 0:
        return BAResult(capacity.reshape(batch), source.reshape(*batch, n), iterations.reshape(batch))
    q = _start(init, batch, n).reshape(b, n)
    kernel = _native.kernel() if native and max_iter >= 1 else None
    if kernel is not None:
        kernel(np.ascontiguousarray(c), b, n, m, tol, max_iter, q, capacity, iterations)
        return BAResult(capacity.reshape(batch), q.reshape(*batch, n), iterations.reshape(batch))
    positive = bool((c > 0).all())
    neg_h = (c * np.log(np.where(c > 0, c, 1.0))).sum(-1)  # (B, N), 0 ln 0 = 0
    active = np.arange(b)
    ca, nha = c, neg_h
    prev = None
    for it in range(max_iter + 1):
        logr = np.matmul(q[:, None, :], ca)  # (b, 1, M) output marginal r
        if not positive:  # r_j can only vanish where a column has zeros
            np.maximum(logr, _TINY, out=logr)
        np.log(logr, out=logr)
        d = np.matmul(ca, logr.transpose(0, 2, 1))[:, :, 0]  # (b, N)
        np.subtract(nha, d, out=d)  # D_i = KL(p(. | x_i) || r) >= 0
        est = np.matmul(q[:, None, :], d[:, :, None])[:, 0, 0]
        if prev is not None:
            done = np.abs(est - prev) < tol
            if it == max_iter:
                done[:] = True
            if done.any():
                idx = active[done]
                capacity[idx], source[idx], iterations[idx] = est[done], q[done], it
                keep = ~done
                if not keep.any():
                    break
                active, ca, nha, q, d, est = active[keep], ca[keep], nha[keep], q[keep], d[keep], est[keep]
        prev = est
        # r >= q_i p(. | x_i) gives D_i <= -ln q_i, so q_i exp(D_i) <= 1 never overflows
        np.exp(d, out=d)
        q = q * d
        q /= q.sum(-1, keepdims=True)
    return BAResult(capacity.reshape(batch), source.reshape(*batch, n), iterations.reshape(batch))


def t_step_channels(
    predictive: np.ndarray,
    states,
    horizon: int,
    rows: np.ndarray | None = None,
    new_rows: np.ndarray | None = None,
) -> np.ndarray:
    """T-step channels ``p(s_{T+1} | s, a_{1:T})`` of K candidate models.

    Candidate k is ``predictive`` with the rows ``(s, a) = rows[k, j]`` replaced by
    ``new_rows[k, j]`` (a copy of the model, updated). Action sequences are in lexicographic
    order (a_1 most significant): sequence index ``sum_t a_t A^(T-t)``. The channel of each
    candidate is ``P[s]`` followed by T-1 products with its own (S, A S) transition matrix,
    the arithmetic of building each model on its own, so results do not depend on batching.

    Args:
        predictive: (S, A, S) base model ``p(s' | s, a)``.
        states: start state of each candidate, (K,) or a scalar (then K is taken from rows,
            or 1 without rows).
        horizon: T >= 1.
        rows: (K, J, 2) int ``(state, action)`` of the replaced rows; ``-1`` entries are
            padding. A pair repeated within a candidate must have the same new row.
        new_rows: (K, J, S) the replacing rows.

    Returns:
        (K, A^T, S) channels.
    """
    p = np.asarray(predictive, dtype=np.float64)
    s_n, a_n, _ = p.shape
    k = len(rows) if rows is not None else np.size(states)
    states = np.broadcast_to(np.asarray(states, dtype=np.int64), (k,))
    out = np.empty((k, a_n**horizon, s_n))
    if rows is None or rows.shape[1] == 0:
        rows = np.full((k, 0, 2), -1, dtype=np.int64)
        new_rows = np.zeros((k, 0, s_n))
    rows = np.asarray(rows, dtype=np.int64)
    valid = rows[..., 0] >= 0
    chunk = max(1, 2_000_000 // (s_n * a_n * s_n))
    for lo in range(0, k, chunk):
        hi = min(lo + chunk, k)
        pk = np.repeat(p[None], hi - lo, axis=0)  # (k', S, A, S) explicit candidate models
        kk, jj = np.nonzero(valid[lo:hi])
        pk[kk, rows[lo:hi][kk, jj, 0], rows[lo:hi][kk, jj, 1]] = new_rows[lo:hi][kk, jj]
        chan = pk[np.arange(hi - lo), states[lo:hi]]  # (k', A, S)
        flat = pk.reshape(hi - lo, s_n, a_n * s_n)
        for _ in range(1, horizon):
            chan = np.matmul(chan, flat).reshape(hi - lo, -1, s_n)
        out[lo:hi] = chan
    return out


def _candidates(predictive, states, rows, new_rows, horizon):
    """(K,) states, (K, J, 2) rows, (K, J, S) new rows as t_step_channels reads them, checked
    (the compiled step indexes with them unchecked): negative states count from the end as
    numpy's indexing does; anything out of range raises."""
    s_n, a_n = predictive.shape[:2]
    if int(horizon) < 1:
        raise ValueError(f"horizon must be at least 1, got {horizon}")
    k = len(rows) if rows is not None else np.size(states)
    states = np.asarray(states, dtype=np.int64)
    states = np.ascontiguousarray(np.broadcast_to(np.where(states < 0, states + s_n, states), (k,)))
    if np.any((states < 0) | (states >= s_n)):
        raise IndexError(f"state index out of range for {s_n} states")
    if rows is None or np.shape(rows)[1] == 0:
        return states, np.full((k, 0, 2), -1, dtype=np.int64), np.zeros((k, 0, s_n))
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    if new_rows is None or rows.ndim != 3 or rows.shape[2] != 2 or np.shape(new_rows) != (k, rows.shape[1], s_n):
        raise ValueError(f"rows must be (K, J, 2) with new_rows (K, J, {s_n}); got {rows.shape} and {np.shape(new_rows)}")
    used = rows[..., 0] >= 0
    if np.any((rows[..., 0][used] >= s_n) | (rows[..., 1][used] < 0) | (rows[..., 1][used] >= a_n)):
        raise IndexError(f"a replaced row's (state, action) is out of range for {s_n} states and {a_n} actions")
    return states, rows, np.ascontiguousarray(new_rows, dtype=np.float64)


def candidate_empowerment(
    predictive: np.ndarray,
    states,
    horizon: int,
    rows: np.ndarray | None = None,
    new_rows: np.ndarray | None = None,
    tol: float = BA_TOL,
    max_iter: int = BA_MAX_ITER,
    init=None,
    native: bool = True,
) -> BAResult:
    """E^T of K candidate models (eq. 4.5): ``blahut_arimoto(t_step_channels(...))``.

    The arguments are those of the two functions. With ``native`` (and the library built) one
    compiled call builds each candidate's channel and solves it, with no (K, A^T, S) array in
    between; the values equal the numpy composition's to rounding (about 1e-15).

    Returns:
        BAResult with capacity (K,), source (K, A^T), iterations (K,).
    """
    p = np.ascontiguousarray(predictive, dtype=np.float64)
    s_n, a_n, _ = p.shape
    st, rw, nr = _candidates(p, states, rows, new_rows, horizon)
    fn = _native.raw_empowerment() if native and max_iter >= 1 else None
    if fn is None:
        return blahut_arimoto(t_step_channels(p, st, horizon, rw, nr), tol, max_iter, init=init, native=native)
    k, n = len(st), a_n**horizon
    q = _start(init, (k,), n)
    capacity, iterations = np.empty(k), np.zeros(k, dtype=np.int64)
    if k:  # every array is C-contiguous float64 / int64 here (_candidates, _start), so addresses suffice
        fn(p.ctypes.data, s_n, a_n, horizon, st.ctypes.data, k, rw.ctypes.data, rw.shape[1], nr.ctypes.data, tol,
           max_iter, q.ctypes.data, capacity.ctypes.data, iterations.ctypes.data)
    return BAResult(capacity, q, iterations)


def empowerment(predictive: np.ndarray, states, horizon: int, tol: float = BA_TOL, max_iter: int = BA_MAX_ITER) -> np.ndarray:
    """Empowerment E^T(s) (eq. 4.5) of each state in ``states`` under ``predictive``, in nats."""
    scalar = np.ndim(states) == 0
    cap = candidate_empowerment(predictive, np.atleast_1d(states), horizon, tol=tol, max_iter=max_iter).capacity
    return cap[0] if scalar else cap


def empowerment_map(predictive: np.ndarray, horizon: int, tol: float = BA_TOL, max_iter: int = BA_MAX_ITER) -> np.ndarray:
    """(S,) empowerment of every state (the "empowerment landscape")."""
    s_n = np.asarray(predictive).shape[0]
    out = np.empty(s_n)
    chunk = max(1, 2_000_000 // (np.asarray(predictive).shape[1] ** horizon * s_n))
    for i in range(0, s_n, chunk):
        out[i : i + chunk] = empowerment(predictive, np.arange(i, min(i + chunk, s_n)), horizon, tol, max_iter)
    return out
