// SSNet's self-attention on the CPU, forward and backward, as two XLA FFI kernels (built and loaded by
// zson_jax/kernels.py; models/layers.py holds the XLA formulation they replace and the custom VJP).
//
// y = softmax(q k^T) v over (B, n, d) float32 arrays, one environment at a time: its (n, n) weights, a
// 93 x 93 block, stay in L1 and are never written to memory, where XLA:CPU runs the same math as batched
// products with an inner size of 5 at about 10 GFLOP/s. The forward also returns each row's log-sum-exp,
// from which the backward recomputes the weights in one pass. Every loop runs 16 rows or 16 keys in the
// vector lanes, so that no sum runs across lanes in the inner loops.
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

constexpr int64_t kMaxD = 8;  // feature size the kernel takes (SSNet: 5)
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

// Per-thread scratch: the transposed keys and values of one environment, a block's scores, dq's partial sums.
struct Scratch {
  std::vector<float> kt, vt, pad, s, dqv, dot;
  explicit Scratch(const Shape& sh)
      : kt(sh.d * sh.np), vt(sh.d * sh.np), pad(sh.np, -INFINITY), s(sh.n * kLanes),
        dqv(sh.n * sh.d * kLanes), dot(sh.n) {
    std::fill(pad.begin(), pad.begin() + sh.n, 0.0f);  // the padded keys score -inf: weight 0
  }
};

// x (n, d) -> xt (d, np), the padding zero.
inline void Transpose(const float* x, float* xt, const Shape& sh) {
  std::fill(xt, xt + sh.d * sh.np, 0.0f);
  for (int64_t j = 0; j < sh.n; ++j)
    for (int64_t c = 0; c < sh.d; ++c) xt[c * sh.np + j] = x[j * sh.d + c];
}

// One environment's y and log-sum-exp, kLanes query rows at a time in the lanes and the keys one by one (their
// D values broadcast): first every key's score and the rows' max (the scores wait in w.s), then the exps and
// their products with V.
template <int D>
void ForwardEnv(const float* q, const float* k, const float* v, float* y, float* lse, Scratch& w,
                const Shape& sh) {
  constexpr int L = kLanes;
  const int64_t n = sh.n;
  float* S = w.s.data();
  for (int64_t i0 = 0; i0 < n; i0 += L) {
    const int64_t rows = std::min<int64_t>(L, n - i0);
    float qb[D][L];  // the block's queries, transposed; rows past n score 0 and are not written
    for (int l = 0; l < L; ++l)
      for (int c = 0; c < D; ++c) qb[c][l] = l < rows ? q[(i0 + l) * D + c] : 0.0f;
    float m[L];
#pragma omp simd
    for (int l = 0; l < L; ++l) m[l] = -INFINITY;
    for (int64_t j = 0; j < n; ++j) {
      const float* kj = k + j * D;
      float* sj = S + j * L;
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        float a = qb[0][l] * kj[0];
        for (int c = 1; c < D; ++c) a += qb[c][l] * kj[c];
        sj[l] = a;
        m[l] = a > m[l] ? a : m[l];  // a NaN score is skipped here and comes back through exp(NaN - m)
      }
    }
    float acc[D][L], sum[L];
#pragma omp simd
    for (int l = 0; l < L; ++l) {
      sum[l] = 0.0f;
      for (int c = 0; c < D; ++c) acc[c][l] = 0.0f;
    }
    for (int64_t j = 0; j < n; ++j) {
      const float* vj = v + j * D;
      const float* sj = S + j * L;
#pragma omp simd
      for (int l = 0; l < L; ++l) {
        const float e = ExpNonPositive(sj[l] - m[l]);
        sum[l] += e;
        for (int c = 0; c < D; ++c) acc[c][l] += e * vj[c];
      }
    }
    for (int l = 0; l < rows; ++l) {
      const float inv = 1.0f / sum[l];
      for (int c = 0; c < D; ++c) y[(i0 + l) * D + c] = acc[c][l] * inv;
      lse[i0 + l] = m[l] + std::log(sum[l]);
    }
  }
}

// One environment's dq, dk, dv, kLanes keys at a time in the lanes: a block's K and V and its dK and dV
// accumulators stay in registers over all the rows, whose weights come back from the log-sum-exp in one pass;
// each row's dq waits as D vectors of partial sums (w.dqv) until the last block, then is summed across lanes.
template <int D>
void BackwardEnv(const float* q, const float* k, const float* v, const float* y, const float* lse,
                 const float* dy, float* dq, float* dk, float* dv, Scratch& w, const Shape& sh) {
  constexpr int L = kLanes;
  const int64_t n = sh.n, np = sh.np;
  Transpose(k, w.kt.data(), sh);
  Transpose(v, w.vt.data(), sh);
  const float *kt = w.kt.data(), *vt = w.vt.data(), *pad = w.pad.data();
  float *dqv = w.dqv.data(), *dots = w.dot.data();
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
      const float* qi = q + i * D;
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
    for (int l = 0; l < L && j0 + l < n; ++l)
      for (int c = 0; c < D; ++c) {
        dk[(j0 + l) * D + c] = dkb[c][l];
        dv[(j0 + l) * D + c] = dvb[c][l];
      }
  }
  for (int64_t i = 0; i < n; ++i)
    for (int c = 0; c < D; ++c) {
      float a = 0.0f;
#pragma omp simd reduction(+ : a)
      for (int l = 0; l < L; ++l) a += dqv[(i * D + c) * L + l];
      dq[i * D + c] = a;
    }
}

