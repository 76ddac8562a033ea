// Batched Blahut-Arimoto: the loop of blahut_arimoto in lssm_cli/explore/empowerment.py
// (eq. 4.5) as a plain C function, loaded with ctypes by lssm_cli/explore/native.py.
//
// Each problem of the batch runs on its own with the numpy version's stopping rule, so a
// batch gives the numbers of solving one problem at a time. One iteration is one pass over
// the channel's rows: row i gives D_i = KL(c_i || r) with the current marginal r, the
// unnormalised update q'_i = q_i exp(D_i) and its share q'_i c_i of the next marginal; q
// and r are normalised by Z = sum_i q'_i after the pass (numpy normalises q first, then
// multiplies: the values agree to rounding, about 1e-15). Rows are copied into blocks of 8
// doubles padded with zeros (a zero column or a row with q_i = 0 adds exact zeros), exp and
// log are glibc's vector versions (libmvec, -fopenmp-simd), and the loop is compiled for
// AVX-512 (blocks of 8), AVX2 and plain x86-64 (blocks of 4), picked by the CPU at run time;
// the block width only changes the order of the sums. Build: see lssm_cli/explore/native.py.
#include <cmath>
#include <cstdint>
#include <vector>

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && defined(__linux__)
#define LSSM_X86_LEVELS 1
extern "C" {  // libmvec's vector exp and log where a loop vectorises (linked with -lmvec)
#pragma omp declare simd notinbranch
double exp(double);
#pragma omp declare simd notinbranch
double log(double);
}
#endif

namespace {

constexpr double kTiny = 1e-300;

template <int W>  // W doubles per block; unaligned loads
struct Block {
    typedef double type __attribute__((vector_size(W * 8), aligned(8)));
};

struct Work {
    std::vector<double> c;   // (n8, mv blocks) padded rows
    std::vector<double> lr;  // (mv blocks) ln r
    std::vector<double> rn;  // (2 mv blocks) the next r, unnormalised, from even and odd rows
    std::vector<double> neg_h, d, qn, q;  // (n8 each)
};

// ln of the marginal, r_j floored where a column has zeros (and in the padding)
__attribute__((always_inline)) inline void log_marginal(double* __restrict r, int64_t m) {
    for (int64_t j = 0; j < m; ++j)
        if (r[j] < kTiny) r[j] = kTiny;
#pragma omp simd
    for (int64_t j = 0; j < m; ++j) r[j] = log(r[j]);
}

template <int W, typename V>
__attribute__((always_inline)) inline double hsum(const V& a) {
    if constexpr (W == 8)
        return ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]));
    else
        return (a[0] + a[2]) + (a[1] + a[3]);
}

