// SSNet's self-attention on the CPU as XLA FFI kernels, a forward and two backwards (built and loaded by
// zson_jax/kernels.py; models/layers.py holds the XLA formulation they replace and the custom VJP).
//
// y = softmax(q k^T) v with q = x Wq, k = x Wk, v = x Wv over (B, n, d) float32 inputs and (d, d) weights,
// one environment at a time: its projections and its (n, n) weights, a 93 x 93 block, stay in L1 and are
// never written to memory, where XLA:CPU runs the same math as batched products with an inner size of 5 at
// about 10 GFLOP/s; the weights' gradient is summed over each weight set's environments in a fixed order
// (the same bits for any thread count and schedule). The forward also returns each row's log-sum-exp,
// from which the backward recomputes the weights in one pass. Every loop runs 16 rows or 16 keys in the
// vector lanes, so that no sum runs across lanes in the inner loops.
// Most of SSNet's rows are classes out of view, whose inputs are 0 but for the last (the cosine to the target):
// such a key's k and v are that cosine times the last rows of Wk and Wv, so its score for row i is
// cos_j (q_i . wk) and its share of y_i and of the gradients reduces to scalars per row. The loops over these
// keys (`cs`) take one product per pair where a general key (`vis`, any other input) takes 5 per product; the
// backward takes that way when the input's gradient is not asked for (BackwardWeights: SSNet's input is data).
// The sums run in another order than XLA's and exp is a polynomial (about 1 ulp): results agree with the
// XLA path to float32 rounding, not bit for bit (tests/test_kernels.py states the tolerance).
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <thread>
#include <type_traits>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kMaxD = 8;  // the widest feature size the kernel takes (SSNet: 5)
constexpr int kLanes = 16;    // rows or keys per block: one AVX-512 vector of float32

// exp(x) for x <= 0 and NaN (the softmax's shifted scores): Cephes' range reduction and polynomial, written
// branch-free so that the compiler vectorizes the loops that call it. NaN stays NaN; below -87.3 it is 0.
inline float ExpNonPositive(float x) {
  const float lo = -87.3f;
  const bool under = x < lo;
  x = under ? lo : x;
  // n = round(x / ln 2) by the 1.5 * 2^23 trick (floor and int-float bit casts through memory do not vectorize)
  const float big = 12582912.0f;
  const float fx = (x * 1.44269504088896341f + big) - big;
  float r = x - fx * 0.693359375f;
  r = r - fx * -2.12194440e-4f;
  const float r2 = r * r;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r2 + r + 1.0f;
  const int32_t e = static_cast<int32_t>(fx) + 127;  // >= 1 for x >= -87.3
  const float scale = __builtin_bit_cast(float, static_cast<uint32_t>(e) << 23);
  const float out = p * scale;
  return under ? 0.0f : out;
}

struct Shape {
  int64_t B, n, d, np;  // np: n rounded up to kLanes
};

// Per-thread scratch, every (d, np) array transposed (a column of d values per row, the padding zero): one
// environment's input, its projections and their gradients, the input's gradient; a block's scores, dq's
// partial sums (the backward's without dx: dk's and dv's), the rows' dy . y.
// The keys sorted out by Classify: `vis` the general ones' indices, `cs` the last input of those out of view
// (the loops over them need nothing else).
struct Scratch {
  std::vector<float> xt, qt, kt, vt, dqt, dkt, dvt, dxt, pad, s, dqv, dot, cs;
  std::vector<int64_t> vis;
  int64_t nvis = 0, ninv = 0;
  float cs_max = -INFINITY, cs_min = INFINITY;  // over `cs` (NaN skipped)
  explicit Scratch(const Shape& sh)
      : xt(sh.d * sh.np), qt(sh.d * sh.np), kt(sh.d * sh.np), vt(sh.d * sh.np), dqt(sh.d * sh.np),
        dkt(sh.d * sh.np), dvt(sh.d * sh.np), dxt(sh.d * sh.np), pad(sh.np, -INFINITY), s(sh.n * kLanes),
        dqv(2 * sh.n * sh.d * kLanes), dot(sh.n), cs(sh.n), vis(sh.n) {
    std::fill(pad.begin(), pad.begin() + sh.n, 0.0f);  // the padded keys score -inf: weight 0
  }
};

