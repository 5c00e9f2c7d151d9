// The LSTM's input product x W for a few rows (an update's environments, 16 in the recipe) as XLA FFI kernels:
// W (K, N) float32 is packed once per update into bfloat16 panels, and each step's product then streams the
// panels once, with AVX512-BF16 dot products and float32 sums (built and loaded by zson_jax/kernels.py;
// models/layers.py holds the custom VJP, whose backward stays XLA's).
//
// Why: XLA:CPU's bfloat16 product with 16 rows re-lays the weights out on every call, so the 15 MB kernel of
// ZS-Baseline's LSTM ran a 16-row product at a quarter of the machine's bfloat16 rate.
//
// Packed layout, uint16 bits of bfloat16: (N / 32 panels, ceil(K / 2) pairs, 32 columns, 2), element
// [p, q, c, j] = W[2q + j, 32p + c] (0 where 2q + j >= K), rounded to nearest even as XLA's convert rounds.
// Each output column's sum runs over k in pairs, in k's order, in one float32 lane: the same bits for any
// number of threads, rows or leading (vmapped) axes.
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstring>
#include <memory>
#include <thread>
#include <vector>

#if defined(__AVX512BF16__) && defined(__AVX512F__)
#include <immintrin.h>
#define ZSON_DPBF16 1
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kCols = 32;  // columns per panel: two AVX-512 vectors of float32
constexpr int kRows = 8;       // rows per block: 16 accumulators, the panel's 64 values loaded once per pair

inline uint16_t ToBf16(float f) {  // round to nearest even; NaN stays a quiet NaN
  uint32_t u;
  std::memcpy(&u, &f, 4);
  if ((u & 0x7fffffffu) > 0x7f800000u) return static_cast<uint16_t>((u >> 16) | 0x40u);
  u += 0x7fffu + ((u >> 16) & 1u);
  return static_cast<uint16_t>(u >> 16);
}

inline float FromBf16(uint16_t b) {
  const uint32_t u = static_cast<uint32_t>(b) << 16;
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}

// Tasks shared out through an atomic counter; the caller works too and then waits only for tasks already
// started (no deadlock when two such calls share a two-thread pool), as in attend.cc.
template <typename F>
struct Work {
  F body;
  int64_t tasks;
  std::atomic<int64_t> next{0}, done{0};
  Work(F f, int64_t t) : body(f), tasks(t) {}
  void Run() {
    for (int64_t t; (t = next.fetch_add(1, std::memory_order_relaxed)) < tasks;) {
      body(t);
      done.fetch_add(1, std::memory_order_release);
    }
  }
};

template <typename F>
void ForEachTask(ffi::ThreadPool& pool, int64_t tasks, F body) {
  auto work = std::make_shared<Work<F>>(body, tasks);
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), tasks) - 1;
  for (int64_t i = 0; i < helpers; ++i) pool.Schedule([work] { work->Run(); });
  work->Run();
  while (work->done.load(std::memory_order_acquire) < work->tasks) std::this_thread::yield();
}

// rows x 32 outputs of one panel: a (rows, pairs) words of bfloat16 pairs, panel (pairs, 32, 2), out row stride n.
template <int R>
void Block(const uint32_t* a, int64_t pairs, const uint16_t* panel, float* out, int64_t n) {
#ifdef ZSON_DPBF16
  __m512 acc[R][2];
  for (int r = 0; r < R; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  for (int64_t q = 0; q < pairs; ++q) {
    const __m512bh b0 = (__m512bh)_mm512_loadu_si512(panel + q * 2 * kCols);
    const __m512bh b1 = (__m512bh)_mm512_loadu_si512(panel + q * 2 * kCols + kCols);
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) {
      const __m512bh x = (__m512bh)_mm512_set1_epi32(static_cast<int>(a[r * pairs + q]));
      acc[r][0] = _mm512_dpbf16_ps(acc[r][0], x, b0);
      acc[r][1] = _mm512_dpbf16_ps(acc[r][1], x, b1);
    }
  }
  for (int r = 0; r < R; ++r) {
    _mm512_storeu_ps(out + r * n, acc[r][0]);
    _mm512_storeu_ps(out + r * n + 16, acc[r][1]);
  }
#else  // no bfloat16 dot instructions: the same pairs summed in float32, slower
  for (int r = 0; r < R; ++r) {
    float acc[kCols] = {};
    for (int64_t q = 0; q < pairs; ++q) {
      const uint32_t w = a[r * pairs + q];
      const float x0 = FromBf16(static_cast<uint16_t>(w)), x1 = FromBf16(static_cast<uint16_t>(w >> 16));
      const uint16_t* p = panel + q * 2 * kCols;
      for (int64_t c = 0; c < kCols; ++c) acc[c] += x0 * FromBf16(p[2 * c]) + x1 * FromBf16(p[2 * c + 1]);
    }
    std::memcpy(out + r * n, acc, sizeof(acc));
  }
#endif
}

void Rows(int rows, const uint32_t* a, int64_t pairs, const uint16_t* panel, float* out, int64_t n) {
  switch (rows) {
    case 1: return Block<1>(a, pairs, panel, out, n);
    case 2: return Block<2>(a, pairs, panel, out, n);
    case 3: return Block<3>(a, pairs, panel, out, n);
    case 4: return Block<4>(a, pairs, panel, out, n);
    case 5: return Block<5>(a, pairs, panel, out, n);
    case 6: return Block<6>(a, pairs, panel, out, n);
    case 7: return Block<7>(a, pairs, panel, out, n);
    default: return Block<8>(a, pairs, panel, out, n);
  }
}

