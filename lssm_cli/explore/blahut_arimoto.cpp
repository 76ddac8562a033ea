// Batched Blahut-Arimoto (eq. 4.5) and the T-step channels it solves, as plain C functions
// loaded with ctypes by lssm_cli/explore/native.py:
//   lssm_blahut_arimoto   the loop of blahut_arimoto in lssm_cli/explore/empowerment.py;
//   lssm_t_step_channels  t_step_channels of the same file (candidate models that differ
//                         from a base predictive in a few rows);
//   lssm_empowerment      both in one call: each candidate's channel is built straight into
//                         the solver's padded rows and solved (what an EG step needs).
//
// Each problem runs on its own with the numpy version's stopping rule, so a batch gives the
// numbers of solving one problem at a time. For the iterations the channel is stored by blocks
// of W rows, column by column (one vector per column, lane r holding row r of the block), so no
// column padding enters them and every product is a whole-vector multiply-add: the block's
// D_i = KL(c_i || r) as -H(c_i) - sum_j c_ij ln r_j (ln r_j broadcast), q'_i = q_i exp(D_i), and
// the next marginal's lane-wise partial sums of q'_i c_ij, added across lanes once an iteration.
// kG blocks go together (their exps are independent chains; their columns are read a second
// time while still in L1). q and r are normalised by Z = sum_i q'_i after the pass (numpy
// normalises q first, then multiplies: the values agree to rounding, about 1e-15). Zero rows pad
// the inputs to whole groups of blocks (a zero row with q_i = 0 adds exact zeros); buffers are
// 64-byte aligned. exp and log are inline vector code (vexp, vlog: within 2 and 1 ulp of glibc's;
// a library call would cost every live vector register). The code is compiled for AVX-512
// (W = 8), AVX2 and plain x86-64 (W = 4), picked by the CPU at run time. Channels are built row
// by row, padded to whole vectors, as products with each candidate's (S, A S) transition matrix,
// summed over the middle state in order (numpy's BLAS may block that sum: values agree to
// rounding); where a row is at most 8 AVX-512 vectors (S <= 64) or 4 AVX2 ones (S <= 16) its
// length is a compile-time constant, so the build's accumulators stay in registers. Build:
// native.py.
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && defined(__linux__)
#define LSSM_X86_LEVELS 1
#endif