// Sorts one environment's keys: out of view those whose first d - 1 inputs are exactly 0 (NaN is not), `vis` the rest.
template <int D>
void Classify(const float* x, Scratch& sc, const Shape& sh) {
  sc.nvis = sc.ninv = 0;
  sc.cs_max = -INFINITY;
  sc.cs_min = INFINITY;
  for (int64_t j = 0; j < sh.n; ++j) {
    bool out = true;
    for (int c = 0; c < D - 1; ++c) out = out && x[j * D + c] == 0.0f;
    if (out) {
      const float c = x[j * D + D - 1];
      sc.cs_max = c > sc.cs_max ? c : sc.cs_max;
      sc.cs_min = c < sc.cs_min ? c : sc.cs_min;
      sc.cs[sc.ninv++] = c;
    } else {
      sc.vis[sc.nvis++] = j;
    }
  }
}

// x (n, d) -> xt (d, np), the padding zero.
inline void Transpose(const float* x, float* xt, const Shape& sh) {
  std::fill(xt, xt + sh.d * sh.np, 0.0f);
  for (int64_t j = 0; j < sh.n; ++j)
    for (int64_t c = 0; c < sh.d; ++c) xt[c * sh.np + j] = x[j * sh.d + c];
}

// qt, kt, vt = (x w[0])^T, (x w[1])^T, (x w[2])^T from xt: the rows in the lanes, each weight (a dense layer's
// kernel: in, out) broadcast.
template <int D>
void Project(const float* w, Scratch& sc, int64_t np) {
  float* out[3] = {sc.qt.data(), sc.kt.data(), sc.vt.data()};
  const float* xt = sc.xt.data();
  for (int m = 0; m < 3; ++m)
    for (int o = 0; o < D; ++o) {
      float* t = out[m] + o * np;
      const float* wm = w + m * D * D;
#pragma omp simd
      for (int64_t j = 0; j < np; ++j) {
        float a = wm[o] * xt[j];
        for (int c = 1; c < D; ++c) a += wm[c * D + o] * xt[c * np + j];
        t[j] = a;
      }
    }
}

// One environment's y and log-sum-exp, kLanes query rows at a time in the lanes and the keys one by one (their
// D values broadcast, or an out-of-view key's cosine): first the general keys' scores (they wait in w.s) and
// the rows' max, then the exps and their products with V.
template <int D>
void ForwardEnv(const float* wts, float* y, float* lse, Scratch& w, const Shape& sh) {
  constexpr int L = kLanes;
  const int64_t n = sh.n, np = sh.np, nv = w.nvis, ni = w.ninv;
  const float *qt = w.qt.data(), *kt = w.kt.data(), *vt = w.vt.data(), *cs = w.cs.data();
  const float *wk = wts + D * D + (D - 1) * D, *wv = wts + 2 * D * D + (D - 1) * D;  // Wk's, Wv's last rows
  const int64_t* vis = w.vis.data();
  float* S = w.s.data();
  for (int64_t i0 = 0; i0 < n; i0 += L) {
    const int64_t rows = std::min<int64_t>(L, n - i0);
    float qb[D][L];  // the block's queries; rows past n (the padding) score 0 and are not written
    for (int c = 0; c < D; ++c)
#pragma omp simd
      for (int l = 0; l < L; ++l) qb[c][l] = qt[c * np + i0 + l];
    float m[L], al[L];  // al: q . wk, an out-of-view key's score over its cosine
#pragma omp simd
    for (int l = 0; l < L; ++l) {
      m[l] = -INFINITY;
      float a = qb[0][l] * wk[0];
      for (int c = 1; c < D; ++c) a += qb[c][l] * wk[c];
      al[l] = a;
    }
    for (int64_t jj = 0; jj < nv; ++jj) {
      float kj[D];
      for (int c = 0; c < D; ++c) kj[c] = kt[c * np + vis[jj]];
      float* sj = S + jj * L;
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        float a = qb[0][l] * kj[0];
        for (int c = 1; c < D; ++c) a += qb[c][l] * kj[c];
        sj[l] = a;
        m[l] = a > m[l] ? a : m[l];  // a NaN score is skipped here and comes back through exp(NaN - m)
      }
    }
    if (ni > 0)  // rounding is monotone: the largest of al cos_j is al times the largest or the smallest cosine
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        const float a = al[l] >= 0.0f ? al[l] * w.cs_max : al[l] * w.cs_min;
        m[l] = a > m[l] ? a : m[l];
      }
    float acc[D][L], sum[L], ac[L];  // ac: the out-of-view keys' weights times their cosines