// w (..., K, N) float32 -> packed (..., N / 32, ceil(K / 2), 32, 2) uint16, and w's bfloat16 bits as they are
// (..., K, N), for the backward's XLA product: one pass over w for both. A task is a set's block of kPackPanels
// panels, read a row pair at a time (two runs of contiguous floats), so that W is read in order.
constexpr int64_t kPackPanels = 8;

ffi::Error Pack(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> w, ffi::ResultBuffer<ffi::U16> packed,
                ffi::ResultBuffer<ffi::BF16> plain) {
  const auto dims = w.dimensions();
  if (dims.size() < 2) return ffi::Error::InvalidArgument("pack: w must be (..., K, N)");
  const int64_t k = dims[dims.size() - 2], n = dims[dims.size() - 1];
  if (n % kCols || k < 1) return ffi::Error::InvalidArgument("pack: N must be a multiple of 32");
  const int64_t sets = w.element_count() / (k * n), pairs = (k + 1) / 2, panels = n / kCols;
  if (packed->element_count() != sets * panels * pairs * 2 * kCols)
    return ffi::Error::InvalidArgument("pack: the packed result has the wrong size");
  if (plain->element_count() != w.element_count())
    return ffi::Error::InvalidArgument("pack: the bfloat16 copy has the wrong size");
  const int64_t groups = (panels + kPackPanels - 1) / kPackPanels;
  const float* wp = w.typed_data();
  uint16_t* pp = packed->typed_data();
  uint16_t* bp = reinterpret_cast<uint16_t*>(plain->untyped_data());  // bfloat16 as its bits
  ForEachTask(pool, sets * groups, [=](int64_t t) {
    const int64_t s = t / groups, p0 = (t % groups) * kPackPanels, p1 = std::min(panels, p0 + kPackPanels);
    for (int64_t q = 0; q < pairs; ++q) {
      const int64_t row = s * k + 2 * q;
      const bool odd = 2 * q + 1 < k;
      for (int64_t p = p0; p < p1; ++p) {
        uint16_t* out = pp + ((s * panels + p) * pairs + q) * 2 * kCols;
        const int64_t at = row * n + p * kCols;
        for (int64_t c = 0; c < kCols; ++c) {
          const uint16_t a = ToBf16(wp[at + c]), b = odd ? ToBf16(wp[at + n + c]) : 0;
          out[2 * c] = a;
          out[2 * c + 1] = b;
          bp[at + c] = a;
          if (odd) bp[at + n + c] = b;
        }
      }
    }
  });
  return ffi::Error::Success();
}

// x (..., M, K) float32 and packed (sets, ...) -> y (..., M, N) float32: x's rows in `sets` equal shares, one
// weight set each (a vmapped sweep's members: broadcast_all puts their axis first on every operand).
ffi::Error Product(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::U16> packed,
                   ffi::ResultBuffer<ffi::F32> y) {
  const auto xd = x.dimensions(), pd = packed.dimensions();
  if (xd.size() < 2 || pd.size() < 4 || pd[pd.size() - 1] != 2 || pd[pd.size() - 2] != kCols)
    return ffi::Error::InvalidArgument("product: x must be (..., M, K) and packed (..., N / 32, K2, 32, 2)");
  const int64_t k = xd[xd.size() - 1], pairs = pd[pd.size() - 3], panels = pd[pd.size() - 4];
  const int64_t n = panels * kCols, rows = x.element_count() / k;
  const int64_t sets = packed.element_count() / (panels * pairs * 2 * kCols);
  if ((k + 1) / 2 != pairs || sets < 1 || rows % sets || y->element_count() != rows * n)
    return ffi::Error::InvalidArgument("product: x, packed and y disagree in shape");
  const int64_t per = rows / sets, blocks = (per + kRows - 1) / kRows;
  // x's rows as bfloat16 pairs, a word each (the zero pad of an odd K included)
  std::vector<uint32_t> a(rows * pairs);
  const float* xp = x.typed_data();
  for (int64_t r = 0; r < rows; ++r)
    for (int64_t q = 0; q < pairs; ++q) {
      const uint32_t lo = ToBf16(xp[r * k + 2 * q]), hi = 2 * q + 1 < k ? ToBf16(xp[r * k + 2 * q + 1]) : 0;
      a[r * pairs + q] = lo | (hi << 16);
    }
  const uint32_t* ap = a.data();
  const uint16_t* pp = packed.typed_data();
  float* yp = y->typed_data();
  // a task is a panel of a set, all of that set's rows: the panel streams from memory once, then from L2
  ForEachTask(pool, sets * panels, [=](int64_t t) {
    const int64_t s = t / panels, p = t % panels;
    const uint16_t* panel = pp + t * pairs * 2 * kCols;
    for (int64_t b = 0; b < blocks; ++b) {
      const int64_t r0 = s * per + b * kRows;
      const int rn = static_cast<int>(std::min<int64_t>(kRows, s * per + per - r0));
      Rows(rn, ap + r0 * pairs, pairs, panel, yp + r0 * n + p * kCols, n);
    }
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(ZsonPackBf16, Pack,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()    // w (..., K, N)
                                  .Ret<ffi::Buffer<ffi::U16>>()    // packed (..., N / 32, ceil(K / 2), 32, 2)
                                  .Ret<ffi::Buffer<ffi::BF16>>());  // w in bfloat16 (..., K, N)

XLA_FFI_DEFINE_HANDLER_SYMBOL(ZsonPackedProduct, Product,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()    // x (..., M, K)
                                  .Arg<ffi::Buffer<ffi::U16>>()    // packed
                                  .Ret<ffi::Buffer<ffi::F32>>());  // y (..., M, N)
