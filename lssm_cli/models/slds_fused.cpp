// The time loops of FusedRecursion (slds_fused.py) in C++. Per step: the matmuls through
// ATen (BLAS), everything elementwise (the fusions, the switching posterior, the mixing
// softmax or sigmoid, the transition mean, their derivatives) in one plain loop per stage,
// no interpreter between them; and the batch split into chunks that run on the intra-op
// threads at once (the steps of a window are sequential, its rows are not). Built on first
// use (native.py). The Python loops in slds_fused.py are the reference and the fallback;
// the argument lists are documented there (FWD_IN, FWD_W, FWD_OUT, BWD_IN, BWD_W, BWD_OUT).
//
// EACH, XF, XIN and H1 hold one step only (T = 1) when no backward follows (fused_filter).
//
// Layout: SZU (T + 1, B, S + Z + U) holds [s_{t-1}, z_{t-1}, u_{t-1}] in row t, so that the
// first layer of the switching network reads [s, z] and the base systems read [z, u] as
// plain column ranges (row 0 and the u columns are filled by the caller; the loop writes
// s_t and z_t into row t + 1). ReLU activations are stored after the ReLU: the backward
// needs only their sign.

#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

using at::Tensor;

namespace {

struct Cfg {
  bool concrete, sigmoid;
  double t_post, min_var;
  int64_t blocks;
};

// rows [r0, r0 + n), columns [c0, c0 + c) of step t of a contiguous (T, B, D) stack
inline Tensor view(const Tensor& buf, int64_t t, int64_t r0, int64_t n, int64_t c0 = 0, int64_t c = -1) {
  const int64_t b = buf.size(1), d = buf.size(2);
  return buf.as_strided({n, c < 0 ? d : c}, {d, 1}, buf.storage_offset() + (t * b + r0) * d + c0);
}

// first element of rows r0.. of step t of a contiguous (T, B, D) stack
template <typename T>
inline T* ptr(const Tensor& buf, int64_t t, int64_t r0) {
  return buf.data_ptr<T>() + (t * buf.size(1) + r0) * buf.size(2);
}

// x <- x * (act > 0) (the ReLU derivative from the activation after the ReLU)
template <typename T>
inline void mask_relu(T* x, const T* act, int64_t len) {
  for (int64_t e = 0; e < len; ++e) x[e] = act[e] > 0 ? x[e] : T(0);
}

template <typename T>
inline T softplus(T x) {  // torch's softplus, beta 1, threshold 20
  return x > T(20) ? x : std::log1p(std::exp(x));
}

template <typename T>
void softmax_rows(T* a, int64_t n, int64_t m) {
  for (int64_t r = 0; r < n; ++r, a += m) {
    T mx = -std::numeric_limits<T>::infinity(), sum = 0;
    for (int64_t i = 0; i < m; ++i) mx = std::max(mx, a[i]);
    for (int64_t i = 0; i < m; ++i) sum += (a[i] = std::exp(a[i] - mx));
    for (int64_t i = 0; i < m; ++i) a[i] /= sum;
  }
}

template <typename T>
void forward_rows(const Cfg& c, const std::vector<Tensor>& in, const std::vector<Tensor>& w,
                  const std::vector<Tensor>& out, int64_t r0, int64_t n) {
  at::NoGradGuard no_grad;  // worker threads start with grad mode on
  const Tensor &gu = in[0], &zpm = in[1], &zp = in[2], &sa = in[3], &sb = in[4], &ns = in[5], &nz = in[6];
  const Tensor &wg_sz = w[0], &w_out_t = w[1], &b_out = w[2], &w_mix_t = w[3], &b_mix = w[4], &w_sys = w[5];
  const Tensor &SZU = out[0], &MQ = out[1], &VQ = out[2], &MEAN = out[3], &RAW = out[4], &S1 = out[5],
               &S2 = out[6], &PTZ = out[7], &CZ = out[8], &PTS = out[9], &CS = out[10], &ALPHA = out[11],
               &XF = out[12], &EACH = out[13];
  const int64_t n_t = gu.size(0), S = S1.size(2), Z = MQ.size(2), M = ALPHA.size(2), H = XF.size(2),
                W = SZU.size(2), R = RAW.size(2);
  std::vector<Tensor> xin, h1;
  for (int64_t i = 0; i < c.blocks; ++i) {
    xin.push_back(out[14].select(0, i));
    h1.push_back(out[15].select(0, i));
  }
  const T* q = w[6].data_ptr<T>();  // q_inf (M, Z), contiguous
  const T tau = T(c.t_post), min_var = T(c.min_var);
  Tensor x = at::empty({n, H}, gu.options()), h = at::empty({n, H}, gu.options());
  std::vector<T> acc_m(Z), acc_v(Z);
  const bool keep = EACH.size(0) == n_t;  // else one step's scratch: filtering without gradients
  for (int64_t t = 0; t < n_t; ++t) {
    const int64_t ts = keep ? t : 0;  // step index of EACH, XF, XIN, H1
    // switching network g(z_{t-1}, s_{t-1}, u_{t-1}): first layer, residual blocks, output
    Tensor prev = view(SZU, t, r0, n);
    at::addmm_out(x, view(gu, t, r0, n), prev.narrow(1, 0, S + Z), wg_sz);
    for (int64_t i = 0; i < c.blocks; ++i) {
      Tensor xr = view(xin[i], ts, r0, n), hr = view(h1[i], ts, r0, n);
      at::clamp_min_out(xr, x, 0);
      at::addmm_out(h, w[8 + 4 * i], xr, w[7 + 4 * i]);
      at::clamp_min_out(hr, h, 0);
      x.addmm_(hr, w[9 + 4 * i]).add_(w[10 + 4 * i]);
    }
    Tensor xfr = view(XF, ts, r0, n), raw = view(RAW, t, r0, n);
    at::clamp_min_out(xfr, x, 0);
    at::addmm_out(raw, b_out, xfr, w_out_t);
    const T *rw = ptr<T>(RAW, t, r0), *pa = ptr<T>(sa, t, r0), *pb = ptr<T>(sb, t, r0), *pn = ptr<T>(ns, t, r0);
    T *s_new = ptr<T>(SZU, t + 1, r0), *al = ptr<T>(ALPHA, t, r0), *p1 = ptr<T>(S1, t, r0);
    if (c.concrete) {  // logits gamma alpha_trans + (1 - gamma) alpha_meas (eq. 2.5), Concrete sample
      for (int64_t e = 0; e < n * S; ++e) {
        const int64_t r = e / S, i = e % S;
        p1[e] = pa[e] + pb[e] * (rw[r * R + i] - pa[e]);
        al[e] = (p1[e] + pn[e]) / tau;
      }
      softmax_rows(al, n, M);
      for (int64_t r = 0; r < n; ++r) std::copy(al + r * M, al + (r + 1) * M, s_new + r * W);
    } else {  // Gaussian fusion of the prior N(raw_m, softplus(raw_v)) and q_meas(s), the sample
      T *p2 = ptr<T>(S2, t, r0), *pp = ptr<T>(PTS, t, r0), *pc = ptr<T>(CS, t, r0);
      for (int64_t e = 0; e < n * S; ++e) {
        const int64_t r = e / S, j = e % S;
        const T pts = T(1) / (softplus(rw[r * R + S + j]) + min_var), s2 = T(1) / (pb[e] + pts);
        pp[e] = pts;
        p2[e] = s2;
        pc[e] = pa[e] + rw[r * R + j] * pts;
        p1[e] = s2 * pc[e];
        s_new[r * W + j] = p1[e] + std::sqrt(s2) * pn[e];
      }
      Tensor alpha = view(ALPHA, t, r0, n);  // eq. 2.6
      at::addmm_out(alpha, b_mix, view(SZU, t + 1, r0, n, 0, S), w_mix_t);
      if (c.sigmoid) {
        for (int64_t e = 0; e < n * M; ++e) al[e] = T(1) / (T(1) + std::exp(-al[e]));
      } else {
        softmax_rows(al, n, M);
      }
    }
    // eq. 2.4: all M systems at once, [A_i | B_i] [z, u]; then mixed, and fused with q_meas(z)
    Tensor each_t = view(EACH, ts, r0, n);
    at::mm_out(each_t, prev.narrow(1, S, W - S), w_sys);
    const T *each = ptr<T>(EACH, ts, r0), *pzm = ptr<T>(zpm, t, r0), *pzp = ptr<T>(zp, t, r0),
            *pnz = ptr<T>(nz, t, r0);
    T *mean = ptr<T>(MEAN, t, r0), *ptz = ptr<T>(PTZ, t, r0), *vq = ptr<T>(VQ, t, r0), *cz = ptr<T>(CZ, t, r0),
      *mq = ptr<T>(MQ, t, r0);
    for (int64_t r = 0; r < n; ++r) {
      std::fill(acc_m.begin(), acc_m.end(), T(0));
      std::fill(acc_v.begin(), acc_v.end(), T(0));
      for (int64_t i = 0; i < M; ++i) {
        const T a = al[r * M + i];
        const T *e = each + (r * M + i) * Z, *qi = q + i * Z;
        for (int64_t k = 0; k < Z; ++k) {
          acc_m[k] += a * e[k];
          acc_v[k] += a * qi[k];
        }
      }
      for (int64_t k = 0; k < Z; ++k) {
        const int64_t e = r * Z + k;
        const T p = T(1) / acc_v[k], v = T(1) / (pzp[e] + p);
        mean[e] = acc_m[k];
        ptz[e] = p;
        vq[e] = v;
        cz[e] = pzm[e] + acc_m[k] * p;
        mq[e] = v * cz[e];
        s_new[r * W + S + k] = mq[e] + std::sqrt(v) * pnz[e];
      }
    }
  }
}

template <typename T>
void backward_rows(const Cfg& c, const std::vector<Tensor>& in, const std::vector<Tensor>& w,
                   const std::vector<Tensor>& out, int64_t r0, int64_t n) {
  at::NoGradGuard no_grad;
  const Tensor &gz = in[0], &gs = in[1], &gmq = in[2], &gvq = in[3], &gmean = in[4], &galpha = in[5],
               &graw = in[6], &gs1 = in[7], &gs2 = in[8], &VQ = in[9], &CZ = in[10], &MEAN = in[11],
               &PTZ = in[12], &NZ = in[13], &ALPHA = in[14], &EACH = in[15], &RAW = in[16], &SA = in[17],
               &SB = in[18], &NS = in[19], &S2 = in[20], &CS = in[21], &PTS = in[22], &XF = in[23];
  const Tensor &v_sys = w[1], &w_mix = w[2], &w_out = w[3], &wg_sz_t = w[4];
  const Tensor &D_PRE = out[0], &D_RAW = out[1], &D_MEAN = out[2], &D_VT = out[3], &D_ZPM = out[4],
               &D_ZP = out[5], &D_SA = out[6], &D_SB = out[7], &D_LA = out[8], &D_EACH = out[11];
  const int64_t n_t = gz.size(0), Z = gz.size(2), S = gs.size(2), M = ALPHA.size(2), R = RAW.size(2),
                H = XF.size(2), SZ = S + Z;
  std::vector<Tensor> xin, h1, dxo, dh1;
  for (int64_t i = 0; i < c.blocks; ++i) {
    xin.push_back(in[24].select(0, i));
    h1.push_back(in[25].select(0, i));
    dxo.push_back(out[9].select(0, i));
    dh1.push_back(out[10].select(0, i));
  }
  const T* q = w[0].data_ptr<T>();  // q_inf (M, Z), contiguous
  const T tau = T(c.t_post);
  auto opts = gz.options();
  // recurrent gradients of [s_{t-1}, z_{t-1}]: through the switching network (dsz) and the systems (dzsys)
  Tensor dsz = at::zeros({n, SZ}, opts), dzsys = at::zeros({n, Z}, opts), dmv = at::empty({n, M * Z}, opts),
         dst = at::empty({n, S}, opts), tmp = at::empty({n, H}, opts);
  std::vector<T> dalpha(M), acc(Z);
  T *p_dsz = dsz.data_ptr<T>(), *p_dzsys = dzsys.data_ptr<T>();
  for (int64_t t = n_t - 1; t >= 0; --t) {
    // z_t = m_q + sqrt(v_q) eps, m_q = v_q c_z, c_z = pm_meas + mean / v_trans, v_q = 1 / (p_meas + 1 / v_trans)
    {
      const T *pgz = ptr<T>(gz, t, r0), *pgmq = ptr<T>(gmq, t, r0), *pgvq = ptr<T>(gvq, t, r0),
              *pgm = ptr<T>(gmean, t, r0), *vq = ptr<T>(VQ, t, r0), *cz = ptr<T>(CZ, t, r0),
              *mean = ptr<T>(MEAN, t, r0), *ptz = ptr<T>(PTZ, t, r0), *nz = ptr<T>(NZ, t, r0);
      T *dcz = ptr<T>(D_ZPM, t, r0), *dden = ptr<T>(D_ZP, t, r0), *dv = ptr<T>(D_VT, t, r0),
        *dmean = ptr<T>(D_MEAN, t, r0);
      for (int64_t e = 0; e < n * Z; ++e) {
        const int64_t r = e / Z, k = e % Z;
        const T dzt = pgz[e] + p_dsz[r * SZ + S + k] + p_dzsys[e], dmq = pgmq[e] + dzt;
        const T dvq = pgvq[e] + dzt * (T(0.5) * nz[e] / std::sqrt(vq[e])) + dmq * cz[e];
        dcz[e] = dmq * vq[e];
        dden[e] = -dvq * vq[e] * vq[e];
        dv[e] = -(dden[e] + dcz[e] * mean[e]) * ptz[e] * ptz[e];
        dmean[e] = pgm[e] + dcz[e] * ptz[e];
      }
    }
    // v_trans = alpha Q_inf, mean = sum_i alpha_i each_i: d alpha, d each (for the parameter
    // gradients), and sum_i alpha_i A_i^T d mean (to z_{t-1})
    const T *al = ptr<T>(ALPHA, t, r0), *pga = ptr<T>(galpha, t, r0), *dv = ptr<T>(D_VT, t, r0),
            *dmean = ptr<T>(D_MEAN, t, r0), *each = ptr<T>(EACH, t, r0);
    T* deach = ptr<T>(D_EACH, t, r0);
    at::mm_out(dmv, view(D_MEAN, t, r0, n), v_sys);
    const T* pdmv = dmv.data_ptr<T>();
    T *pdst = dst.data_ptr<T>(), *dla = c.concrete ? nullptr : ptr<T>(D_LA, t, r0);
    const T *rw = ptr<T>(RAW, t, r0), *pgr = ptr<T>(graw, t, r0), *pgs = ptr<T>(gs, t, r0),
            *pgs1 = ptr<T>(gs1, t, r0), *psa = ptr<T>(SA, t, r0), *psb = ptr<T>(SB, t, r0);
    T *draw = ptr<T>(D_RAW, t, r0), *dsa = ptr<T>(D_SA, t, r0), *dsb = ptr<T>(D_SB, t, r0);
    for (int64_t r = 0; r < n; ++r) {
      const T *a = al + r * M, *dvr = dv + r * Z, *dmr = dmean + r * Z;
      std::fill(acc.begin(), acc.end(), T(0));
      for (int64_t i = 0; i < M; ++i) {
        const T *e = each + (r * M + i) * Z, *qi = q + i * Z, *dm_i = pdmv + (r * M + i) * Z;
        T* de = deach + (r * M + i) * Z;
        T sv = 0, se = 0;
#pragma omp simd reduction(+ : sv, se)
        for (int64_t k = 0; k < Z; ++k) {
          sv += dvr[k] * qi[k];
          se += e[k] * dmr[k];
          de[k] = a[i] * dmr[k];
          acc[k] += a[i] * dm_i[k];
        }
        dalpha[i] = pga[r * M + i] + sv + se;
      }
      std::copy(acc.begin(), acc.end(), p_dzsys + r * Z);
      if (c.concrete) {  // s_t = softmax((logits + g) / tau), logits = lerp(a_meas, raw, gamma)
        T dot = 0;
        for (int64_t i = 0; i < M; ++i) dot += (pgs[r * S + i] + p_dsz[r * SZ + i] + dalpha[i]) * a[i];
        for (int64_t i = 0; i < M; ++i) {
          const int64_t e = r * S + i;
          const T dst_i = pgs[e] + p_dsz[r * SZ + i] + dalpha[i];
          const T dlog = pgs1[e] + (dst_i - dot) * a[i] / tau;
          draw[r * R + i] = pgr[r * R + i] + dlog * psb[e];
          dsa[e] = dlog * (T(1) - psb[e]);
          dsb[e] = dlog * (rw[r * R + i] - psa[e]);
        }
      } else if (c.sigmoid) {  // alpha = sigmoid(W_mix s + b)
        for (int64_t i = 0; i < M; ++i) dla[r * M + i] = dalpha[i] * a[i] * (T(1) - a[i]);
      } else {  // alpha = softmax(W_mix s + b)
        T dot = 0;
        for (int64_t i = 0; i < M; ++i) dot += dalpha[i] * a[i];
        for (int64_t i = 0; i < M; ++i) dla[r * M + i] = (dalpha[i] - dot) * a[i];
      }
    }
    if (!c.concrete) {  // s_t = m_s + sqrt(v_s) eps, the Gaussian fusion of the prior and q_meas(s)
      at::addmm_out(dst, dsz.narrow(1, 0, S), view(D_LA, t, r0, n), w_mix);
      const T *pgs2 = ptr<T>(gs2, t, r0), *pns = ptr<T>(NS, t, r0), *ps2 = ptr<T>(S2, t, r0),
              *pcs = ptr<T>(CS, t, r0), *ppts = ptr<T>(PTS, t, r0);
      for (int64_t e = 0; e < n * S; ++e) {
        const int64_t r = e / S, j = e % S;
        const T d_s = pgs[e] + pdst[e], dmqs = pgs1[e] + d_s;
        const T dvqs = pgs2[e] + d_s * (T(0.5) * pns[e] / std::sqrt(ps2[e])) + dmqs * pcs[e];
        const T dcs = dmqs * ps2[e], dden_s = -dvqs * ps2[e] * ps2[e];
        const T dvp = -(dden_s + dcs * rw[r * R + j]) * ppts[e] * ppts[e];
        const T rv = rw[r * R + S + j];
        dsa[e] = dcs;
        dsb[e] = dden_s;
        draw[r * R + j] = pgr[r * R + j] + dcs * ppts[e];
        draw[r * R + S + j] = pgr[r * R + S + j] + dvp / (T(1) + std::exp(-rv));  // softplus' = sigmoid
      }
    }
    // raw = W_out relu(blocks(pre)) + b_out, back through the residual blocks to pre
    Tensor dx = c.blocks > 0 ? view(dxo[c.blocks - 1], t, r0, n) : view(D_PRE, t, r0, n);
    at::mm_out(dx, view(D_RAW, t, r0, n), w_out);
    mask_relu(dx.data_ptr<T>(), ptr<T>(XF, t, r0), n * H);
    for (int64_t i = c.blocks - 1; i >= 0; --i) {
      Tensor dh = view(dh1[i], t, r0, n);
      at::mm_out(dh, dx, w[6 + 2 * i]);
      mask_relu(dh.data_ptr<T>(), ptr<T>(h1[i], t, r0), n * H);
      at::mm_out(tmp, dh, w[5 + 2 * i]);
      Tensor d_in = i > 0 ? view(dxo[i - 1], t, r0, n) : view(D_PRE, t, r0, n);
      T* pin = d_in.data_ptr<T>();
      const T *pdx = dx.data_ptr<T>(), *pt = tmp.data_ptr<T>(), *act = ptr<T>(xin[i], t, r0);
      for (int64_t e = 0; e < n * H; ++e) pin[e] = pdx[e] + (act[e] > 0 ? pt[e] : T(0));
      dx = d_in;
    }
    at::mm_out(dsz, dx, wg_sz_t);
  }
  Tensor dsz0 = out[12].narrow(0, r0, n);
  dsz0.copy_(dsz);
  dsz0.narrow(1, S, Z).add_(dzsys);
}

template <typename F>
void over_chunks(int64_t batch, int64_t chunks, const F& f) {
  chunks = std::max<int64_t>(1, std::min(chunks, batch));
  if (chunks == 1) {
    f(0, batch);
    return;
  }
  at::parallel_for(0, chunks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t k = begin; k < end; ++k) {
      const int64_t r0 = batch * k / chunks, r1 = batch * (k + 1) / chunks;
      f(r0, r1 - r0);
    }
  });
}