#pragma omp simd
    for (int l = 0; l < L; ++l) {
      sum[l] = 0.0f;
      ac[l] = 0.0f;
      for (int c = 0; c < D; ++c) acc[c][l] = 0.0f;
    }
    for (int64_t jj = 0; jj < nv; ++jj) {
      float vj[D];
      for (int c = 0; c < D; ++c) vj[c] = vt[c * np + vis[jj]];
      const float* sj = S + jj * L;
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        const float e = ExpNonPositive(sj[l] - m[l]);
        sum[l] += e;
        for (int c = 0; c < D; ++c) acc[c][l] += e * vj[c];
      }
    }
    for (int64_t jj = 0; jj < ni; ++jj) {
      const float cj = cs[jj];
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        const float e = ExpNonPositive(al[l] * cj - m[l]);
        sum[l] += e;
        ac[l] += e * cj;
      }
    }
    for (int l = 0; l < rows; ++l) {
      const float inv = 1.0f / sum[l];
      for (int c = 0; c < D; ++c) y[(i0 + l) * D + c] = (acc[c][l] + ac[l] * wv[c]) * inv;
      lse[i0 + l] = m[l] + std::log(sum[l]);
    }
  }
}

// One environment's dq, dk, dv (into w.dqt, w.dkt, w.dvt), kLanes keys at a time in the lanes: a block's K
// and V and its dK and dV accumulators stay in registers over all the rows, whose weights come back from the
// log-sum-exp in one pass; each row's dq waits as D vectors of partial sums (w.dqv) until the last block, then
// is summed across lanes.
template <int D>
void BackwardEnv(const float* y, const float* lse, const float* dy, Scratch& w, const Shape& sh) {
  constexpr int L = kLanes;
  const int64_t n = sh.n, np = sh.np;
  const float *qt = w.qt.data(), *kt = w.kt.data(), *vt = w.vt.data(), *pad = w.pad.data();
  float *dqv = w.dqv.data(), *dots = w.dot.data(), *dqt = w.dqt.data();
  for (int64_t i = 0; i < n; ++i) {  // sum_j p_ij dp_ij = dy_i . y_i
    float a = 0.0f;
    for (int c = 0; c < D; ++c) a += dy[i * D + c] * y[i * D + c];
    dots[i] = a;
  }
  std::fill(w.dqv.begin(), w.dqv.end(), 0.0f);
  for (int64_t j0 = 0; j0 < np; j0 += L) {
    float kb[D][L], vb[D][L], dkb[D][L], dvb[D][L], pb[L];
    for (int c = 0; c < D; ++c)
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        kb[c][l] = kt[c * np + j0 + l];
        vb[c][l] = vt[c * np + j0 + l];
        dkb[c][l] = 0.0f;
        dvb[c][l] = 0.0f;
      }
#pragma omp simd
    for (int l = 0; l < L; ++l) pb[l] = pad[j0 + l];
    for (int64_t i = 0; i < n; ++i) {
      float qi[D];
      for (int c = 0; c < D; ++c) qi[c] = qt[c * np + i];
      const float* gi = dy + i * D;
      const float li = lse[i], dot = dots[i];
      float* dqi = dqv + i * D * L;
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        float a = pb[l], dp = 0.0f;
        for (int c = 0; c < D; ++c) {
          a += qi[c] * kb[c][l];
          dp += gi[c] * vb[c][l];
        }
        const float p = ExpNonPositive(a - li);
        const float ds = p * (dp - dot);
        for (int c = 0; c < D; ++c) {
          dkb[c][l] += ds * qi[c];
          dvb[c][l] += p * gi[c];
          dqi[c * L + l] += ds * kb[c][l];
        }
      }
    }
    for (int c = 0; c < D; ++c)  // the padded keys' lanes hold 0 (their weights are 0)
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        w.dkt[c * np + j0 + l] = dkb[c][l];
        w.dvt[c * np + j0 + l] = dvb[c][l];
      }
  }
  std::fill(w.dqt.begin(), w.dqt.end(), 0.0f);
  for (int64_t i = 0; i < n; ++i)
    for (int c = 0; c < D; ++c) {
      float a = 0.0f;
#pragma omp simd reduction(+ : a)
      for (int l = 0; l < L; ++l) a += dqv[(i * D + c) * L + l];
      dqt[c * np + i] = a;
    }
}

