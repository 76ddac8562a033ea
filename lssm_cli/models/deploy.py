"""The online filter a policy runs in an environment: fast for an SLDS-DVBF, the model's
own ``filter_step`` otherwise (``online_filter``).

``SLDSDVBF.filter_step`` at batch 1 spends almost all of its time in per-call overhead of
small torch ops (about 340 us per step for the small preset on one CPU core). ``FastFilter``
computes the same noise-free steady-state step (``filter_step(..., sample=False)`` for
t >= init_steps, forward q_meas(s) LSTM) with numpy on weights copied once into a few
contiguous, pre-transposed and pre-combined matrices:

* every linear map of the previous belief and of the newest inputs (LSTM gates from the
  q_meas(z) features, u_{t-1} and h_{t-1}; the q_meas(z) output layer; all M base systems
  A_i z + B_i u (eq. 2.4); the first layer of the switching transition g(z, s, u)) is one
  matrix-vector product with the joint vector ``[feats, h, y, z, s, u, 1]``;
* biases ride on a trailing 1 of every input buffer, residual connections on an identity
  block, the LSTM's sigmoids on one tanh (sigma(a) = (1 + tanh(a / 2)) / 2, the 1/2 folded
  into the weights), the Concrete posterior temperature and signs into the weights;
* all intermediate results live in preallocated buffers, written with ``out=``.

A step is then about 45 numpy calls on arrays of a few dozen entries. The first
``init_steps`` observations (the buffer phase of q(h | x_{1:k}, u_{1:k-1})) are delegated to
the torch model, whose belief is then taken over.

Usage::

    model, _ = load_model("model.pt")
    filt = online_filter(model)          # FastFilter, or ReferenceFilter for an RSSM / LSTM
    filt.reset()
    state = filt.step(None, x0)          # [z, s] after the first observation
    state = filt.step(u0, x1)            # u0: the action applied after observing x0

Three filter steps exist, one per purpose: the reference recursion (``SLDSDVBF.fuse_step``
in ``filter`` / ``filter_step``), the fused batched loops of training and batched filtering
(``slds_fused``), and this runtime one; the tests hold them equal.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable

import numpy as np
import torch

from lssm_cli.errors import UsageError
from lssm_cli.models.base import Belief, LatentModel
from lssm_cli.models.slds import MIN_VAR, SLDSDVBF


def filter_latency(fn: Callable[[], object], n: int, repeats: int = 5) -> float:
    """Seconds per call of ``fn()``: the best over ``repeats`` runs of ``n`` calls (the best
    run is the one least disturbed by other load on the machine)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


class _Layout:
    """Offsets of named segments in one flat buffer."""

    def __init__(self, *parts: tuple[str, int]):
        self.slices: dict[str, slice] = {}
        start = 0
        for name, size in parts:
            self.slices[name] = slice(start, start + size)
            start += size
        self.size = start

    def __getitem__(self, name: str) -> slice:
        return self.slices[name]

    def span(self, first: str, last: str) -> slice:
        return slice(self.slices[first].start, self.slices[last].stop)


class _ResBlocks:
    """Residual blocks ``y = a + W2 relu(W1 relu(a))`` evaluated in preallocated buffers.

    Block k works in ``pre[k] = [a_k, h1_k, 1]`` and ``act[k] = [relu(a_k), 1]``; fc1 is
    ``[W1^T; b1]`` and fc2 with the skip connection ``[I; W2^T; b2]``, so each block is two
    products and two ReLUs. The caller writes the input into ``first_input`` and passes the
    output buffer to ``run``."""

    def __init__(self, blocks: list, width: int, dtype):
        eye = np.eye(width)
        self.w1 = [np.ascontiguousarray(np.vstack([_np(b.fc1.weight).T, _np(b.fc1.bias)]), dtype) for b in blocks]
        self.w2 = [np.ascontiguousarray(np.vstack([eye, _np(b.fc2.weight).T, _np(b.fc2.bias)]), dtype) for b in blocks]
        self.pre = [np.zeros(2 * width + 1, dtype) for _ in blocks]
        self.act = [np.zeros(width + 1, dtype) for _ in blocks]
        for buf in self.pre + self.act:
            buf[-1] = 1.0
        self.width = width
        self.zero = np.zeros((), dtype)

    def input_view(self, k: int = 0) -> np.ndarray:
        return self.pre[k][: self.width]

    def run(self, out: np.ndarray) -> None:
        """``out`` = blocks(a_0), with a_0 already in ``input_view(0)`` (no final ReLU)."""
        w, n = self.width, len(self.w1)
        for k in range(n):
            pre, act = self.pre[k], self.act[k]
            np.maximum(pre[:w], self.zero, out=act[:w])
            h1 = pre[w : 2 * w]
            np.dot(act, self.w1[k], out=h1)
            np.maximum(h1, self.zero, out=h1)
            np.dot(pre, self.w2[k], out=self.pre[k + 1][:w] if k + 1 < n else out)


