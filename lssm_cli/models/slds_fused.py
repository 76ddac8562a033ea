"""The SLDS-DVBF filter recursion (steps t >= 3 of ``SLDSDVBF.fuse_step``) as one autograd
node with a hand-written backward.

Why: at the sizes that train fast on a CPU the recursion is a chain of ~30 small tensor ops
per step, and plain autograd records, saves and replays every one of them. Here the forward
runs without recording, and the backward walks back in time carrying only the recurrent
gradients (of z_{t-1} and s_{t-1}); every parameter gradient is one matmul over all steps at
the end. Same values and gradients as autograd (tested against it and with
``torch.autograd.gradcheck``); about 1.3x faster training at small widths, no change at the
thesis sizes, where the matmuls dominate (``benchmarks/models.py``).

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


class FusedConfig(NamedTuple):
    concrete: bool
    sigmoid: bool  # Gaussian switching: sigmoid mixing instead of softmax
    t_post: float  # Concrete posterior temperature
    z_dim: int
    s_dim: int
    m: int
    blocks: int  # residual blocks of the switching network
    min_var: float


def _mm_sum(a: Tensor, b: Tensor) -> Tensor:
    """sum_t a_t^T b_t for stacks (T, B, i) and (T, B, j): one (i, j) matmul."""
    return a.reshape(-1, a.shape[-1]).t() @ b.reshape(-1, b.shape[-1])


_relu_grad = torch.ops.aten.threshold_backward  # grad * (x > 0) in one op


class FusedRecursion(torch.autograd.Function):
    """``apply(cfg, z0, s0, g_u, u_prev, z_meas_a, z_meas_b, s_meas_a, s_meas_b, s_noise,
    z_noise, wg_z, wg_s, w_out, b_out, w_mix, b_mix, w_sys, q_inf, *blocks)``: per-step
    inputs are stacked along time (T, B, .); ``blocks`` is (fc1.weight, fc1.bias, fc2.weight,
    fc2.bias) per residual block; ``w_mix``/``b_mix`` are None for Concrete switching.

    Returns stacks (T, B, .) of z_t, s_t, m_q, v_q (posterior of z), the transition mean,
    alpha, the raw prior parameters of s, and the switching posterior statistics (Gaussian:
    mean and variance; Concrete: the posterior logits and an empty (T, B, 0) tensor).

    Only the recursion runs step by step: B_i u_{t-1} for all steps is one matmul before the
    loop; results go straight into preallocated (T, B, .) buffers; the local derivatives the
    backward needs are computed for all steps at once after the forward loop; and every
    parameter gradient (and that of u_{t-1}) is one matmul over all steps after the backward
    loop."""

    @staticmethod
    def forward(ctx, cfg: FusedConfig, z0, s0, g_u, u_prev, zpm, zp, sa, sb, ns, nz,
                wg_z, wg_s, w_out, b_out, w_mix, b_mix, w_sys, q_inf, *blocks):
        n_t, b = g_u.shape[:2]
        zd, sd, m = cfg.z_dim, cfg.s_dim, cfg.m
        bu = (u_prev @ w_sys[zd:]).unbind(0)  # B_i u_{t-1}, all steps at once
        w_z = w_sys[:zd]
        bl = [(w1.t(), b1, w2.t(), b2) for w1, b1, w2, b2 in (blocks[4 * i : 4 * i + 4] for i in range(cfg.blocks))]
        w_out_t = w_out.t()
        w_mix_t = None if w_mix is None else w_mix.t()

        def new(*shape):
            return z0.new_empty(n_t, b, *shape)

        out = dict(z=new(zd), s=new(sd), mq=new(zd), vq=new(zd), mean=new(zd), raw=new(w_out.shape[0]), s1=new(sd),
                   s2=new(0 if cfg.concrete else sd), ptz=new(zd), cz=new(zd))
        if not cfg.concrete:
            out.update(pts=new(sd), cs=new(sd))
        v = {k: t.unbind(0) for k, t in out.items()}
        mean3 = out["mean"].unsqueeze(2).unbind(0)  # (B, 1, Z) views for bmm's out
        gu, zpm_, zp_, sa_, sb_, ns_, nz_ = (t.unbind(0) for t in (g_u, zpm, zp, sa, sb, ns, nz))
        alphas, xfs, eachs = [], [], []  # per-step lists where a (T, B, .) buffer is not needed
        xin: list[list[Tensor]] = [[] for _ in bl]
        h1s: list[list[Tensor]] = [[] for _ in bl]
        z, s = z0, s0
        for t in range(n_t):
            x = torch.addmm(torch.addmm(gu[t], z, wg_z), s, wg_s)
            for i, (w1t, b1, w2t, b2) in enumerate(bl):
                xin[i].append(x)
                h1 = torch.addmm(b1, x.relu(), w1t)
                h1s[i].append(h1)
                x = torch.addmm(b2, h1.relu(), w2t).add_(x)
            xfs.append(x)
            raw = torch.addmm(b_out, x.relu(), w_out_t, out=v["raw"][t])
            if cfg.concrete:
                s1 = torch.lerp(sa_[t], raw, sb_[t], out=v["s1"][t])  # posterior logits (eq. 2.5)
                alpha = torch.softmax((s1 + ns_[t]).div_(cfg.t_post), -1)
                s = v["s"][t].copy_(alpha)
            else:
                pts = torch.reciprocal(torch.nn.functional.softplus(raw)[:, sd:] + cfg.min_var, out=v["pts"][t])
                s2 = torch.reciprocal(sb_[t] + pts, out=v["s2"][t])
                s1 = torch.mul(s2, torch.addcmul(sa_[t], raw[:, :sd], pts, out=v["cs"][t]), out=v["s1"][t])
                s = torch.addcmul(s1, s2.sqrt(), ns_[t], out=v["s"][t])
                alpha = torch.addmm(b_mix, s, w_mix_t)
                alpha = alpha.sigmoid_() if cfg.sigmoid else torch.softmax(alpha, -1)
            alphas.append(alpha)
            each = (z @ w_z).add_(bu[t]).view(b, m, zd)  # (addmm is slower)
            eachs.append(each)
            mean = torch.bmm(alpha.unsqueeze(1), each, out=mean3[t]).squeeze(1)
            ptz = torch.reciprocal(alpha @ q_inf, out=v["ptz"][t])
            vq = torch.reciprocal(zp_[t] + ptz, out=v["vq"][t])
            mq = torch.mul(vq, torch.addcmul(zpm_[t], mean, ptz, out=v["cz"][t]), out=v["mq"][t])
            z = torch.addcmul(mq, vq.sqrt(), nz_[t], out=v["z"][t])
        out["alpha"] = torch.stack(alphas)
        out["xf"] = torch.stack(xfs)
        # local derivatives for the backward, all steps at once
        out["hz"] = nz.mul(0.5).mul_(out["vq"].rsqrt())  # d z / d v_q = eps / (2 sqrt(v_q))
        out["nvq2"] = out["vq"].square().neg_()  # d v_q / d p_meas
        out["nptz2"] = out["ptz"].square().neg_()  # d (1 / v_trans) / d v_trans
        if cfg.concrete:
            out["s_tau"] = out["s"] / cfg.t_post
            out["one_m_gamma"] = 1 - sb
            out["raw_m_a"] = out["raw"] - sa
        else:
            out["hs"] = ns.mul(0.5).mul_(out["s2"].rsqrt())
            out["ns2"] = out["s2"].square().neg_()
            out["npts2"] = out["pts"].square().neg_()
            out["sig"] = torch.sigmoid(out["raw"][..., sd:])  # softplus'
            out["mp"] = out["raw"][..., :sd]
        # everything goes through save_for_backward: outputs kept as ctx attributes would form a
        # reference cycle (output -> grad_fn -> ctx -> output) that is never freed
        inputs = (z0, s0, u_prev, sb, wg_z, wg_s, w_out, w_sys, q_inf, *(() if w_mix is None else (w_mix,)), *blocks)
        ctx.cfg, ctx.keys, ctx.n_inputs = cfg, list(out), len(inputs)
        ctx.save_for_backward(*inputs, *out.values(), *(torch.stack(x) for x in xin), *(torch.stack(h) for h in h1s), *eachs)
        alpha_out = out["alpha"].clone() if cfg.concrete else out["alpha"]  # not the same tensor as s
        return out["z"], out["s"], out["mq"], out["vq"], out["mean"], alpha_out, out["raw"], out["s1"], out["s2"]

    @staticmethod
    def backward(ctx, *grads):
        cfg, saved = ctx.cfg, ctx.saved_tensors
        n_in, n_out, nb = ctx.n_inputs, len(ctx.keys), cfg.blocks
        z0, s0, u_prev, sb, wg_z, wg_s, w_out, w_sys, q_inf, *rest = saved[:n_in]
        w_mix, blocks = (None, rest) if cfg.concrete else (rest[0], rest[1:])
        o = dict(zip(ctx.keys, saved[n_in : n_in + n_out]))
        xin_all = saved[n_in + n_out : n_in + n_out + nb]
        h1_all = saved[n_in + n_out + nb : n_in + n_out + 2 * nb]
        eachs = saved[n_in + n_out + 2 * nb :]
        bl = [(w1, w2) for w1, _, w2, _ in (blocks[4 * i : 4 * i + 4] for i in range(cfg.blocks))]
        n_t, b = u_prev.shape[:2]
        zd, sd, m = cfg.z_dim, cfg.s_dim, cfg.m
        gz, gs, gmq, gvq, gmean, galpha, graw, gs1, gs2 = (g.unbind(0) for g in grads)
        p = {k: t.unbind(0) for k, t in o.items()}
        xin = [x.unbind(0) for x in xin_all]
        h1 = [h.unbind(0) for h in h1_all]
        wg_z_t, wg_s_t, q_inf_t = wg_z.t(), wg_s.t(), q_inf.t()
        # dz of the transition: sum_i alpha_i A_i^T dmean = alpha (dmean V), V[k, i, j] = A_i[k, j]
        v_sys = w_sys[:zd].view(zd, m, zd).permute(2, 1, 0).reshape(zd, m * zd)

        def new(like):
            return torch.empty_like(like)

        d = dict(pre=new(o["xf"]), raw=new(o["raw"]), mean=new(o["mean"]), vt=new(o["mean"]), zpm=new(o["mean"]),
                 zp=new(o["mean"]), sa=new(o["s1"]), sb=new(sb), la=None if cfg.concrete else new(o["alpha"]))
        dv_ = {k: t.unbind(0) for k, t in d.items() if t is not None}
        raw_m, raw_v = d["raw"][..., :sd].unbind(0), d["raw"][..., sd:].unbind(0)
        dxo = [new(x) for x in xin_all]
        dh1 = [new(h) for h in h1_all]
        dxo_, dh1_ = [x.unbind(0) for x in dxo], [h.unbind(0) for h in dh1]
        dz, ds = torch.zeros_like(z0), torch.zeros_like(s0)
        for t in reversed(range(n_t)):
            # z_t = m_q + sqrt(v_q) eps, m_q = v_q (pm_meas + mean / v_trans), v_q = 1 / (p_meas + 1 / v_trans)
            dzt = gz[t] + dz
            dmq = gmq[t] + dzt
            dvq = torch.addcmul(torch.addcmul(gvq[t], dzt, p["hz"][t]), dmq, p["cz"][t])
            dcz = torch.mul(dmq, p["vq"][t], out=dv_["zpm"][t])
            dden = torch.mul(dvq, p["nvq2"][t], out=dv_["zp"][t])
            dv = torch.mul(torch.addcmul(dden, dcz, p["mean"][t]), p["nptz2"][t], out=dv_["vt"][t])
            dmean = torch.addcmul(gmean[t], dcz, p["ptz"][t], out=dv_["mean"][t])
            # v_trans = alpha Q_inf, mean = sum_i alpha_i (A_i z + B_i u)
            alpha = p["alpha"][t]
            dalpha = torch.addmm(galpha[t], dv, q_inf_t).add_(torch.bmm(eachs[t], dmean.unsqueeze(2)).squeeze(2))
            dz_sys = torch.bmm(alpha.unsqueeze(1), (dmean @ v_sys).view(b, m, zd)).squeeze(1)
            if cfg.concrete:
                dst = (gs[t] + ds).add_(dalpha)
                dlog = torch.addcmul(gs1[t], dst - (dst * alpha).sum(-1, keepdim=True), p["s_tau"][t])
                gamma = sb[t]
                torch.addcmul(graw[t], dlog, gamma, out=dv_["raw"][t])
                torch.mul(dlog, p["one_m_gamma"][t], out=dv_["sa"][t])
                torch.mul(dlog, p["raw_m_a"][t], out=dv_["sb"][t])
            else:
                if cfg.sigmoid:
                    dl = torch.mul(dalpha * alpha, 1 - alpha, out=dv_["la"][t])
                else:
                    dl = torch.mul(dalpha - (dalpha * alpha).sum(-1, keepdim=True), alpha, out=dv_["la"][t])
                dst = torch.addmm(gs[t] + ds, dl, w_mix)
                dmqs = gs1[t] + dst
                dvqs = torch.addcmul(torch.addcmul(gs2[t], dst, p["hs"][t]), dmqs, p["cs"][t])
                dcs = torch.mul(dmqs, p["s2"][t], out=dv_["sa"][t])
                dden_s = torch.mul(dvqs, p["ns2"][t], out=dv_["sb"][t])
                dvp = torch.addcmul(dden_s, dcs, p["mp"][t]).mul_(p["npts2"][t])
                torch.addcmul(graw[t][:, :sd], dcs, p["pts"][t], out=raw_m[t])
                torch.addcmul(graw[t][:, sd:], dvp, p["sig"][t], out=raw_v[t])
            # raw = W_out relu(blocks(pre)) + b_out
            dx = _relu_grad(dv_["raw"][t] @ w_out, p["xf"][t], 0)
            for i in reversed(range(cfg.blocks)):
                w1, w2 = bl[i]
                dxo_[i][t].copy_(dx)
                dh = _relu_grad(dx @ w2, h1[i][t], 0)
                dh1_[i][t].copy_(dh)
                dx = dx + _relu_grad(dh @ w1, xin[i][t], 0)
            dv_["pre"][t].copy_(dx)
            dz = torch.addmm(dz_sys, dx, wg_z_t)
            ds = dx @ wg_s_t
        # parameter gradients (and that of u_{t-1}): one matmul over all steps each
        deach = (o["alpha"].unsqueeze(3) * d["mean"].unsqueeze(2)).view(n_t, b, m * zd)
        z_prev = torch.cat([z0.unsqueeze(0), o["z"][:-1]])
        s_prev = torch.cat([s0.unsqueeze(0), o["s"][:-1]])
        d_blocks = []
        for i in range(cfg.blocks):
            d_blocks += [_mm_sum(dh1[i], xin_all[i].relu()), dh1[i].sum((0, 1)),
                         _mm_sum(dxo[i], h1_all[i].relu()), dxo[i].sum((0, 1))]
        d_mix = (None, None) if cfg.concrete else (_mm_sum(d["la"], o["s"]), d["la"].sum((0, 1)))
        d_sys = torch.cat([_mm_sum(z_prev, deach), _mm_sum(u_prev, deach)])
        return (None, dz, ds, d["pre"], deach @ w_sys[zd:].t(), d["zpm"], d["zp"], d["sa"], d["sb"], None, None,
                _mm_sum(z_prev, d["pre"]), _mm_sum(s_prev, d["pre"]), _mm_sum(d["raw"], o["xf"].relu()),
                d["raw"].sum((0, 1)), *d_mix, d_sys, _mm_sum(o["alpha"], d["vt"]), *d_blocks)