// BackwardEnv without the input's gradient, kLanes rows at a time in the lanes and the keys one by one (as in
// ForwardEnv): dq (into w.dqt), the general keys' dk and dv (into w.dkt, w.dvt; the out-of-view keys' columns
// 0), and into ak, av (D each) the out-of-view keys' share of the last rows of dWk and dWv, sum_j cos_j dk_j =
// sum_i gam_i q_i and sum_j cos_j dv_j = sum_i del_i dy_i, where gam_i and del_i are row i's sums over those
// keys of cos_j ds_ij and cos_j p_ij; their share of dq_i is gam_i wk. A general key's dk and dv wait as D
// vectors of partial sums over the rows (w.dqv) until the last block, then are summed across lanes.
template <int D>
void BackwardWeightsEnv(const float* wts, const float* y, const float* lse, const float* dy, Scratch& w,
                        const Shape& sh, float* ak, float* av) {
  constexpr int L = kLanes;
  const int64_t n = sh.n, np = sh.np, nv = w.nvis, ni = w.ninv;
  const float *qt = w.qt.data(), *kt = w.kt.data(), *vt = w.vt.data(), *cs = w.cs.data();
  const float *wk = wts + D * D + (D - 1) * D, *wv = wts + 2 * D * D + (D - 1) * D;
  const int64_t* vis = w.vis.data();
  float *dkv = w.dqv.data(), *dqt = w.dqt.data();
  float* dvv = dkv + nv * D * L;  // dk's partial sums for the general keys, then dv's
  std::fill(dkv, dkv + 2 * nv * D * L, 0.0f);
  float akv[D][L], avv[D][L];
  for (int c = 0; c < D; ++c)
#pragma omp simd
    for (int l = 0; l < L; ++l) akv[c][l] = avv[c][l] = 0.0f;
  for (int64_t i0 = 0; i0 < n; i0 += L) {
    const int64_t rows = std::min<int64_t>(L, n - i0);
    float qb[D][L], gb[D][L], dqb[D][L], al[L], be[L], li[L], dt[L], ga[L], de[L];
    for (int l = 0; l < L; ++l) {  // rows past n: q = dy = 0, so they add nothing
      const bool in = l < rows;
      float dot = 0.0f;
      for (int c = 0; c < D; ++c) {
        qb[c][l] = qt[c * np + i0 + l];
        gb[c][l] = in ? dy[(i0 + l) * D + c] : 0.0f;
        dot += in ? gb[c][l] * y[(i0 + l) * D + c] : 0.0f;  // sum_j p_ij dp_ij = dy_i . y_i
      }
      li[l] = in ? lse[i0 + l] : 0.0f;
      dt[l] = dot;
    }
#pragma omp simd
    for (int l = 0; l < L; ++l) {
      float a = qb[0][l] * wk[0], b = gb[0][l] * wv[0];
      for (int c = 1; c < D; ++c) {
        a += qb[c][l] * wk[c];
        b += gb[c][l] * wv[c];
      }
      al[l] = a;  // the score over the cosine, as in ForwardEnv
      be[l] = b;  // dy_i . v_j over the cosine
      ga[l] = 0.0f;
      de[l] = 0.0f;
      for (int c = 0; c < D; ++c) dqb[c][l] = 0.0f;
    }
    for (int64_t jj = 0; jj < nv; ++jj) {
      float kj[D], vj[D];
      for (int c = 0; c < D; ++c) {
        kj[c] = kt[c * np + vis[jj]];
        vj[c] = vt[c * np + vis[jj]];
      }
      float *dk = dkv + jj * D * L, *dv = dvv + jj * D * L;
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        float a = qb[0][l] * kj[0], dp = gb[0][l] * vj[0];
        for (int c = 1; c < D; ++c) {
          a += qb[c][l] * kj[c];
          dp += gb[c][l] * vj[c];
        }
        const float p = ExpNonPositive(a - li[l]);
        const float ds = p * (dp - dt[l]);
        for (int c = 0; c < D; ++c) {
          dqb[c][l] += ds * kj[c];
          dk[c * L + l] += ds * qb[c][l];
          dv[c * L + l] += p * gb[c][l];
        }
      }
    }
    for (int64_t jj = 0; jj < ni; ++jj) {
      const float cj = cs[jj];
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        const float p = ExpNonPositive(al[l] * cj - li[l]);
        const float ds = p * (be[l] * cj - dt[l]);
        ga[l] += ds * cj;
        de[l] += p * cj;
      }
    }
    for (int c = 0; c < D; ++c)
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        akv[c][l] += ga[l] * qb[c][l];
        avv[c][l] += de[l] * gb[c][l];
        dqb[c][l] += ga[l] * wk[c];
      }
    for (int c = 0; c < D; ++c)  // the padding rows' dq: qt's padding is 0 where ProjectBack reads it
