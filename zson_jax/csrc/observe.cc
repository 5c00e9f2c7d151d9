// The SSNet observation on the CPU, as one XLA FFI kernel (built and loaded by zson_jax/kernels.py).
//
// out[b] = template[target[b]] (zero detection columns, the target's cosine similarity in column 4), then
// each detection visible at pose[b] written into its row. The result is bit for bit env.observe's XLA
// path (a copy of the same floats). Why a kernel: poses are read at random from tables far larger than
// the caches, and XLA:CPU's fused gather waits on each miss in turn; here the pose tables are compact
// (2.3 detections per pose on average instead of a dense 22-slot block) and prefetched a few
// environments ahead, so the misses overlap.
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstring>
#include <memory>
#include <thread>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// jnp indexing semantics, as the XLA path has them: a negative index wraps, then XLA clamps into range.
inline int64_t WrapClamp(int64_t i, int64_t n) {
  if (i < 0) i += n;
  return i < 0 ? 0 : (i >= n ? n - 1 : i);
}

constexpr int64_t kOffsetAhead = 16;  // environments ahead whose detection offsets are prefetched
constexpr int64_t kDetAhead = 8;      // environments ahead whose detections are prefetched

struct Tables {
  const int32_t *pose, *target, *offset;
  const int8_t* row;
  const float *feat, *tmpl;
  float* out;
  int64_t n, T, P, D;
  int64_t pose_step, target_step;  // 1, or 0 where vmap left that input unbatched (one value for all)
};

// Environments [lo, hi).
void ObserveRange(const Tables& t, int64_t lo, int64_t hi) {
  const int64_t n = t.n, P = t.P, D = t.D;
  auto pose_at = [&](int64_t b) { return WrapClamp(t.pose[b * t.pose_step], P); };
  auto first_det = [&](int64_t b) { return WrapClamp(t.offset[pose_at(b)], D + 1); };
  float* o = t.out + lo * n * 5;
  for (int64_t b = lo; b < hi; ++b, o += n * 5) {
    if (b + kOffsetAhead < hi) __builtin_prefetch(t.offset + pose_at(b + kOffsetAhead));
    if (b + kDetAhead < hi) {
      const int64_t k = first_det(b + kDetAhead);
      __builtin_prefetch(t.row + k);
      __builtin_prefetch(t.feat + k * 4);
      __builtin_prefetch(t.feat + k * 4 + 16);
    }
    const int64_t p = pose_at(b);
    std::memcpy(o, t.tmpl + WrapClamp(t.target[b * t.target_step], t.T) * n * 5, n * 5 * sizeof(float));
    const int64_t end = t.offset[p + 1] < D ? t.offset[p + 1] : D;
    for (int64_t k = first_det(b); k < end; ++k) {
      const int64_t r = t.row[k];
      if (r >= 0 && r < n) std::memcpy(o + r * 5, t.feat + k * 4, 4 * sizeof(float));
    }
  }
}

// Chunks of environments shared out through an atomic counter: the caller works too and then waits only
// for chunks already started, so a pool thread that is busy elsewhere never stalls it (no deadlock when
// two of these run at once on a two-thread pool). The state is shared: a late task finds no chunk left.
struct Work {
  Tables t;
  int64_t batch, chunk, chunks;
  std::atomic<int64_t> next{0}, done{0};
  void Run() {
    for (int64_t c; (c = next.fetch_add(1, std::memory_order_relaxed)) < chunks;) {
      ObserveRange(t, c * chunk, std::min(batch, (c + 1) * chunk));
      done.fetch_add(1, std::memory_order_release);
    }
  }
};

constexpr int64_t kChunk = 64;  // environments per task

ffi::Error Observe(ffi::ThreadPool pool, ffi::Buffer<ffi::S32> pose, ffi::Buffer<ffi::S32> target,
                   ffi::Buffer<ffi::S32> det_offset, ffi::Buffer<ffi::S8> det_row,
                   ffi::Buffer<ffi::F32> det_feat, ffi::Buffer<ffi::F32> obs_template,
                   ffi::ResultBuffer<ffi::F32> out) {
  // Under vmap ("expand_dims") the tables arrive with leading unit dimensions, or larger ones where the
  // tables themselves were vmapped over, which this kernel does not do (observe=xla does).
  auto unbatched = [](auto dims, size_t rank) {
    if (dims.size() < rank) return false;
    for (size_t i = 0; i + rank < dims.size(); ++i)
      if (dims[i] != 1) return false;
    return true;
  };
  if (!unbatched(det_offset.dimensions(), 1) || !unbatched(det_row.dimensions(), 1) ||
      !unbatched(det_feat.dimensions(), 2) || !unbatched(obs_template.dimensions(), 3))
    return ffi::Error::InvalidArgument(
        "observe: the kernel takes one set of tables; to vmap over EnvParams use observe=xla");
  const auto tdims = obs_template.dimensions();
  if (tdims.back() != 5) return ffi::Error::InvalidArgument("observe: template is not (T, n, 5)");
  Tables t{pose.typed_data(), target.typed_data(), det_offset.typed_data(), det_row.typed_data(),
           det_feat.typed_data(), obs_template.typed_data(), out->typed_data(), 0, 0, 0, 0, 1, 1};
  t.n = tdims[tdims.size() - 2];
  t.T = obs_template.element_count() / (t.n * 5);
  t.P = det_offset.element_count() - 1;
  t.D = det_row.element_count();
  const int64_t B = out->element_count() / (t.n * 5);
  t.pose_step = pose.element_count() == 1 ? 0 : 1;
  t.target_step = target.element_count() == 1 ? 0 : 1;
  if (t.P < 1 || t.T < 1 || det_feat.element_count() != t.D * 4)
    return ffi::Error::InvalidArgument("observe: inconsistent table sizes");
  if ((t.pose_step && pose.element_count() != B) || (t.target_step && target.element_count() != B))
    return ffi::Error::InvalidArgument("observe: pose and target are batched differently; use observe=xla");
  const int64_t chunks = (B + kChunk - 1) / kChunk;
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), chunks) - 1;
  if (helpers <= 0) {
    ObserveRange(t, 0, B);
    return ffi::Error::Success();
  }
  auto work = std::make_shared<Work>();
  work->t = t;
  work->batch = B;
  work->chunk = kChunk;
  work->chunks = chunks;
  for (int64_t i = 0; i < helpers; ++i) pool.Schedule([work] { work->Run(); });
  work->Run();
  while (work->done.load(std::memory_order_acquire) < chunks) std::this_thread::yield();
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(ZsonObserve, Observe,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::S32>>()  // pose (...)
                                  .Arg<ffi::Buffer<ffi::S32>>()  // target (...)
                                  .Arg<ffi::Buffer<ffi::S32>>()  // det_offset (P + 1,)
                                  .Arg<ffi::Buffer<ffi::S8>>()   // det_row (D,)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // det_feat (D, 4)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // obs_template (T, n, 5)
                                  .Ret<ffi::Buffer<ffi::F32>>());  // (..., n, 5)