namespace {

constexpr double kTiny = 1e-300;

template <int W>  // W doubles per vector
struct Block {
    typedef double type __attribute__((vector_size(W * 8), aligned(8)));
    typedef int64_t mask __attribute__((vector_size(W * 8)));
};

// a zeroed, 64-byte aligned array of n doubles inside v
inline double* zeroed(std::vector<double>& v, int64_t n) {
    v.assign(n + 8, 0.0);
    auto p = reinterpret_cast<uintptr_t>(v.data());
    return reinterpret_cast<double*>((p + 63) & ~uintptr_t(63));
}

struct Work {
    std::vector<double> c, lr, neg_h, q, qn, bc, acc, model, rows, stage0, stage1;
    std::vector<const double*> rowp;
};

// lane r of the result: the sum of the lanes of a[r]
template <int W, typename V>
__attribute__((always_inline)) inline V transpose_sum(const V* a) {
    typedef typename Block<W>::mask M;
    if constexpr (W == 8) {
        V t[4], u[2];
        for (int k = 0; k < 4; ++k)
            t[k] = __builtin_shuffle(a[2 * k], a[2 * k + 1], M{0, 8, 2, 10, 4, 12, 6, 14}) +
                   __builtin_shuffle(a[2 * k], a[2 * k + 1], M{1, 9, 3, 11, 5, 13, 7, 15});
        for (int k = 0; k < 2; ++k)
            u[k] = __builtin_shuffle(t[2 * k], t[2 * k + 1], M{0, 1, 8, 9, 4, 5, 12, 13}) +
                   __builtin_shuffle(t[2 * k], t[2 * k + 1], M{2, 3, 10, 11, 6, 7, 14, 15});
        return __builtin_shuffle(u[0], u[1], M{0, 1, 2, 3, 8, 9, 10, 11}) +
               __builtin_shuffle(u[0], u[1], M{4, 5, 6, 7, 12, 13, 14, 15});
    } else {
        V t0 = __builtin_shuffle(a[0], a[1], M{0, 4, 2, 6}) + __builtin_shuffle(a[0], a[1], M{1, 5, 3, 7});
        V t1 = __builtin_shuffle(a[2], a[3], M{0, 4, 2, 6}) + __builtin_shuffle(a[2], a[3], M{1, 5, 3, 7});
        return __builtin_shuffle(t0, t1, M{0, 1, 4, 5}) + __builtin_shuffle(t0, t1, M{2, 3, 6, 7});
    }
}

template <int W, typename V>
__attribute__((always_inline)) inline double hsum(const V& a) {
    double s = 0.0;
    for (int k = 0; k < W; ++k) s += a[k];
    return s;
}

// exp of each lane: 2^k e^r
// with k = round(x / ln 2), r = x - k ln 2 (Cody-Waite: exact), e^r by its Taylor series to
// r^13 (|r| <= ln 2 / 2: truncation below 1e-17 relative), 2^k put into the exponent bits.
// Within a few ulp of glibc's exp on the |x| <= 700 it is used for (D_i is in [0, 691]).
template <int W, typename V>
__attribute__((always_inline)) inline V vexp(V x) {
    typedef typename Block<W>::mask M;
    const V lo = V{} - 700.0, hi = V{} + 700.0;
    x = x < lo ? lo : x;
    x = x > hi ? hi : x;
    const V shifter = V{} + 0x1.8p52;
    const V t = x * 1.4426950408889634 + shifter;  // k in the low mantissa bits
    const V k = t - shifter;
    V r = x - k * 0x1.62e42fee00000p-1;
    r = r - k * 0x1.a39ef35793c76p-33;
    // Estrin's scheme (a short dependency chain): c_i = 1 / i!
    const V r2 = r * r, r4 = r2 * r2, r8 = r4 * r4;
    const V p01 = r + 1.0, p23 = r * (1.0 / 6.0) + 0.5, p45 = r * (1.0 / 120.0) + 1.0 / 24.0;
    const V p67 = r * (1.0 / 5040.0) + 1.0 / 720.0, p89 = r * (1.0 / 362880.0) + 1.0 / 40320.0;
    const V p1011 = r * (1.0 / 39916800.0) + 1.0 / 3628800.0, p1213 = r * (1.0 / 6227020800.0) + 1.0 / 479001600.0;
    const V q0 = p23 * r2 + p01, q1 = p67 * r2 + p45, q2 = p1011 * r2 + p89;
    const V o0 = q1 * r4 + q0, o1 = p1213 * r4 + q2;
    const V p = o1 * r8 + o0;
    const M bits = ((M)t - (M)shifter + 1023) << 52;
    return p * (V)bits;
}

// ln of each lane for normal positive x (fdlibm's log: x = 2^k m, m in [sqrt(2)/2, sqrt(2)),
// f = m - 1, s = f / (2 + f), ln(1 + f) = f - f^2/2 + s (f^2/2 + R(s^2)); under 1 ulp there)
template <int W, typename V>
__attribute__((always_inline)) inline V vlog(V x) {
    typedef typename Block<W>::mask M;
    const M bits = (M)x;
    V m = (V)((bits & 0x000fffffffffffffLL) | 0x3ff0000000000000LL);
    V dk = (V)((bits >> 52) | 0x4330000000000000LL) - (0x1.0p52 + 1023.0);
    const M big = m > 1.4142135623730951;
    m = big ? m * 0.5 : m;
    dk = big ? dk + 1.0 : dk;
    const V f = m - 1.0, s = f / (f + 2.0), z = s * s, w = z * z;
    const V t1 = w * ((w * 1.531383769920937332e-01 + 2.222219843214978396e-01) * w + 3.999999999940941908e-01);
    const V t2 = z * (((w * 1.479819860511658591e-01 + 1.818357216161805012e-01) * w + 2.857142874366239149e-01) * w + 6.666666666666735130e-01);
    const V hfsq = 0.5 * f * f;
    return dk * 6.93147180369123816490e-01 - ((hfsq - (s * (hfsq + (t1 + t2)) + dk * 1.90821492927058770002e-10)) - f);
}

// ln of the marginal, r_j floored where a column has zeros (and in the padding); m whole vectors
template <int W>
__attribute__((always_inline)) inline void log_marginal(double* __restrict r, int64_t m) {
    typedef typename Block<W>::type V;
    V* rv = reinterpret_cast<V*>(r);
    const V tiny = V{} + kTiny;
    for (int64_t v = 0; v < m / W; ++v) rv[v] = vlog<W>(rv[v] < tiny ? tiny : rv[v]);
}

// Problems with n inputs and m outputs. Rows are built padded to NV vectors (NV = 0: the
// runtime nv), then packed by block for the iterations (pack).
template <int W, int NV>
struct Solver {
    typedef typename Block<W>::type V;
    static constexpr int64_t kW = W;
    static constexpr int64_t kG = 4;  // blocks whose exps are taken together (independent chains)
    int64_t n, m, nv, ld, nb, nbp;
    double *c, *lr, *neg_h, *q, *qn, *bc, *accb;