#pragma omp simd
      for (int l = 0; l < L; ++l) dqt[c * np + i0 + l] = l < rows ? dqb[c][l] : 0.0f;
  }
  std::fill(w.dkt.begin(), w.dkt.end(), 0.0f);
  std::fill(w.dvt.begin(), w.dvt.end(), 0.0f);
  for (int64_t jj = 0; jj < nv; ++jj)
    for (int c = 0; c < D; ++c) {
      float a = 0.0f, b = 0.0f;
#pragma omp simd reduction(+ : a, b)
      for (int l = 0; l < L; ++l) {
        a += dkv[(jj * D + c) * L + l];
        b += dvv[(jj * D + c) * L + l];
      }
      w.dkt[c * np + vis[jj]] = a;
      w.dvt[c * np + vis[jj]] = b;
    }
  for (int c = 0; c < D; ++c) {
    float a = 0.0f, b = 0.0f;
#pragma omp simd reduction(+ : a, b)
    for (int l = 0; l < L; ++l) {
      a += akv[c][l];
      b += avv[c][l];
    }
    ak[c] = a;
    av[c] = b;
  }
}

// The projections' backward: dx = dq Wq^T + dk Wk^T + dv Wv^T (the rows in the lanes, then written as (n, D)),
// and this environment's share of each weight's gradient, x^T dq (and dk, dv), into dw (3, D, D).
// Without dx (nullptr), only dw.
template <int D>
void ProjectBack(const float* w, Scratch& sc, float* dx, float* dw, const Shape& sh) {
  const int64_t n = sh.n, np = sh.np;
  const float* g[3] = {sc.dqt.data(), sc.dkt.data(), sc.dvt.data()};
  const float* xt = sc.xt.data();
  float* dxt = sc.dxt.data();
  for (int c = 0; c < D && dx; ++c) {
    float* t = dxt + c * np;
#pragma omp simd
    for (int64_t j = 0; j < np; ++j) {
      float a = 0.0f;
      for (int m = 0; m < 3; ++m)
        for (int o = 0; o < D; ++o) a += w[m * D * D + c * D + o] * g[m][o * np + j];
      t[j] = a;
    }
  }
  for (int64_t j = 0; j < n && dx; ++j)
    for (int c = 0; c < D; ++c) dx[j * D + c] = dxt[c * np + j];
  for (int m = 0; m < 3; ++m)
    for (int c = 0; c < D; ++c)
      for (int o = 0; o < D; ++o) {
        float a = 0.0f;
        const float *xc = xt + c * np, *go = g[m] + o * np;
#pragma omp simd reduction(+ : a)
        for (int64_t j = 0; j < np; ++j) a += xc[j] * go[j];
        dw[(m * D + c) * D + o] = a;
      }
}

// f.template operator()<D>() for the run-time d: two unrolled instances, SSNet's 5 and 8 (kernels.py pads every
// other width up to 8), as each instance costs the build about as much as the rest of the file.
template <typename F>
void WithD(int64_t d, F f) {
  if (d == 5) return f(std::integral_constant<int, 5>());  // SSNet
  return f(std::integral_constant<int, 8>());
}