// One channel c (n, m), row-major. q (n): the start distribution on entry, the source at
// the stopping iteration on exit.
template <int W>
__attribute__((always_inline)) inline void solve_one(const double* __restrict c, int64_t n, int64_t m, double tol,
                                                     int64_t max_iter, double* __restrict q_io, double* capacity,
                                                     int64_t* iterations, Work& w) {
    typedef typename Block<W>::type v8;
    constexpr int64_t kW = W;
    const int64_t mv = (m + kW - 1) / kW, n8 = (n + kW - 1) / kW * kW;
    w.c.assign(n8 * mv * kW, 0.0);
    w.lr.assign(mv * kW, 0.0);
    w.rn.assign(2 * mv * kW, 0.0);
    w.neg_h.assign(n8, 0.0);
    w.d.assign(n8, 0.0);
    w.qn.assign(n8, 0.0);
    w.q.assign(n8, 0.0);
    v8* __restrict cp = reinterpret_cast<v8*>(w.c.data());
    double* __restrict lr = w.lr.data();
    v8* __restrict lrv = reinterpret_cast<v8*>(lr);
    v8* __restrict ra = reinterpret_cast<v8*>(w.rn.data());
    v8* __restrict rb = ra + mv;
    double* __restrict neg_h = w.neg_h.data();
    double* __restrict d = w.d.data();
    double* __restrict qn = w.qn.data();
    double* __restrict q = w.q.data();
    for (int64_t i = 0; i < n; ++i) {
        const double* ci = c + i * m;
        double* row = reinterpret_cast<double*>(cp + i * mv);
        double h = 0.0;
        for (int64_t j = 0; j < m; ++j) {
            row[j] = ci[j];
            if (ci[j] > 0.0) h += ci[j] * std::log(ci[j]);  // 0 ln 0 = 0
        }
        neg_h[i] = h;
        q[i] = q_io[i];
    }
    for (int64_t i = 0; i < n; ++i)  // r = q c
        for (int64_t v = 0; v < mv; ++v) lrv[v] += q[i] * cp[i * mv + v];
    log_marginal(lr, mv * kW);
    double prev = 0.0;
    for (int64_t it = 0;; ++it) {
        double est = 0.0;  // I(q) = sum_i q_i D_i
        for (int64_t v = 0; v < 2 * mv; ++v) ra[v] = v8{};
        for (int64_t i0 = 0; i0 < n8; i0 += kW) {
            for (int64_t i = i0; i < i0 + kW; ++i) {  // D_i = KL(c_i || r) >= 0
                const v8* ci = cp + i * mv;
                v8 acc = ci[0] * lrv[0];
                for (int64_t v = 1; v < mv; ++v) acc += ci[v] * lrv[v];
                d[i] = neg_h[i] - hsum<W>(acc);
            }
            for (int64_t i = i0; i < i0 + kW; ++i) est += q[i] * d[i];
            // r >= q_i c_i gives D_i <= -ln q_i, so q_i exp(D_i) <= 1 never overflows
#pragma omp simd
            for (int64_t i = i0; i < i0 + kW; ++i) d[i] = exp(d[i]);
            for (int64_t i = i0; i < i0 + kW; i += 2) {
                const double q0 = q[i] * d[i], q1 = q[i + 1] * d[i + 1];
                const v8* c0 = cp + i * mv;
                const v8* c1 = c0 + mv;
                qn[i] = q0;
                qn[i + 1] = q1;
                for (int64_t v = 0; v < mv; ++v) {
                    ra[v] += q0 * c0[v];
                    rb[v] += q1 * c1[v];
                }
            }
        }
        if (it > 0 && (std::fabs(est - prev) < tol || it >= max_iter)) {
            *capacity = est;
            *iterations = it;
            for (int64_t i = 0; i < n; ++i) q_io[i] = q[i];
            return;
        }
        prev = est;
        double z = 0.0;
        for (int64_t i = 0; i < n8; ++i) z += qn[i];
        for (int64_t i = 0; i < n8; ++i) q[i] = qn[i] / z;
        for (int64_t v = 0; v < mv; ++v) lrv[v] = (ra[v] + rb[v]) / z;
        log_marginal(lr, mv * kW);
    }
}

#define LSSM_SOLVE_ARGS                                                                                 \
    const double *c, int64_t n, int64_t m, double tol, int64_t max_iter, double *q, double *cap, int64_t *its, \
        Work &w
#ifdef LSSM_X86_LEVELS  // AVX-512 blocks of 8 where the CPU has them, else AVX2 or SSE2 blocks of 4
__attribute__((target("arch=x86-64-v4"))) void solve_v4(LSSM_SOLVE_ARGS) { solve_one<8>(c, n, m, tol, max_iter, q, cap, its, w); }
__attribute__((target("arch=x86-64-v3"))) void solve_v3(LSSM_SOLVE_ARGS) { solve_one<4>(c, n, m, tol, max_iter, q, cap, its, w); }
#endif
void solve_base(LSSM_SOLVE_ARGS) { solve_one<4>(c, n, m, tol, max_iter, q, cap, its, w); }

}  // namespace

extern "C" {

// channel (b, n, m), row-major; source (b, n): the start distributions on entry (each
// normalised), the capacity-achieving input distributions on exit; capacity (b);
// iterations (b). Needs max_iter >= 1. One thread: a step's few problems are too small to
// share out on busy cores (a second thread made a step slower on 2 shared cores).
void lssm_blahut_arimoto(const double* channel, int64_t b, int64_t n, int64_t m, double tol, int64_t max_iter,
                         double* source, double* capacity, int64_t* iterations) {
    auto solve = solve_base;
#ifdef LSSM_X86_LEVELS
    __builtin_cpu_init();
    if (__builtin_cpu_supports("x86-64-v4"))
        solve = solve_v4;
    else if (__builtin_cpu_supports("x86-64-v3"))
        solve = solve_v3;
#endif
    Work work;
    for (int64_t k = 0; k < b; ++k)
        solve(channel + k * n * m, n, m, tol, max_iter, source + k * n, capacity + k, iterations + k, work);
}
}