    __attribute__((always_inline)) Solver(int64_t n_, int64_t m_, Work& w)
        : n(n_), m(m_), nv(NV > 0 ? NV : (m_ + kW - 1) / kW), ld(nv * kW), nb((n_ + kW - 1) / kW),
          nbp((nb + kG - 1) / kG * kG) {
        c = zeroed(w.c, nb * kW * ld);
        lr = zeroed(w.lr, ld);
        neg_h = zeroed(w.neg_h, nbp * kW);
        q = zeroed(w.q, nbp * kW);
        qn = zeroed(w.qn, nbp * kW);
        bc = zeroed(w.bc, nbp * m * kW);
        accb = zeroed(w.acc, ld * kW);
    }
    __attribute__((always_inline)) int64_t blocks() const { return NV > 0 ? NV : nv; }
    __attribute__((always_inline)) double* row(int64_t i) { return c + i * ld; }

    // -sum_j c_ij ln c_ij of every row (0 ln 0 = 0), W rows at once; call after pack
    __attribute__((always_inline)) void entropies() {
        const V* cp = reinterpret_cast<const V*>(bc);
        V* hv = reinterpret_cast<V*>(neg_h);
        const V tiny = V{} + kTiny;
        for (int64_t b = 0; b < nbp; ++b) {
            V h = V{};
            for (int64_t j = 0; j < m; ++j) {
                const V cj = cp[b * m + j];
                const V l = vlog<W>(cj > tiny ? cj : tiny);
                h += cj > 0.0 ? cj * l : V{};
            }
            hv[b] = h;
        }
    }

    // the padded rows by block of W rows, column by column: (nbp, m, W), lane r = row r of the
    // block (zero rows pad n to nbp blocks, a multiple of kG)
    __attribute__((always_inline)) void pack() {
        for (int64_t i = 0; i < n; ++i) {
            const double* ri = row(i);
            double* dst = bc + (i / kW) * m * kW + i % kW;
            for (int64_t j = 0; j < m; ++j) dst[j * kW] = ri[j];
        }
    }