// f.template operator()<D>() for the run-time d (1..kMaxD): each size its own unrolled instance.
template <typename F>
void WithD(int64_t d, F f) {
  switch (d) {
    case 1: return f(std::integral_constant<int, 1>());
    case 2: return f(std::integral_constant<int, 2>());
    case 3: return f(std::integral_constant<int, 3>());
    case 4: return f(std::integral_constant<int, 4>());
    case 5: return f(std::integral_constant<int, 5>());  // SSNet
    case 6: return f(std::integral_constant<int, 6>());
    case 7: return f(std::integral_constant<int, 7>());
    default: return f(std::integral_constant<int, 8>());
  }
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
  if (sh->d < 1 || sh->d > kMaxD || sh->n < 1)
    return ffi::Error::InvalidArgument("attend: the kernel takes 1 <= d <= 8 and n >= 1");
  sh->B = x.element_count() / (sh->n * sh->d);
  sh->np = (sh->n + kLanes - 1) / kLanes * kLanes;
  return ffi::Error::Success();
}

ffi::Error Forward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                   ffi::ResultBuffer<ffi::F32> y, ffi::ResultBuffer<ffi::F32> lse) {
  Shape sh;
  if (auto e = ShapeOf(q, &sh); e.failure()) return e;
  const int64_t m = sh.n * sh.d;
  if (k.element_count() != sh.B * m || v.element_count() != sh.B * m)
    return ffi::Error::InvalidArgument("attend: q, k and v differ in shape");
  if (lse->element_count() != sh.B * sh.n) return ffi::Error::InvalidArgument("attend: lse must be (..., n)");
  const float *qp = q.typed_data(), *kp = k.typed_data(), *vp = v.typed_data();
  float *yp = y->typed_data(), *lp = lse->typed_data();
  const int64_t n = sh.n;
  WithD(sh.d, [&](auto D) {
    ForEachEnv(pool, sh, [=](int64_t b, Scratch& w) {
      ForwardEnv<D()>(qp + b * m, kp + b * m, vp + b * m, yp + b * m, lp + b * n, w, sh);
    });
  });
  return ffi::Error::Success();
}

ffi::Error Backward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                    ffi::Buffer<ffi::F32> v, ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> lse,
                    ffi::Buffer<ffi::F32> dy, ffi::ResultBuffer<ffi::F32> dq, ffi::ResultBuffer<ffi::F32> dk,
                    ffi::ResultBuffer<ffi::F32> dv) {
  Shape sh;
  if (auto e = ShapeOf(q, &sh); e.failure()) return e;
  const int64_t m = sh.n * sh.d;
  for (int64_t c : {k.element_count(), v.element_count(), y.element_count(), dy.element_count()})
    if (c != sh.B * m) return ffi::Error::InvalidArgument("attend: operands differ in shape");
  if (lse.element_count() != sh.B * sh.n) return ffi::Error::InvalidArgument("attend: lse must be (..., n)");
  const float *qp = q.typed_data(), *kp = k.typed_data(), *vp = v.typed_data(), *yp = y.typed_data(),
              *lp = lse.typed_data(), *gp = dy.typed_data();
  float *dqp = dq->typed_data(), *dkp = dk->typed_data(), *dvp = dv->typed_data();
  const int64_t n = sh.n;
  WithD(sh.d, [&](auto D) {
    ForEachEnv(pool, sh, [=](int64_t b, Scratch& w) {
      const int64_t o = b * m;
      BackwardEnv<D()>(qp + o, kp + o, vp + o, yp + o, lp + b * n, gp + o, dqp + o, dkp + o, dvp + o, w, sh);
    });
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(ZsonAttendForward, Forward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q (..., n, d)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // k
                                  .Arg<ffi::Buffer<ffi::F32>>()  // v
                                  .Ret<ffi::Buffer<ffi::F32>>()    // y
                                  .Ret<ffi::Buffer<ffi::F32>>());  // lse (..., n): log-sum-exp of each row

XLA_FFI_DEFINE_HANDLER_SYMBOL(ZsonAttendBackward, Backward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q
                                  .Arg<ffi::Buffer<ffi::F32>>()  // k
                                  .Arg<ffi::Buffer<ffi::F32>>()  // v
                                  .Arg<ffi::Buffer<ffi::F32>>()  // y
                                  .Arg<ffi::Buffer<ffi::F32>>()  // lse
                                  .Arg<ffi::Buffer<ffi::F32>>()  // dy
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dq
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dk
                                  .Ret<ffi::Buffer<ffi::F32>>());  // dv
