"""The SLDS-DVBF filter recursion (steps t >= 3 of ``SLDSDVBF.fuse_step``) as one autograd
node with a hand-written backward.

Why: at the sizes that train fast on a CPU the recursion is a chain of ~30 small tensor ops
per step, and plain autograd records, saves and replays every one of them. Here the forward
runs without recording, and the backward walks back in time carrying only the recurrent
gradients (of z_{t-1} and s_{t-1}); every parameter gradient is one matmul over all steps at
the end. The two time loops run in C++ where it can be built (slds_fused.cpp via native.py;
the Python loops here are its reference and fallback). Same values and gradients as
autograd (tested against it and with ``torch.autograd.gradcheck``); with the C++ loops about
2x faster training at small widths, about 1.1-1.2x at the thesis sizes, where the matmuls
dominate (``benchmarks/models.py``).

Per step, from (z_{t-1}, s_{t-1}), the equations of ``SLDSDVBF.fuse_step``:
    pre   = g_u,t + z_{t-1} Wg_z + s_{t-1} Wg_s            (first layer of g(z, s, u))
    raw   = W_out relu(blocks(pre)) + b_out                  (prior parameters of s_t)
    s_t   Gaussian: fusion of N(raw[:S], softplus(raw[S:]) + eps) and q_meas(s_t), sampled;
          alpha = softmax or sigmoid(W_mix s_t + b_mix)       (eq. 2.6)
          Concrete: logits = a_meas + gamma (raw - a_meas)    (eq. 2.5), s_t = softmax((logits
          + Gumbel) / tau), alpha = s_t
    mean  = sum_i alpha_i [A_i | B_i] [z_{t-1}, u_{t-1}]     (eq. 2.4)
    z_t   = fusion of q_meas(z_t) and N(mean, alpha Q_inf), sampled   (section 2.3.2)
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from lssm_cli.models.native import fused_ops


class FusedConfig(NamedTuple):
    concrete: bool
    sigmoid: bool  # Gaussian switching: sigmoid mixing instead of softmax
    t_post: float  # Concrete posterior temperature
    z_dim: int
    s_dim: int
    m: int
    blocks: int  # residual blocks of the switching network
    min_var: float
    native: bool = True  # the C++ loops (slds_fused.cpp) where they can be built


def _mm_sum(a: Tensor, b: Tensor) -> Tensor:
    """sum_t a_t^T b_t for stacks (T, B, i) and (T, B, j): one (i, j) matmul."""
    return a.reshape(-1, a.shape[-1]).t() @ b.reshape(-1, b.shape[-1])


_relu_grad = torch.ops.aten.threshold_backward  # grad * (x > 0) in one op


FWD_IN = ("gu", "zpm", "zp", "sa", "sb", "ns", "nz")
FWD_W = ("wg_sz", "w_out_t", "b_out", "w_mix_t", "b_mix", "w_sys", "q_inf")  # then (w1_t, b1, w2_t, b2) per block
FWD_OUT = ("szu", "mq", "vq", "mean", "raw", "s1", "s2", "ptz", "cz", "pts", "cs", "alpha", "xf", "each", "xin", "h1")
GRADS = ("gz", "gs", "gmq", "gvq", "gmean", "galpha", "graw", "gs1", "gs2")
BWD_IN = (*GRADS, "vq", "cz", "mean", "ptz", "nz", "alpha", "each", "raw", "sa", "sb", "ns", "s2", "cs", "pts", "xf",
          "xin", "h1")
BWD_W = ("q_inf", "v_sys", "w_mix", "w_out", "wg_sz_t")  # then (w1, w2) per block
BWD_OUT = ("d_pre", "d_raw", "d_mean", "d_vt", "d_zpm", "d_zp", "d_sa", "d_sb", "d_la", "dxo", "dh1", "d_each", "dsz0")
MIN_CHUNK = 16  # batch rows per thread of the native loops


def _forward_loop(cfg: FusedConfig, ins: list[Tensor], w: list[Tensor], out: list[Tensor]) -> None:
    """The forward time loop in Python: the reference for, and fallback of, ``forward_loop``
    in slds_fused.cpp. Inputs ``FWD_IN`` (T, B, .), weights ``FWD_W``, outputs ``FWD_OUT``
    written in place: ``szu`` (T + 1, B, S + Z + U) holds [s_{t-1}, z_{t-1}, u_{t-1}] in row t
    (row 0 and the u columns filled by the caller), ``xf``, ``xin`` and ``h1`` (blocks, T, B,
    hidden) the activations after the ReLU; ``each``, ``xf``, ``xin`` and ``h1`` may hold one
    step only (T = 1) where no backward follows."""
    i_ = dict(zip(FWD_IN, ins))
    wg_sz, w_out_t, b_out, w_mix_t, b_mix, w_sys, q_inf, *bw = w
    o = dict(zip(FWD_OUT, out))
    sd, zd, m = cfg.s_dim, cfg.z_dim, cfg.m
    szu = o["szu"]
    keep = o["each"].shape[0] == szu.shape[0] - 1  # else one step's scratch (``fused_filter``)
    for t in range(szu.shape[0] - 1):
        prev, ts = szu[t], t if keep else 0
        x = torch.addmm(i_["gu"][t], prev[:, : sd + zd], wg_sz)
        for i in range(cfg.blocks):
            w1t, b1, w2t, b2 = bw[4 * i : 4 * i + 4]
            xr = torch.clamp_min(x, 0, out=o["xin"][i, ts])
            hr = torch.clamp_min(torch.addmm(b1, xr, w1t), 0, out=o["h1"][i, ts])
            x = torch.addmm(b2, hr, w2t).add_(x)
        raw = torch.addmm(b_out, torch.clamp_min(x, 0, out=o["xf"][ts]), w_out_t, out=o["raw"][t])
        sa, sb, ns = i_["sa"][t], i_["sb"][t], i_["ns"][t]
        if cfg.concrete:
            s1 = torch.lerp(sa, raw, sb, out=o["s1"][t])  # posterior logits (eq. 2.5)
            alpha = o["alpha"][t].copy_(torch.softmax((s1 + ns) / cfg.t_post, -1))
            s = szu[t + 1, :, :sd].copy_(alpha)
        else:
            pts = torch.reciprocal(torch.nn.functional.softplus(raw[:, sd:]) + cfg.min_var, out=o["pts"][t])
            s2 = torch.reciprocal(sb + pts, out=o["s2"][t])
            s1 = torch.mul(s2, torch.addcmul(sa, raw[:, :sd], pts, out=o["cs"][t]), out=o["s1"][t])
            s = szu[t + 1, :, :sd].copy_(torch.addcmul(s1, s2.sqrt(), ns))
            logits = torch.addmm(b_mix, s, w_mix_t)
            alpha = o["alpha"][t].copy_(logits.sigmoid() if cfg.sigmoid else torch.softmax(logits, -1))
        each = torch.mm(prev[:, sd:], w_sys, out=o["each"][ts]).view(-1, m, zd)  # [A_i | B_i] [z, u] (eq. 2.4)
        mean = o["mean"][t].copy_(torch.bmm(alpha.unsqueeze(1), each).squeeze(1))
        ptz = torch.reciprocal(alpha @ q_inf, out=o["ptz"][t])
        vq = torch.reciprocal(i_["zp"][t] + ptz, out=o["vq"][t])
        mq = torch.mul(vq, torch.addcmul(i_["zpm"][t], mean, ptz, out=o["cz"][t]), out=o["mq"][t])
        szu[t + 1, :, sd : sd + zd] = torch.addcmul(mq, vq.sqrt(), i_["nz"][t])


def _backward_loop(cfg: FusedConfig, ins: list[Tensor], w: list[Tensor], out: list[Tensor]) -> None:
    """The backward time loop in Python (reference for, and fallback of, ``backward_loop`` in
    slds_fused.cpp): inputs ``BWD_IN``, weights ``BWD_W``, outputs ``BWD_OUT`` written in
    place; ``dsz0`` is the gradient of [s_0, z_0] (the carried state before the window)."""
    p = dict(zip(BWD_IN, ins))
    q_inf, v_sys, w_mix, w_out, wg_sz_t, *bw = w
    d = dict(zip(BWD_OUT, out))
    b, zd, sd, m = d["dsz0"].shape[0], cfg.z_dim, cfg.s_dim, cfg.m
    dsz, dz_sys = torch.zeros_like(d["dsz0"]), torch.zeros_like(d["dsz0"][:, sd:])
    # local derivatives, all steps at once (the C++ loop forms them per element)
    hz, nvq2, nptz2 = 0.5 * p["nz"] * p["vq"].rsqrt(), -p["vq"].square(), -p["ptz"].square()
    if not cfg.concrete:
        hs, ns2, npts2 = 0.5 * p["ns"] * p["s2"].rsqrt(), -p["s2"].square(), -p["pts"].square()
        sig = torch.sigmoid(p["raw"][..., sd:])  # softplus'
    for t in reversed(range(p["gz"].shape[0])):
        # z_t = m_q + sqrt(v_q) eps, m_q = v_q c_z, c_z = pm_meas + mean / v_trans, v_q = 1 / (p_meas + 1 / v_trans)
        dzt = p["gz"][t] + dsz[:, sd:] + dz_sys
        dmq = p["gmq"][t] + dzt
        dvq = torch.addcmul(p["gvq"][t], dzt, hz[t]).addcmul_(dmq, p["cz"][t])
        dcz = torch.mul(dmq, p["vq"][t], out=d["d_zpm"][t])
        dden = torch.mul(dvq, nvq2[t], out=d["d_zp"][t])
        dv = torch.mul(torch.addcmul(dden, dcz, p["mean"][t]), nptz2[t], out=d["d_vt"][t])
        dmean = torch.addcmul(p["gmean"][t], dcz, p["ptz"][t], out=d["d_mean"][t])
        # v_trans = alpha Q_inf, mean = sum_i alpha_i each_i
        alpha = p["alpha"][t]
        dalpha = p["galpha"][t] + dv @ q_inf.t() + torch.bmm(p["each"][t].view(b, m, zd), dmean.unsqueeze(2)).squeeze(2)
        d["d_each"][t] = (alpha.unsqueeze(2) * dmean.unsqueeze(1)).view(b, m * zd)
        dz_sys = torch.bmm(alpha.unsqueeze(1), (dmean @ v_sys).view(b, m, zd)).squeeze(1)
        raw, draw, ds = p["raw"][t], d["d_raw"][t], dsz[:, :sd]
        if cfg.concrete:
            dst = p["gs"][t] + ds + dalpha
            dlog = p["gs1"][t] + (dst - (dst * alpha).sum(-1, keepdim=True)) * alpha / cfg.t_post
            sb = p["sb"][t]
            torch.addcmul(p["graw"][t], dlog, sb, out=draw)
            torch.mul(dlog, 1 - sb, out=d["d_sa"][t])
            torch.mul(dlog, raw - p["sa"][t], out=d["d_sb"][t])
        else:
            if cfg.sigmoid:
                dl = torch.mul(dalpha * alpha, 1 - alpha, out=d["d_la"][t])
            else:
                dl = torch.mul(dalpha - (dalpha * alpha).sum(-1, keepdim=True), alpha, out=d["d_la"][t])
            dst = torch.addmm(ds, dl, w_mix).add_(p["gs"][t])
            dmqs = p["gs1"][t] + dst
            dvqs = torch.addcmul(p["gs2"][t], dst, hs[t]).addcmul_(dmqs, p["cs"][t])
            dcs = torch.mul(dmqs, p["s2"][t], out=d["d_sa"][t])
            dden_s = torch.mul(dvqs, ns2[t], out=d["d_sb"][t])
            dvp = torch.addcmul(dden_s, dcs, raw[:, :sd]).mul_(npts2[t])
            torch.addcmul(p["graw"][t][:, :sd], dcs, p["pts"][t], out=draw[:, :sd])
            torch.addcmul(p["graw"][t][:, sd:], dvp, sig[t], out=draw[:, sd:])
        # raw = W_out relu(blocks(pre)) + b_out
        dx = _relu_grad(draw @ w_out, p["xf"][t], 0)
        for i in reversed(range(cfg.blocks)):
            w1, w2 = bw[2 * i : 2 * i + 2]
            d["dxo"][i, t] = dx
            dh = d["dh1"][i, t].copy_(_relu_grad(dx @ w2, p["h1"][i, t], 0))
            dx = dx + _relu_grad(dh @ w1, p["xin"][i, t], 0)
        d["d_pre"][t] = dx
        dsz = dx @ wg_sz_t
    d["dsz0"].copy_(dsz)
    d["dsz0"][:, sd:] += dz_sys


def _loops(cfg: FusedConfig, like: Tensor):
    """(forward, backward) loop functions: the C++ ones (rows split over the intra-op
    threads) where ``cfg.native``, ``like`` is a CPU tensor (float or double) and they could
    be built, else the Python ones."""
    ops = fused_ops() if cfg.native and like.is_cpu else None
    if ops is None:
        return _forward_loop, _backward_loop

    def chunks(b: int) -> int:
        return max(1, min(torch.get_num_threads(), b // MIN_CHUNK))

    def forward(cfg, ins, w, out):
        ops.forward_loop(ins, w, out, cfg.concrete, cfg.sigmoid, cfg.t_post, cfg.min_var, cfg.blocks,
                         chunks(ins[0].shape[1]))

    def backward(cfg, ins, w, out):
        ops.backward_loop(ins, w, out, cfg.concrete, cfg.sigmoid, cfg.t_post, cfg.blocks, chunks(ins[0].shape[1]))

    return forward, backward


def _run_forward(cfg: FusedConfig, z0, s0, g_u, u_prev, zpm, zp, sa, sb, ns, nz, wg_z, wg_s, w_out, b_out, w_mix,
                 b_mix, w_sys, q_inf, *blocks, keep: bool) -> tuple[dict[str, Tensor], Tensor, Tensor]:
    """The forward recursion into fresh buffers: (the ``FWD_OUT`` buffers, z and s stacked
    (T, B, .)). ``keep``: keep every step's transition outputs and activations for the
    backward; else those buffers hold one step (filtering without gradients)."""
    n_t, b = g_u.shape[:2]
    zd, sd, m, nb = cfg.z_dim, cfg.s_dim, cfg.m, cfg.blocks
    hidden, n_keep = g_u.shape[-1], n_t if keep else 1

    def new(*shape):
        return z0.new_empty(n_t, b, *shape)

    empty = z0.new_empty(0)
    szu = z0.new_empty(n_t + 1, b, sd + zd + u_prev.shape[-1])
    szu[0, :, :sd], szu[0, :, sd : sd + zd] = s0, z0
    szu[:n_t, :, sd + zd :], szu[n_t, :, sd + zd :] = u_prev, 0
    o = dict(szu=szu, mq=new(zd), vq=new(zd), mean=new(zd), raw=new(w_out.shape[0]), s1=new(sd),
             s2=new(0 if cfg.concrete else sd), ptz=new(zd), cz=new(zd),
             pts=empty if cfg.concrete else new(sd), cs=empty if cfg.concrete else new(sd), alpha=new(m),
             xf=z0.new_empty(n_keep, b, hidden), each=z0.new_empty(n_keep, b, m * zd),
             xin=z0.new_empty(nb, n_keep, b, hidden), h1=z0.new_empty(nb, n_keep, b, hidden))
    ins = [t.detach().contiguous() for t in (g_u, zpm, zp, sa, sb, ns, nz)]
    bw = [x for w1, b1, w2, b2 in (blocks[4 * i : 4 * i + 4] for i in range(nb)) for x in (w1.t(), b1, w2.t(), b2)]
    w = [torch.cat([wg_s, wg_z]), w_out.t(), b_out, empty if w_mix is None else w_mix.t(),
         empty if b_mix is None else b_mix, w_sys, q_inf.contiguous(), *bw]
    forward_loop, _ = _loops(cfg, z0)
    forward_loop(cfg, ins, [x.detach() for x in w], [o[k] for k in FWD_OUT])
    return o, szu[1:, :, sd : sd + zd].contiguous(), szu[1:, :, :sd].contiguous()


def fused_filter(cfg: FusedConfig, *args) -> tuple[Tensor, ...]:
    """``FusedRecursion`` without gradients (same arguments and outputs): keeps one step of
    the values only the backward needs."""
    with torch.no_grad():
        o, z, s = _run_forward(cfg, *args, keep=False)
    return z, s, o["mq"], o["vq"], o["mean"], o["alpha"], o["raw"], o["s1"], o["s2"]


class FusedRecursion(torch.autograd.Function):
    """``apply(cfg, z0, s0, g_u, u_prev, z_meas_a, z_meas_b, s_meas_a, s_meas_b, s_noise,
    z_noise, wg_z, wg_s, w_out, b_out, w_mix, b_mix, w_sys, q_inf, *blocks)``: per-step
    inputs are stacked along time (T, B, .); ``blocks`` is (fc1.weight, fc1.bias, fc2.weight,
    fc2.bias) per residual block; ``w_mix``/``b_mix`` are None for Concrete switching.

    Returns stacks (T, B, .) of z_t, s_t, m_q, v_q (posterior of z), the transition mean,
    alpha, the raw prior parameters of s, and the switching posterior statistics (Gaussian:
    mean and variance; Concrete: the posterior logits and an empty (T, B, 0) tensor).

    Only the recursion runs step by step (``_forward_loop``, ``_backward_loop``, or their C++
    versions in slds_fused.cpp where ``cfg.native``), writing into preallocated (T, B, .)
    buffers; the derivatives of the elementwise steps are formed inside the backward loop
    from the saved forward values; every parameter gradient (and that of u_{t-1}) is one
    matmul over all steps after it."""

    @staticmethod
    def forward(ctx, cfg: FusedConfig, *args):
        o, z, s = _run_forward(cfg, *args, keep=True)
        z0, s0, g_u, u_prev, zpm, zp, sa, sb, ns, nz, wg_z, wg_s, w_out, b_out, w_mix, b_mix, w_sys, q_inf, *blocks = args
        # everything goes through save_for_backward: outputs kept as ctx attributes would form a
        # reference cycle (output -> grad_fn -> ctx -> output) that is never freed
        # the C++ backward reads the per-step inputs as contiguous (T, B, .) buffers
        steps = (t.contiguous() for t in (u_prev, sa, sb, ns, nz))
        inputs = (*steps, wg_z, wg_s, w_out, w_sys, q_inf, *(() if w_mix is None else (w_mix,)), *blocks)
        keys = ("szu", "vq", "cz", "mean", "ptz", "alpha", "each", "raw", "s2", "cs", "pts", "xf", "xin", "h1")
        ctx.cfg, ctx.keys, ctx.n_inputs = cfg, keys, len(inputs)
        ctx.save_for_backward(*inputs, *(o[k] for k in keys))
        alpha_out = o["alpha"].clone() if cfg.concrete else o["alpha"]  # not the same tensor as s
        return z, s, o["mq"], o["vq"], o["mean"], alpha_out, o["raw"], o["s1"], o["s2"]

    @staticmethod
    def backward(ctx, *grads):
        cfg, saved = ctx.cfg, ctx.saved_tensors
        n_in = ctx.n_inputs
        u_prev, sa, sb, ns, nz, wg_z, wg_s, w_out, w_sys, q_inf, *rest = saved[:n_in]
        w_mix, blocks = (None, rest) if cfg.concrete else (rest[0], rest[1:])
        o = dict(zip(ctx.keys, saved[n_in:]), sa=sa, sb=sb, ns=ns, nz=nz)
        n_t, b = u_prev.shape[:2]
        zd, sd, m, nb = cfg.z_dim, cfg.s_dim, cfg.m, cfg.blocks
        empty = u_prev.new_empty(0)
        ins = [g.contiguous() for g in grads] + [o[k] for k in BWD_IN[len(GRADS):]]
        # dz of the transition: sum_i alpha_i A_i^T dmean = alpha (dmean V), V[k, i, j] = A_i[k, j]
        v_sys = w_sys[:zd].view(zd, m, zd).permute(2, 1, 0).reshape(zd, m * zd)
        bw = [x for w1, _, w2, _ in (blocks[4 * i : 4 * i + 4] for i in range(nb)) for x in (w1, w2)]
        w = [q_inf.contiguous(), v_sys, empty if w_mix is None else w_mix, w_out, torch.cat([wg_s, wg_z]).t(), *bw]
        mean, like = o["mean"], torch.empty_like
        d = dict(d_pre=like(o["xf"]), d_raw=like(o["raw"]), d_mean=like(mean), d_vt=like(mean), d_zpm=like(mean),
                 d_zp=like(mean), d_sa=like(sa), d_sb=like(sb), d_la=empty if cfg.concrete else like(o["alpha"]),
                 dxo=like(o["xin"]), dh1=like(o["h1"]), d_each=like(o["each"]), dsz0=u_prev.new_empty(b, sd + zd))
        _, backward_loop = _loops(cfg, u_prev)
        backward_loop(cfg, ins, [x.detach() for x in w], [d[k] for k in BWD_OUT])
        # parameter gradients (and that of u_{t-1}): one matmul over all steps each
        prev, s_t = o["szu"][:-1], o["szu"][1:, :, :sd]  # [s_{t-1}, z_{t-1}, u_{t-1}]; s_t
        d_sz = _mm_sum(prev[..., : sd + zd], d["d_pre"])
        d_blocks = []
        for i in range(nb):
            dh1, dxo = d["dh1"][i], d["dxo"][i]
            d_blocks += [_mm_sum(dh1, o["xin"][i]), dh1.sum((0, 1)), _mm_sum(dxo, o["h1"][i]), dxo.sum((0, 1))]
        d_mix = (None, None) if cfg.concrete else (_mm_sum(d["d_la"], s_t), d["d_la"].sum((0, 1)))
        d_each = d["d_each"]
        return (None, d["dsz0"][:, sd:], d["dsz0"][:, :sd], d["d_pre"], d_each @ w_sys[zd:].t(), d["d_zpm"],
                d["d_zp"], d["d_sa"], d["d_sb"], None, None, d_sz[sd:], d_sz[:sd], _mm_sum(d["d_raw"], o["xf"]),
                d["d_raw"].sum((0, 1)), *d_mix, _mm_sum(prev[..., sd:], d_each), _mm_sum(o["alpha"], d["d_vt"]),
                *d_blocks)