void forward_loop(std::vector<Tensor> in, std::vector<Tensor> w, std::vector<Tensor> out, bool concrete,
                  bool sigmoid, double t_post, double min_var, int64_t blocks, int64_t chunks) {
  const Cfg c{concrete, sigmoid, t_post, min_var, blocks};
  AT_DISPATCH_FLOATING_TYPES(in[0].scalar_type(), "lssm_fused_forward", [&] {
    over_chunks(in[0].size(1), chunks, [&](int64_t r0, int64_t n) { forward_rows<scalar_t>(c, in, w, out, r0, n); });
  });
}

void backward_loop(std::vector<Tensor> in, std::vector<Tensor> w, std::vector<Tensor> out, bool concrete,
                   bool sigmoid, double t_post, int64_t blocks, int64_t chunks) {
  const Cfg c{concrete, sigmoid, t_post, 0.0, blocks};
  AT_DISPATCH_FLOATING_TYPES(in[0].scalar_type(), "lssm_fused_backward", [&] {
    over_chunks(in[0].size(1), chunks, [&](int64_t r0, int64_t n) { backward_rows<scalar_t>(c, in, w, out, r0, n); });
  });
}

}  // namespace

TORCH_LIBRARY(lssm_fused, m) {
  m.def("forward_loop(Tensor[] ins, Tensor[] w, Tensor[] out, bool concrete, bool sigmoid, float t_post, "
        "float min_var, int blocks, int chunks) -> ()",
        &forward_loop);
  m.def("backward_loop(Tensor[] ins, Tensor[] w, Tensor[] out, bool concrete, bool sigmoid, float t_post, "
        "int blocks, int chunks) -> ()",
        &backward_loop);
}
