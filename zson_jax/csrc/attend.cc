// SSNet's self-attention on the CPU, forward and backward, as two XLA FFI kernels (built and loaded by
// zson_jax/kernels.py; models/layers.py holds the XLA formulation they replace and the custom VJP).
//
// y = softmax(q k^T) v over (B, n, d) float32 arrays, one environment at a time: its (n, n) weights, a
// 93 x 93 block, stay in L1 and are never written to memory, where XLA:CPU runs the same math as batched
// products with an inner size of 5 at about 10 GFLOP/s. The backward recomputes the weights row by row.
// The sums run in another order than XLA's and exp is a polynomial (about 1 ulp): results agree with the
// XLA path to float32 rounding, not bit for bit (tests/test_kernels.py states the tolerance).
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kMaxD = 8;     // feature size the kernel takes (SSNet: 5)
constexpr int64_t kAlign = 16;   // rows are padded to a multiple of 16 floats (one AVX-512 vector)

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
  int64_t B, n, d, np;  // np: n rounded up to kAlign
};

// Per-thread scratch: the transposed operands of one environment and one row of weights.
struct Scratch {
  std::vector<float> kt, vt, dkt, dvt, s, e, pad;
  explicit Scratch(const Shape& sh)
      : kt(sh.d * sh.np), vt(sh.d * sh.np), dkt(sh.d * sh.np), dvt(sh.d * sh.np), s(sh.np), e(sh.np),
        pad(sh.np, -INFINITY) {
    std::fill(pad.begin(), pad.begin() + sh.n, 0.0f);  // the padded keys score -inf: weight 0
  }
};

// x (n, d) -> xt (d, np), the padding zero.
inline void Transpose(const float* x, float* xt, const Shape& sh) {
  std::fill(xt, xt + sh.d * sh.np, 0.0f);
  for (int64_t j = 0; j < sh.n; ++j)
    for (int64_t c = 0; c < sh.d; ++c) xt[c * sh.np + j] = x[j * sh.d + c];
}

// Row i of the weights into p[0, np): scores against every key, then the softmax; every loop runs over the
// padded length (whole vectors), the padding scoring -inf and weighing 0.
void WeightsRow(const float* qi, const float* kt, const float* pad, float* s, const Shape& sh) {
  const int64_t np = sh.np, d = sh.d;
#pragma omp simd
  for (int64_t j = 0; j < np; ++j) s[j] = pad[j];
  for (int64_t c = 0; c < d; ++c) {
    const float a = qi[c];
    const float* kc = kt + c * np;
#pragma omp simd
    for (int64_t j = 0; j < np; ++j) s[j] += a * kc[j];
  }
  float m = s[0];  // a NaN score is skipped here and comes back through exp(NaN - m)
#pragma omp simd reduction(max : m)
  for (int64_t j = 0; j < np; ++j) m = s[j] > m ? s[j] : m;
  float sum = 0.0f;
#pragma omp simd reduction(+ : sum)
  for (int64_t j = 0; j < np; ++j) {
    s[j] = ExpNonPositive(s[j] - m);
    sum += s[j];
  }
  const float inv = 1.0f / sum;
#pragma omp simd
  for (int64_t j = 0; j < np; ++j) s[j] *= inv;
}

// out[c] = sum_j p[j] xt[c][j] for the d columns at once: one pass over p, a vector accumulator per column.
template <int D>
void RowTimesD(const float* p, const float* xt, float* out, int64_t np) {
  for (int c = 0; c < D; ++c) {
    float acc = 0.0f;
#pragma omp simd reduction(+ : acc)
    for (int64_t j = 0; j < np; ++j) acc += p[j] * xt[c * np + j];
    out[c] = acc;
  }
}

inline void RowTimes(const float* p, const float* xt, float* out, const Shape& sh) {
  if (sh.d == 5) return RowTimesD<5>(p, xt, out, sh.np);  // SSNet
  for (int64_t c = 0; c < sh.d; ++c) {
    float acc = 0.0f;
#pragma omp simd reduction(+ : acc)
    for (int64_t j = 0; j < sh.np; ++j) acc += p[j] * xt[c * sh.np + j];
    out[c] = acc;
  }
}

void ForwardEnv(const float* q, const float* k, const float* v, float* y, Scratch& w, const Shape& sh) {
  const int64_t n = sh.n, np = sh.np, d = sh.d;
  Transpose(k, w.kt.data(), sh);
  Transpose(v, w.vt.data(), sh);
  float* p = w.s.data();
  for (int64_t i = 0; i < n; ++i) {
    WeightsRow(q + i * d, w.kt.data(), w.pad.data(), p, sh);
    RowTimes(p, w.vt.data(), y + i * d, sh);
  }
}