// Environments shared out in chunks through an atomic counter, as in observe.cc: the caller works too and
// then waits only for chunks already started (no deadlock when two such calls share a two-thread pool).
template <typename F>
struct Work {
  F body;
  Shape sh;
  int64_t chunk, chunks;
  std::atomic<int64_t> next{0}, done{0};
  Work(F f, Shape s, int64_t c) : body(f), sh(s), chunk(c), chunks((s.B + c - 1) / c) {}
  void Run() {
    Scratch w(sh);
    for (int64_t c; (c = next.fetch_add(1, std::memory_order_relaxed)) < chunks;) {
      const int64_t hi = std::min(sh.B, (c + 1) * chunk);
      for (int64_t b = c * chunk; b < hi; ++b) body(b, w);
      done.fetch_add(1, std::memory_order_release);
    }
  }
};

constexpr int64_t kChunk = 4;  // environments per task: 16 environments still keep two threads busy

template <typename F>
void ForEachEnv(ffi::ThreadPool& pool, const Shape& sh, F body) {
  auto work = std::make_shared<Work<F>>(body, sh, kChunk);
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), work->chunks) - 1;
  for (int64_t i = 0; i < helpers; ++i) pool.Schedule([work] { work->Run(); });
  work->Run();
  while (work->done.load(std::memory_order_acquire) < work->chunks) std::this_thread::yield();
}

ffi::Error ShapeOf(const ffi::Buffer<ffi::F32>& x, Shape* sh) {
  const auto dims = x.dimensions();
  if (dims.size() < 2) return ffi::Error::InvalidArgument("attend: operands must be (..., n, d)");
  sh->n = dims[dims.size() - 2];
  sh->d = dims[dims.size() - 1];
  if ((sh->d != 5 && sh->d != kMaxD) || sh->n < 1)
    return ffi::Error::InvalidArgument("attend: the kernel takes d = 5 or 8 (kernels.py pads the others) and n >= 1");
  sh->B = x.element_count() / (sh->n * sh->d);
  sh->np = (sh->n + kLanes - 1) / kLanes * kLanes;
  return ffi::Error::Success();
}

// The weight sets of a call: w holds `sets` of them (3, d, d) each, for consecutive equal shares of the
// environments (a vmapped sweep's members: broadcast_all puts their axis first on every operand).
ffi::Error WeightSets(const ffi::Buffer<ffi::F32>& w, const Shape& sh, int64_t* per_set) {
  const int64_t one = 3 * sh.d * sh.d, sets = w.element_count() / one;
  if (w.element_count() % one || sets < 1 || sh.B % sets)
    return ffi::Error::InvalidArgument("attend: w must be (..., 3, d, d), its leading axes those of x's first");
  *per_set = sh.B / sets;
  return ffi::Error::Success();
}

ffi::Error Forward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w,
                   ffi::ResultBuffer<ffi::F32> y, ffi::ResultBuffer<ffi::F32> lse) {
  Shape sh;
  if (auto e = ShapeOf(x, &sh); e.failure()) return e;
  int64_t per;
  if (auto e = WeightSets(w, sh, &per); e.failure()) return e;
  if (lse->element_count() != sh.B * sh.n) return ffi::Error::InvalidArgument("attend: lse must be (..., n)");
  const int64_t m = sh.n * sh.d, n = sh.n, dd3 = 3 * sh.d * sh.d;
  const float *xp = x.typed_data(), *wp = w.typed_data();
  float *yp = y->typed_data(), *lp = lse->typed_data();
  WithD(sh.d, [&](auto D) {
    ForEachEnv(pool, sh, [=](int64_t b, Scratch& sc) {
      Transpose(xp + b * m, sc.xt.data(), sh);
      Project<D()>(wp + (b / per) * dd3, sc, sh.np);
      Classify<D()>(xp + b * m, sc, sh);
      ForwardEnv<D()>(wp + (b / per) * dd3, yp + b * m, lp + b * n, sc, sh);
    });
  });
  return ffi::Error::Success();
}