def _affine(net: torch.nn.Linear, rows: list[tuple[int, int]], n_in: int, cols=None, scale=None) -> np.ndarray:
    """``[W^T; b]`` of a linear layer placed into a (n_in, out) matrix: input block j of the
    layer (``rows[j] = (row_offset, width)``, in input order) goes to rows
    ``row_offset..+width``, the bias to the last row (the trailing 1). ``cols`` reorders the
    outputs; ``scale`` multiplies them (after reordering)."""
    w, b = _np(net.weight).T, _np(net.bias)
    if cols is not None:
        w, b = w[:, cols], b[cols]
    out = np.zeros((n_in, w.shape[1]))
    start = 0
    for offset, width in rows:
        out[offset : offset + width] = w[start : start + width]
        start += width
    assert start == w.shape[0], "row blocks must cover the layer's inputs"
    out[-1] = b
    if scale is not None:
        out *= scale
    return out


class FastFilter:
    """Noise-free online filter of an ``SLDSDVBF`` at batch 1, in numpy.

    Equals ``model.filter_step(belief, u_prev, x, sample=False)`` step by step (and so the
    states of ``model.filter(x, u, sample=False)``). It is a snapshot: the weights, and for
    Concrete switching the posterior temperature at the model's ``train_step``, are copied at
    construction; build a new one after training further. Not thread-safe (one filter per
    control loop).

    Buffers (one flat vector each, views named in ``_Layout``):
        v: ``[feats (H), h (L), y (H), z (Z), s (S), u (A), 1]`` - q_meas(z) features of x_t,
           LSTM output, the switching network's last hidden layer, the belief [z, s] and
           the last action; the input of every combined product.
        r: ``[c (L) | g, f, i, o (4L) | z_meas raw (2Z) | A_i z + B_i u (M Z) | pre_s (H),
           h1_s (H), 1]``, the output of the joint product ``v @ w_joint`` plus the LSTM cell
           in front (so that [f, i] * [c, g] is one product) and the switching network's
           residual block behind.
        sw: the switching read-out ``v[h:] @ w_switch``: Gaussian ``[m_meas, v_meas raw,
            v_prior raw, m_prior]`` of s_t, Concrete ``[alpha_meas / tau, -gate, g / tau]``.
    """

    def __init__(self, model: SLDSDVBF, dtype=np.float64):
        if not isinstance(model, SLDSDVBF):
            raise UsageError(f"FastFilter needs an SLDS-DVBF, got {type(model).__name__}")
        p = model.params
        if p.s_meas != "forward":
            raise UsageError("online filtering needs s_meas='forward' (a backward LSTM sees the future)")
        self.model = copy.deepcopy(model).cpu().eval()  # the buffer phase runs the torch model
        self.dtype = np.dtype(dtype)
        self.concrete, self.mixing = model.concrete, p.mixing
        self.k = p.init_steps
        O, A, H, L, Z, S, M = model.obs_dim, model.act_dim, p.hidden, p.lstm_hidden, model.z_dim, model.s_dim, model.m
        self.dims = dict(obs=O, act=A, hidden=H, lstm=L, z=Z, s=S, m=M)
        with torch.no_grad():
            self._build(model, O, A, H, L, Z, S, M)
        self.reset()

    @classmethod
    def from_model(cls, model: SLDSDVBF, dtype=np.float64) -> "FastFilter":
        """A filter for ``model`` (typically ``load_model(path)[0]``)."""
        return cls(model, dtype)

    # -- construction ------------------------------------------------------------------
    def _build(self, model: SLDSDVBF, O, A, H, L, Z, S, M) -> None:
        dt = self.dtype
        vl = _Layout(("feats", H), ("h", L), ("y", H), ("z", Z), ("s", S), ("u", A), ("one", 1))
        rl = _Layout(("c", L), ("gates", 4 * L), ("zraw", 2 * Z), ("each", M * Z), ("pre_s", H), ("h1_s", H), ("one", 1))
        self._vl, self._rl = vl, rl
        row = lambda name: (vl[name].start, vl[name].stop - vl[name].start)  # noqa: E731

        # q_meas(z) features: linear in, residual blocks, ReLU (ResMLP.features)
        q = model.q_meas
        self.w_x = np.ascontiguousarray(np.vstack([_np(q.inp.weight).T, _np(q.inp.bias)]), dt)
        self.x_blocks = _ResBlocks(list(q.blocks), H, dt)

        # the joint product v @ w_joint -> r[gates : pre_s]
        n_v = vl.size
        lstm = model.s_lstm
        w_ih, w_hh = _np(lstm.weight_ih_l0), _np(lstm.weight_hh_l0)
        bias = _np(lstm.bias_ih_l0) + _np(lstm.bias_hh_l0)
        order = np.concatenate([np.arange(2 * L, 3 * L), np.arange(L, 2 * L), np.arange(0, L), np.arange(3 * L, 4 * L)])
        half = np.r_[np.ones(L), np.full(3 * L, 0.5)]  # g keeps tanh(a); f, i, o get tanh(a / 2)
        gates = np.zeros((n_v, 4 * L))
        gates[vl["feats"]] = w_ih[:, :H].T[:, order]
        gates[vl["u"]] = w_ih[:, H:].T[:, order]
        gates[vl["h"]] = w_hh.T[:, order]
        gates[-1] = bias[order]
        gates *= half
        zraw = _affine(q.out, [row("feats")], n_v)
        w_sys, _ = model.system_weights()  # (Z + A, M Z): [A_i | B_i] of all systems (eq. 2.4)
        each = np.zeros((n_v, M * Z))
        each[vl["z"]], each[vl["u"]] = _np(w_sys)[:Z], _np(w_sys)[Z:]
        pre_s = _affine(model.s_trans.inp, [row("z"), row("s"), row("u")], n_v)
        self.w_joint = np.ascontiguousarray(np.hstack([gates, zraw, each, pre_s]), dt)
        self.q_inf = np.ascontiguousarray(np.exp(_np(model.log_q_inf)), dt)  # Q_inf,i (M, Z)

        # switching network g(z, s, u) (or s_first(z, u) at t = 1) after its first layer, and
        # the read-out of q_meas(s) from the LSTM output, as one product v[h:] @ w_switch
        t_post = model.temperatures()[1]
        self.s_blocks = _ResBlocks(list(model.s_trans.blocks), H, dt)
        self.first_blocks = _ResBlocks(list(model.s_first.blocks), H, dt)
        self.w_first_in = np.ascontiguousarray(
            _affine(model.s_first.inp, [(0, Z), (Z + S, A)], Z + S + A + 1), dt)  # rows of v[z:]
        n_sw = n_v - H
        h_row, y_row = (vl["h"].start - H, L), (vl["y"].start - H, H)
        if self.concrete:  # [a_meas / tau, -gate], [g / tau]
            meas = _affine(model.s_meas_head, [h_row], n_sw, scale=np.r_[np.full(M, 1 / t_post), -np.ones(M)])
            w_prior = lambda net: _affine(net.out, [y_row], n_sw, scale=1 / t_post)  # noqa: E731
        else:  # [m_meas, v_meas raw], [v_prior raw, m_prior]
            meas = _affine(model.s_meas_head, [h_row], n_sw)
            swap = np.r_[np.arange(S, 2 * S), np.arange(0, S)]
            w_prior = lambda net: _affine(net.out, [y_row], n_sw, cols=swap)  # noqa: E731
        self.w_switch = np.ascontiguousarray(np.hstack([meas, w_prior(model.s_trans)]), dt)
        self.w_switch_first = np.ascontiguousarray(np.hstack([meas, w_prior(model.s_first)]), dt)
        if not self.concrete:  # eq. 2.6 from [s, u, 1]; sigmoid: negated for exp(-a)
            self.w_mix = np.ascontiguousarray(
                _affine(model.mix, [(0, S)], S + A + 1, scale=-1.0 if self.mixing == "sigmoid" else None), dt)

        # buffers and their views (created once: slicing costs as much as a small op) and
        # 0-d constants (a Python float operand costs a conversion per call)
        self.zero, self.one, self.half, self.min_var = (np.array(c, dt) for c in (0.0, 1.0, 0.5, MIN_VAR))
        self.v = np.zeros(n_v, dt)
        self.r = np.zeros(rl.size, dt)
        self.r[-1] = 1.0
        self.sw = np.zeros(self.w_switch.shape[1], dt)
        self.x_in = np.zeros(O + 1, dt)
        self.x_in[-1] = 1.0
        v, r = self.v, self.r
        self.v_feats, self.v_h, self.v_y = v[vl["feats"]], v[vl["h"]], v[vl["y"]]
        self.v_z, self.v_s, self.v_u = v[vl["z"]], v[vl["s"]], v[vl["u"]]
        self.v_one = v[vl["one"]]
        self.v_one[:] = 1.0
        self.v_from_h, self.v_from_z, self.v_from_s = v[vl["h"].start :], v[vl["z"].start :], v[vl["s"].start :]
        self.v_state = v[vl.span("z", "s")]
        g0 = rl["gates"].start
        self.r_joint = r[g0 : rl["pre_s"].stop]
        self.r_c, self.r_cg, self.r_fi = r[rl["c"]], r[0 : 2 * L], r[g0 + L : g0 + 3 * L]
        self.r_gates, self.r_fio, self.r_o = r[rl["gates"]], r[g0 + L : g0 + 4 * L], r[g0 + 3 * L : g0 + 4 * L]
        zr = rl["zraw"].start
        self.z_meas_mean, self.z_meas_var = r[zr : zr + Z], r[zr + Z : zr + 2 * Z]
        self.each = r[rl["each"]].reshape(M, Z)
        self.pre_s = r[rl["pre_s"]]
        self.s_pre = r[rl.span("pre_s", "one")]  # [pre_s, h1_s, 1]
        # the switching blocks work in r's tail instead of their own first buffer
        for blocks in (self.s_blocks, self.first_blocks):
            if blocks.pre:
                blocks.pre[0] = self.s_pre
        self.fc = np.zeros(2 * L, dt)  # [f c, i g]
        self.tanh_c = np.zeros(L, dt)
        sw = self.sw
        if self.concrete:
            self.sw_a, self.sw_gate, self.sw_prior = sw[:M], sw[M : 2 * M], sw[2 * M :]
        else:
            self.sw_m_meas, self.sw_var, self.sw_v_meas = sw[:S], sw[S : 3 * S], sw[S : 2 * S]
            self.sw_v_prior, self.sw_m_prior = sw[2 * S : 3 * S], sw[3 * S :]
            self.logits = np.zeros(M, dt)
        self.alpha = self.v_s if self.concrete else np.zeros(M, dt)
        self.mean, self.var_inf = np.zeros(Z, dt), np.zeros(Z, dt)
        self.tmp_s, self.tmp_s2 = np.zeros(S, dt), np.zeros(S, dt)
        self.tmp_z, self.tmp_z2 = np.zeros(Z, dt), np.zeros(Z, dt)

    # -- the online interface ----------------------------------------------------------
    def reset(self) -> None:
        """Forget the episode: the next ``step`` is the first observation."""
        self.t = 0
        self._belief: Belief | None = self.model.initial_belief(1)

    @property
    def posterior_std(self) -> np.ndarray | None:
        """Standard deviations of q(z_t) and (Gaussian switching) q(s_t) after the last step,
        NaN for Concrete s, as ``Belief.std``; None in the buffer phase. The fused posterior
        variance is v_meas v / (v_meas + v) = v_meas k with the gain k of the last step."""
        if self.t <= self.k:  # no step has run here yet (the buffer phase and its handover)
            return None
        z_std = np.sqrt(self.z_meas_var * self.tmp_z2)
        s_std = np.full(self.dims["s"], np.nan, self.dtype) if self.concrete else np.sqrt(self.sw_v_meas * self.tmp_s2)
        return np.concatenate([z_std, s_std])

    @property
    def state(self) -> np.ndarray:
        """The current state [z, s] (zeros before the first step)."""
        if self._belief is not None:
            return self._belief.state[0].numpy().astype(self.dtype)
        return self.v_state.copy()

    def step(self, u_prev, x) -> np.ndarray:
        """Consume observation x_t (obs_dim,) after action u_{t-1} (act_dim,; ignored, may be
        None, at t = 0) and return the new state [z_t, s_t] (state_dim,), a new array."""
        if self.t < self.k:
            return self._buffer_step(u_prev, x)
        try:
            if u_prev is None:  # numpy would store None as NaN
                raise TypeError
            self.x_in[:-1] = x
            self.v_u[:] = u_prev
        except (ValueError, TypeError):
            raise UsageError(f"step needs u_prev ({self.dims['act']} values) and x ({self.dims['obs']} values) after t = 0") from None
        self._features()
        np.dot(self.v, self.w_joint, out=self.r_joint)
        self._lstm()
        first = self.t == 1
        self._switch_prior(first)
        self._s_posterior()
        self._z_posterior()
        self.t += 1
        return self.v_state.copy()

    # -- the steps of one filter step ----------------------------------------------------
    def _buffer_step(self, u_prev, x) -> np.ndarray:
        """t < init_steps: the torch model buffers x_{1:k} for q(h | x_{1:k}, u_{1:k-1});
        its state is provisional until t = k - 1, then this filter takes over its belief."""
        m = self.model
        x_t = torch.as_tensor(np.asarray(x, np.float32)).view(1, m.obs_dim)
        u_t = torch.zeros(1, m.act_dim) if u_prev is None else torch.as_tensor(np.asarray(u_prev, np.float32)).view(1, m.act_dim)
        with torch.inference_mode():
            self._belief = m.filter_step(self._belief, u_t, x_t, sample=False)
        self.t = self._belief.t
        state = self._belief.state[0].numpy().astype(self.dtype)
        if self.t == self.k:  # steady state from now on: the belief moves into the buffers
            h, c = self._belief.memory
            self.v_state[:] = state
            self.v_h[:] = h.reshape(-1).numpy()
            self.r_c[:] = c.reshape(-1).numpy()
            self._belief = None
        return state

    def _features(self) -> None:
        """The last hidden layer of q_meas(z | x_t) (``ResMLP.features``) into v[feats]."""
        blocks = self.x_blocks
        if blocks.pre:
            np.dot(self.x_in, self.w_x, out=blocks.input_view())
            blocks.run(self.v_feats)
        else:
            np.dot(self.x_in, self.w_x, out=self.v_feats)
        np.maximum(self.v_feats, self.zero, out=self.v_feats)

    def _lstm(self) -> None:
        """q_meas(s) LSTM cell on [feats, u_{t-1}]: gates (pre-activations from the joint
        product, f, i, o halved) -> c_t = f c + i g, h_t = o tanh(c_t) into v[h]; also the
        q_meas(z) variance softplus(raw) + MIN_VAR."""
        np.tanh(self.r_gates, out=self.r_gates)
        fio = self.r_fio
        fio *= self.half
        fio += self.half  # sigma(a) = (1 + tanh(a / 2)) / 2
        np.multiply(self.r_fi, self.r_cg, out=self.fc)
        np.add(self.fc[: len(self.r_c)], self.fc[len(self.r_c) :], out=self.r_c)
        np.tanh(self.r_c, out=self.tanh_c)
        np.multiply(self.r_o, self.tanh_c, out=self.v_h)
        zv = self.z_meas_var
        np.logaddexp(self.zero, zv, out=zv)  # softplus
        zv += self.min_var

    def _switch_prior(self, first: bool) -> None:
        """The switching transition g(z_{t-1}, s_{t-1}, u_{t-1}) (first step:
        s_first(z_1, u_1)) up to its last hidden layer, into v[y], then the switching
        read-out ``sw`` (q_meas(s) head of h_t and g's output layer)."""
        pre = self.pre_s
        if first:
            np.dot(self.v_from_z, self.w_first_in, out=pre)
            blocks, w_switch = self.first_blocks, self.w_switch_first
        else:
            blocks, w_switch = self.s_blocks, self.w_switch
        if blocks.pre:
            blocks.run(self.v_y)
        else:
            self.v_y[:] = pre
        np.maximum(self.v_y, self.zero, out=self.v_y)
        np.dot(self.v_from_h, w_switch, out=self.sw)

    def _s_posterior(self) -> None:
        """s_t into v[s] and the mixing coefficients alpha (B, M).

        Concrete (eq. 2.5): s_t = softmax((gamma alpha_trans + (1 - gamma) alpha_meas) /
        tau_post), gamma = sigmoid(gate), alpha = s_t. Gaussian: fusion of q_meas(s_t) and
        the prior N(m_p, v_p), s_t = m_p + (m_meas - m_p) v_p / (v_meas + v_p); alpha =
        softmax(W s_t + b) (eq. 2.6) or sigmoid (A.1.3)."""
        if self.concrete:
            gate, tmp = self.sw_gate, self.tmp_s
            np.exp(gate, out=gate)
            gate += self.one
            np.reciprocal(gate, out=gate)  # gamma
            np.subtract(self.sw_prior, self.sw_a, out=tmp)
            tmp *= gate
            tmp += self.sw_a
            _softmax(tmp, self.v_s)
            return
        var = self.sw_var
        np.logaddexp(self.zero, var, out=var)  # softplus
        var += self.min_var
        d, k = self.tmp_s, self.tmp_s2
        np.subtract(self.sw_m_meas, self.sw_m_prior, out=d)
        np.add(self.sw_v_meas, self.sw_v_prior, out=k)
        np.divide(self.sw_v_prior, k, out=k)
        d *= k
        np.add(self.sw_m_prior, d, out=self.v_s)
        np.dot(self.v_from_s, self.w_mix, out=self.logits)
        if self.mixing == "softmax":
            _softmax(self.logits, self.alpha)
        else:  # 1 / (1 + exp(-a)), the weights negated
            np.exp(self.logits, out=self.alpha)
            self.alpha += self.one
            np.reciprocal(self.alpha, out=self.alpha)

    def _z_posterior(self) -> None:
        """Transition mean A(s_t) z_{t-1} + B(s_t) u_{t-1} = sum_i alpha_i (A_i z + B_i u)
        and Q_inf(s_t) = sum_i alpha_i Q_inf,i (eq. 2.4); z_t into v[z] by fusion with
        q_meas(z_t | x_t): z_t = m + (m_meas - m) Q_inf / (v_meas + Q_inf)."""
        mean, var, d, k = self.mean, self.var_inf, self.tmp_z, self.tmp_z2
        np.dot(self.alpha, self.each, out=mean)
        np.dot(self.alpha, self.q_inf, out=var)
        np.subtract(self.z_meas_mean, mean, out=d)
        np.add(self.z_meas_var, var, out=k)
        np.divide(var, k, out=k)
        d *= k
        np.add(mean, d, out=self.v_z)