void BackwardEnv(const float* q, const float* k, const float* v, const float* y, const float* dy, float* dq,
                 float* dk, float* dv, Scratch& w, const Shape& sh) {
  const int64_t n = sh.n, np = sh.np, d = sh.d;
  Transpose(k, w.kt.data(), sh);
  Transpose(v, w.vt.data(), sh);
  std::fill(w.dkt.begin(), w.dkt.end(), 0.0f);
  std::fill(w.dvt.begin(), w.dvt.end(), 0.0f);
  float* p = w.s.data();
  float* ds = w.e.data();
  for (int64_t i = 0; i < n; ++i) {
    const float* dyi = dy + i * d;
    const float* qi = q + i * d;
    WeightsRow(qi, w.kt.data(), w.pad.data(), p, sh);
    float dot = 0.0f;  // sum_j p_ij dp_ij = dy_i . y_i
    for (int64_t c = 0; c < d; ++c) dot += dyi[c] * y[i * d + c];
    for (int64_t j = 0; j < np; ++j) ds[j] = 0.0f;
    for (int64_t c = 0; c < d; ++c) {
      const float a = dyi[c];
      const float* vc = w.vt.data() + c * np;
#pragma omp simd
      for (int64_t j = 0; j < np; ++j) ds[j] += a * vc[j];  // dp_ij
    }
#pragma omp simd
    for (int64_t j = 0; j < np; ++j) ds[j] = p[j] * (ds[j] - dot);
    RowTimes(ds, w.kt.data(), dq + i * d, sh);
    for (int64_t c = 0; c < d; ++c) {
      const float qc = qi[c], dc = dyi[c];
      float* dkc = w.dkt.data() + c * np;
      float* dvc = w.dvt.data() + c * np;
#pragma omp simd
      for (int64_t j = 0; j < np; ++j) {
        dkc[j] += ds[j] * qc;
        dvc[j] += p[j] * dc;
      }
    }
  }
  for (int64_t j = 0; j < n; ++j)
    for (int64_t c = 0; c < d; ++c) {
      dk[j * d + c] = w.dkt[c * np + j];
      dv[j * d + c] = w.dvt[c * np + j];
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
  sh->np = (sh->n + kAlign - 1) / kAlign * kAlign;
  return ffi::Error::Success();
}

ffi::Error Forward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                   ffi::ResultBuffer<ffi::F32> y) {
  Shape sh;
  if (auto e = ShapeOf(q, &sh); e.failure()) return e;
  const int64_t m = sh.n * sh.d;
  if (k.element_count() != sh.B * m || v.element_count() != sh.B * m)
    return ffi::Error::InvalidArgument("attend: q, k and v differ in shape");
  const float *qp = q.typed_data(), *kp = k.typed_data(), *vp = v.typed_data();
  float* yp = y->typed_data();
  ForEachEnv(pool, sh, [=](int64_t b, Scratch& w) { ForwardEnv(qp + b * m, kp + b * m, vp + b * m, yp + b * m, w, sh); });
  return ffi::Error::Success();
}

ffi::Error Backward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                    ffi::Buffer<ffi::F32> v, ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> dy,
                    ffi::ResultBuffer<ffi::F32> dq, ffi::ResultBuffer<ffi::F32> dk,
                    ffi::ResultBuffer<ffi::F32> dv) {
  Shape sh;
  if (auto e = ShapeOf(q, &sh); e.failure()) return e;
  const int64_t m = sh.n * sh.d;
  for (int64_t c : {k.element_count(), v.element_count(), y.element_count(), dy.element_count()})
    if (c != sh.B * m) return ffi::Error::InvalidArgument("attend: operands differ in shape");
  const float *qp = q.typed_data(), *kp = k.typed_data(), *vp = v.typed_data(), *yp = y.typed_data(),
              *gp = dy.typed_data();
  float *dqp = dq->typed_data(), *dkp = dk->typed_data(), *dvp = dv->typed_data();
  ForEachEnv(pool, sh, [=](int64_t b, Scratch& w) {
    const int64_t o = b * m;
    BackwardEnv(qp + o, kp + o, vp + o, yp + o, gp + o, dqp + o, dkp + o, dvp + o, w, sh);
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
                                  .Ret<ffi::Buffer<ffi::F32>>());  // y

XLA_FFI_DEFINE_HANDLER_SYMBOL(ZsonAttendBackward, Backward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q
                                  .Arg<ffi::Buffer<ffi::F32>>()  // k
                                  .Arg<ffi::Buffer<ffi::F32>>()  // v
                                  .Arg<ffi::Buffer<ffi::F32>>()  // y
                                  .Arg<ffi::Buffer<ffi::F32>>()  // dy
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dq
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dk
                                  .Ret<ffi::Buffer<ffi::F32>>());  // dv