    // q_io (n): the start distribution on entry, the source at the stopping iteration on exit
    __attribute__((always_inline)) void solve(double tol, int64_t max_iter, double* q_io, double* capacity,
                                              int64_t* iterations) {
        const int64_t mp = (m + kW - 1) / kW * kW;  // columns of acc, a whole number of vectors
        const V* __restrict cp = reinterpret_cast<const V*>(bc);
        V* __restrict acc = reinterpret_cast<V*>(accb);
        V* __restrict qv = reinterpret_cast<V*>(q);
        V* __restrict qnv = reinterpret_cast<V*>(qn);
        V* __restrict lrv = reinterpret_cast<V*>(lr);
        const V* __restrict hv = reinterpret_cast<const V*>(neg_h);
        const V* cr = reinterpret_cast<const V*>(c);
        for (int64_t i = 0; i < n; ++i) q[i] = q_io[i];
        for (int64_t i = 0; i < n; ++i)  // r = q c
            for (int64_t v = 0; v < nv; ++v) lrv[v] += q[i] * cr[i * nv + v];
        log_marginal<W>(lr, ld);
        double prev = 0.0;
        for (int64_t it = 0;; ++it) {
            V est = V{}, zs = V{};
            for (int64_t j = 0; j < m; ++j) acc[j] = V{};
            for (int64_t b0 = 0; b0 < nbp; b0 += kG) {
                const V* blk = cp + b0 * m;
                V p0[kG], p1[kG], d[kG];
                for (int g = 0; g < kG; ++g) p0[g] = p1[g] = V{};
                int64_t j = 0;
                for (; j + 1 < m; j += 2) {  // D_i's dot products, lane by lane (two partial sums)
                    const double l0 = lr[j], l1 = lr[j + 1];
                    for (int g = 0; g < kG; ++g) {
                        p0[g] += blk[g * m + j] * l0;
                        p1[g] += blk[g * m + j + 1] * l1;
                    }
                }
                if (j < m)
                    for (int g = 0; g < kG; ++g) p0[g] += blk[g * m + j] * lr[j];
                for (int g = 0; g < kG; ++g) {
                    d[g] = hv[b0 + g] - (p0[g] + p1[g]);  // D_i = KL(c_i || r) >= 0
                    est += qv[b0 + g] * d[g];              // I(q) = sum_i q_i D_i
                }
                // r >= q_i c_i gives D_i <= -ln q_i, so q_i exp(D_i) <= 1 never overflows
                V qb[kG];
                for (int g = 0; g < kG; ++g) {
                    qb[g] = qv[b0 + g] * vexp<W>(d[g]);
                    qnv[b0 + g] = qb[g];
                    zs += qb[g];
                }
                for (j = 0; j < m; ++j) {  // the next marginal, lane by lane
                    V t = acc[j];
                    for (int g = 0; g < kG; ++g) t += qb[g] * blk[g * m + j];
                    acc[j] = t;
                }
            }
            const double estv = hsum<W>(est);
            if (it > 0 && (std::fabs(estv - prev) < tol || it >= max_iter)) {
                *capacity = estv;
                *iterations = it;
                for (int64_t i = 0; i < n; ++i) q_io[i] = q[i];
                return;
            }
            prev = estv;
            const double iz = 1.0 / hsum<W>(zs);
            for (int64_t b = 0; b < nbp; ++b) qv[b] = qnv[b] * iz;
            for (int64_t j0 = 0; j0 < mp; j0 += kW) lrv[j0 / kW] = transpose_sum<W>(acc + j0) * iz;
            log_marginal<W>(lr, ld);
        }
    }
};

// What a call asks for: solve given channels, build channels, or both (see extern "C").
struct Call {
    int kind;  // 0 solve, 1 build, 2 build and solve
    const double* channel;  // kind 0: (b, n, m)
    int64_t b, n, m;
    const double* pred;  // kinds 1, 2: (S, A, S) base predictive; n = A^T, m = S
    int64_t num_actions, horizon;
    const int64_t* states;  // (b)
    const int64_t* rows;    // (b, J, 2), -1 padding
    int64_t j;
    const double* new_rows;  // (b, J, S)
    double tol;
    int64_t max_iter;
    double* source;  // kinds 0, 2: (b, n) start distributions in, sources out
    double* capacity;
    int64_t* iterations;
    double* out;  // kind 1: (b, n, m) channels
};

// The T-step channel of candidate k (Call's rows replaced in the base model) into the
// solver's rows: P[s] then T-1 products with the candidate's (S, A S) transition matrix.
template <int W, int MV>
__attribute__((always_inline)) inline void build(Solver<W, MV>& sv, const Call& call, int64_t k, const double* model,
                                                 double* new_rows, Work& w) {
    typedef typename Block<W>::type V;
    const int64_t s_n = call.m, a_n = call.num_actions, ld = sv.ld, nv = sv.blocks();
    const double** rowp = w.rowp.data();
    for (int64_t i = 0; i < s_n * a_n; ++i) rowp[i] = model + i * ld;
    for (int64_t jj = 0; jj < call.j; ++jj) {
        const int64_t* pair = call.rows + (k * call.j + jj) * 2;
        if (pair[0] < 0) continue;
        double* dst = new_rows + jj * ld;
        std::memcpy(dst, call.new_rows + (k * call.j + jj) * s_n, s_n * sizeof(double));
        rowp[pair[0] * a_n + pair[1]] = dst;
    }
    const int64_t s = call.states[k];
    double* cur = call.horizon == 1 ? nullptr : zeroed(w.stage0, call.n / a_n * ld);
    double* first = call.horizon == 1 ? sv.row(0) : cur;
    for (int64_t a = 0; a < a_n; ++a) std::memcpy(first + a * ld, rowp[s * a_n + a], ld * sizeof(double));
    int64_t rows_now = a_n;
    for (int64_t t = 2; t <= call.horizon; ++t) {
        double* dst = t == call.horizon ? sv.row(0) : zeroed(t % 2 ? w.stage0 : w.stage1, rows_now * a_n * ld);
        for (int64_t x = 0; x < rows_now; ++x) {
            const double* xr = cur + x * ld;
            for (int64_t a = 0; a < a_n; ++a) {
                V acc[MV > 0 ? MV : 1];
                V* ac = MV > 0 ? acc : reinterpret_cast<V*>(dst + (x * a_n + a) * ld);
                for (int64_t v = 0; v < nv; ++v) ac[v] = V{};
                for (int64_t sp = 0; sp < s_n; ++sp) {
                    const double wgt = xr[sp];
                    const V* pr = reinterpret_cast<const V*>(rowp[sp * a_n + a]);
                    for (int64_t v = 0; v < nv; ++v) ac[v] += wgt * pr[v];
                }
                if constexpr (MV > 0) std::memcpy(dst + (x * a_n + a) * ld, acc, ld * sizeof(double));
            }
        }
        cur = dst;
        rows_now *= a_n;
    }
}

template <int W, int MV>
__attribute__((always_inline)) inline void run(const Call& call, Work& w) {
    Solver<W, MV> sv(call.n, call.m, w);
    double *model = nullptr, *new_rows = nullptr;
    if (call.kind != 0) {  // the base model with rows padded to ld (zeros beyond S)
        const int64_t s_n = call.m, ld = sv.ld;
        model = zeroed(w.model, s_n * call.num_actions * ld);
        for (int64_t i = 0; i < s_n * call.num_actions; ++i)
            std::memcpy(model + i * ld, call.pred + i * s_n, s_n * sizeof(double));
        new_rows = zeroed(w.rows, (call.j > 0 ? call.j : 1) * ld);
        w.rowp.assign(s_n * call.num_actions, nullptr);
    }
    for (int64_t k = 0; k < call.b; ++k) {
        if (k > 0) std::memset(sv.c, 0, sv.nb * sv.kW * sv.ld * sizeof(double));
        if (call.kind == 0) {
            const double* ck = call.channel + k * call.n * call.m;
            for (int64_t i = 0; i < call.n; ++i) std::memcpy(sv.row(i), ck + i * call.m, call.m * sizeof(double));
        } else {
            build<W, MV>(sv, call, k, model, new_rows, w);
        }
        if (call.kind == 1) {
            double* ok = call.out + k * call.n * call.m;
            for (int64_t i = 0; i < call.n; ++i) std::memcpy(ok + i * call.m, sv.row(i), call.m * sizeof(double));
            continue;
        }
        std::memset(sv.lr, 0, sv.ld * sizeof(double));
        sv.pack();
        sv.entropies();
        sv.solve(call.tol, call.max_iter, call.source + k * call.n, call.capacity + k, call.iterations + k);
    }
}

// the row length as a compile-time constant up to MAX vectors (registers: 32 with AVX-512,
// 16 with AVX2), else the runtime length
template <int W, int MAX>
__attribute__((always_inline)) inline void run_any(const Call& call) {
    static thread_local Work w;  // buffers kept between calls (no allocation, no page faults)
    const int64_t mv = (call.m + W - 1) / W;
    if constexpr (MAX >= 8) {
        switch (mv) {
            case 5: return run<W, 5>(call, w);
            case 6: return run<W, 6>(call, w);
            case 7: return run<W, 7>(call, w);
            case 8: return run<W, 8>(call, w);
        }
    }
    if constexpr (MAX >= 4) {
        switch (mv) {
            case 1: return run<W, 1>(call, w);
            case 2: return run<W, 2>(call, w);
            case 3: return run<W, 3>(call, w);
            case 4: return run<W, 4>(call, w);
        }
    }
    run<W, 0>(call, w);
}

#ifdef LSSM_X86_LEVELS  // AVX-512 vectors of 8 where the CPU has them, else AVX2 or SSE2 vectors of 4
__attribute__((target("arch=x86-64-v4"), flatten)) void run_v4(const Call& call) { run_any<8, 8>(call); }
__attribute__((target("arch=x86-64-v3"), flatten)) void run_v3(const Call& call) { run_any<4, 4>(call); }
#endif
__attribute__((flatten)) void run_base(const Call& call) { run_any<4, 0>(call); }

int forced_level = 0;  // lssm_force_level

void dispatch(const Call& call) {
#ifdef LSSM_X86_LEVELS
    __builtin_cpu_init();
    const bool v4 = __builtin_cpu_supports("x86-64-v4"), v3 = __builtin_cpu_supports("x86-64-v3");
    if (v4 && (forced_level == 0 || forced_level == 4)) return run_v4(call);
    if (v3 && (forced_level == 0 || forced_level == 3)) return run_v3(call);
#endif
    run_base(call);
}

}  // namespace