def _softmax(logits: np.ndarray, out: np.ndarray) -> None:
    np.subtract(logits, logits.max(), out=out)
    np.exp(out, out=out)
    out /= np.add.reduce(out)


class ReferenceFilter:
    """The model's own noise-free ``filter_step`` at batch 1 behind ``FastFilter``'s
    interface (``reset``, ``step(u_prev, x) -> state``, ``state``, ``posterior_std``): the
    online filter of the models ``FastFilter`` does not cover (RSSM, LSTM)."""

    def __init__(self, model: LatentModel):
        self.model = model.eval()
        self.reset()

    def reset(self) -> None:
        self._belief = self.model.initial_belief(1)

    @property
    def t(self) -> int:
        return self._belief.t

    @property
    def state(self) -> np.ndarray:
        return self._belief.state[0].numpy()

    @property
    def posterior_std(self) -> np.ndarray | None:
        return None if self._belief.std is None else self._belief.std[0].numpy()

    def step(self, u_prev, x) -> np.ndarray:
        m = self.model
        x_t = torch.as_tensor(np.asarray(x, np.float32)).view(1, m.obs_dim)
        u_t = torch.zeros(1, m.act_dim) if u_prev is None else torch.as_tensor(np.asarray(u_prev, np.float32)).view(1, m.act_dim)
        with torch.inference_mode():
            self._belief = m.filter_step(self._belief, u_t, x_t, sample=False)
        return self.state


def online_filter(model: LatentModel, fast: bool = True) -> FastFilter | ReferenceFilter:
    """The filter a policy acting in an environment runs: ``FastFilter`` for an SLDS-DVBF
    with a forward q_meas(s) (about 23 us a step instead of 280-320), ``ReferenceFilter``
    for every other model (RSSM, LSTM) or with ``fast=False``."""
    if fast and isinstance(model, SLDSDVBF) and model.params.s_meas == "forward":
        return FastFilter(model)
    return ReferenceFilter(model)