// dx (nullptr: not asked for, the out-of-view keys' fast loops) and dw; dw summed over each weight set's
// environments in their order.
ffi::Error BackwardImpl(ffi::ThreadPool& pool, ffi::Buffer<ffi::F32>& x, ffi::Buffer<ffi::F32>& w,
                        ffi::Buffer<ffi::F32>& y, ffi::Buffer<ffi::F32>& lse, ffi::Buffer<ffi::F32>& dy, float* dxp,
                        float* dwp) {
  Shape sh;
  if (auto e = ShapeOf(x, &sh); e.failure()) return e;
  int64_t per;
  if (auto e = WeightSets(w, sh, &per); e.failure()) return e;
  const int64_t m = sh.n * sh.d, n = sh.n, dd3 = 3 * sh.d * sh.d;
  for (int64_t c : {y.element_count(), dy.element_count()})
    if (c != sh.B * m) return ffi::Error::InvalidArgument("attend: operands differ in shape");
  if (lse.element_count() != sh.B * sh.n) return ffi::Error::InvalidArgument("attend: lse must be (..., n)");
  const float *xp = x.typed_data(), *wp = w.typed_data(), *yp = y.typed_data(), *lp = lse.typed_data(),
              *gp = dy.typed_data();
  std::vector<float> part(sh.B * dd3);  // each environment's share of dw, summed below in a fixed order
  float* pp = part.data();
  WithD(sh.d, [&](auto D) {
    ForEachEnv(pool, sh, [=](int64_t b, Scratch& sc) {
      const int64_t o = b * m;
      const float* wb = wp + (b / per) * dd3;
      float* dwb = pp + b * dd3;
      Transpose(xp + o, sc.xt.data(), sh);
      Project<D()>(wb, sc, sh.np);
      if (dxp) {
        BackwardEnv<D()>(yp + o, lp + b * n, gp + o, sc, sh);
        ProjectBack<D()>(wb, sc, dxp + o, dwb, sh);
      } else {
        float ak[D], av[D];
        Classify<D()>(xp + o, sc, sh);
        BackwardWeightsEnv<D()>(wb, yp + o, lp + b * n, gp + o, sc, sh, ak, av);
        ProjectBack<D()>(wb, sc, nullptr, dwb, sh);
        for (int c = 0; c < D(); ++c) {  // the out-of-view keys' share: the last input row of dWk and dWv
          dwb[(D() + D() - 1) * D() + c] += ak[c];
          dwb[(2 * D() + D() - 1) * D() + c] += av[c];
        }
      }
    });
  });
  for (int64_t set = 0; set < sh.B / per; ++set) {
    float* out = dwp + set * dd3;
    std::fill(out, out + dd3, 0.0f);
    for (int64_t b = set * per; b < (set + 1) * per; ++b)
      for (int64_t j = 0; j < dd3; ++j) out[j] += pp[b * dd3 + j];
  }
  return ffi::Error::Success();
}

ffi::Error Backward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w,
                    ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> lse, ffi::Buffer<ffi::F32> dy,
                    ffi::ResultBuffer<ffi::F32> dx, ffi::ResultBuffer<ffi::F32> dw) {
  return BackwardImpl(pool, x, w, y, lse, dy, dx->typed_data(), dw->typed_data());
}

ffi::Error BackwardWeights(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w,
                           ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> lse, ffi::Buffer<ffi::F32> dy,
                           ffi::ResultBuffer<ffi::F32> dw) {
  return BackwardImpl(pool, x, w, y, lse, dy, nullptr, dw->typed_data());
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(ZsonAttendForward, Forward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()    // x (..., n, d)
                                  .Arg<ffi::Buffer<ffi::F32>>()    // w (..., 3, d, d): Wq, Wk, Wv
                                  .Ret<ffi::Buffer<ffi::F32>>()    // y
                                  .Ret<ffi::Buffer<ffi::F32>>());  // lse (..., n): log-sum-exp of each row

// The backwards' operands: x, w, y, lse and dy, as the forward took and returned them.
inline auto BackwardOperands() {
  return ffi::Ffi::Bind()
      .Ctx<ffi::ThreadPool>()
      .Arg<ffi::Buffer<ffi::F32>>()   // x
      .Arg<ffi::Buffer<ffi::F32>>()   // w
      .Arg<ffi::Buffer<ffi::F32>>()   // y
      .Arg<ffi::Buffer<ffi::F32>>()   // lse
      .Arg<ffi::Buffer<ffi::F32>>();  // dy
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(ZsonAttendBackward, Backward,
                              BackwardOperands()
                                  .Ret<ffi::Buffer<ffi::F32>>()    // dx
                                  .Ret<ffi::Buffer<ffi::F32>>());  // dw

XLA_FFI_DEFINE_HANDLER_SYMBOL(ZsonAttendBackwardWeights, BackwardWeights,
                              BackwardOperands().Ret<ffi::Buffer<ffi::F32>>());  // dw