extern "C" {

// Tests: 4, 3 or 1 runs the AVX-512, AVX2 or baseline code where the CPU has it (else the
// next level down), 0 picks by the CPU (the default). Returns the level the CPU allows.
int lssm_force_level(int level) {
    forced_level = level;
#ifdef LSSM_X86_LEVELS
    __builtin_cpu_init();
    return __builtin_cpu_supports("x86-64-v4") ? 4 : __builtin_cpu_supports("x86-64-v3") ? 3 : 1;
#else
    return 1;
#endif
}

// channel (b, n, m), row-major; source (b, n): the start distributions on entry (each
// normalised), the capacity-achieving input distributions on exit; capacity (b);
// iterations (b). Needs max_iter >= 1. One thread: a step's few problems are too small to
// share out on busy cores (a second thread made a step slower on 2 shared cores).
void lssm_blahut_arimoto(const double* channel, int64_t b, int64_t n, int64_t m, double tol, int64_t max_iter,
                         double* source, double* capacity, int64_t* iterations) {
    Call call{};
    call.kind = 0, call.channel = channel, call.b = b, call.n = n, call.m = m, call.tol = tol;
    call.max_iter = max_iter, call.source = source, call.capacity = capacity, call.iterations = iterations;
    dispatch(call);
}

// pred (S, A, S); states (b); rows (b, J, 2) (state, action) pairs replaced in candidate k,
// -1 for padding; new_rows (b, J, S); out (b, A^T, S), sequences in lexicographic order.
void lssm_t_step_channels(const double* pred, int64_t num_states, int64_t num_actions, int64_t horizon,
                          const int64_t* states, int64_t b, const int64_t* rows, int64_t j, const double* new_rows,
                          double* out) {
    Call call{};
    call.kind = 1, call.pred = pred, call.m = num_states, call.num_actions = num_actions, call.horizon = horizon;
    call.n = 1;
    for (int64_t t = 0; t < horizon; ++t) call.n *= num_actions;
    call.states = states, call.b = b, call.rows = rows, call.j = j, call.new_rows = new_rows, call.out = out;
    dispatch(call);
}

// lssm_t_step_channels' arguments, then lssm_blahut_arimoto's (source (b, A^T)).
void lssm_empowerment(const double* pred, int64_t num_states, int64_t num_actions, int64_t horizon,
                      const int64_t* states, int64_t b, const int64_t* rows, int64_t j, const double* new_rows,
                      double tol, int64_t max_iter, double* source, double* capacity, int64_t* iterations) {
    Call call{};
    call.kind = 2, call.pred = pred, call.m = num_states, call.num_actions = num_actions, call.horizon = horizon;
    call.n = 1;
    for (int64_t t = 0; t < horizon; ++t) call.n *= num_actions;
    call.states = states, call.b = b, call.rows = rows, call.j = j, call.new_rows = new_rows, call.tol = tol;
    call.max_iter = max_iter, call.source = source, call.capacity = capacity, call.iterations = iterations;
    dispatch(call);
}
}
