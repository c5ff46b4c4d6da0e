// What the fused kernels share: buffer access, the dtype switch, huge-page advice for large
// outputs, and the work split over XLA's intra-op thread pool.  Included by every kernel
// source (nerfvol/native.py compiles them into one library and keys its cache on all of
// them, this header included).

#pragma once

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>

#include "xla/ffi/api/ffi.h"

#ifdef __linux__
#include <sys/mman.h>
#endif

namespace ffi = xla::ffi;

namespace {

template <typename T>
const T* in(const ffi::AnyBuffer& b) {
  return reinterpret_cast<const T*>(b.untyped_data());
}
template <typename T>
T* out(ffi::Result<ffi::AnyBuffer>& b) {
  return reinterpret_cast<T*>(b->untyped_data());
}

// f(float{}) or f(double{}) by the buffer's element type; anything else is an error.
template <typename F>
ffi::Error by_dtype(ffi::DataType dtype, F f) {
  switch (dtype) {
    case ffi::F32: f(float{}); break;
    case ffi::F64: f(double{}); break;
    default: return ffi::Error::InvalidArgument("nerfvol fused kernel: float32 or float64");
  }
  return ffi::Error::Success();
}

// A large output is a fresh buffer whose pages fault in one by one as they are first written
// (4 KiB each; on a virtual machine each fault costs microseconds).  Asking for transparent
// huge pages on its 2 MiB-aligned interior makes that one fault per 2 MiB; the advice only
// changes how the pages are backed, never their contents, and an error is ignored.
inline void advise_huge(void* data, size_t bytes) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr uintptr_t kHuge = uintptr_t{1} << 21;
  if (bytes < 2 * kHuge) return;
  const uintptr_t begin = (reinterpret_cast<uintptr_t>(data) + kHuge - 1) & ~(kHuge - 1);
  const uintptr_t end = (reinterpret_cast<uintptr_t>(data) + bytes) & ~(kHuge - 1);
  if (end > begin) madvise(reinterpret_cast<void*>(begin), end - begin, MADV_HUGEPAGE);
#else
  (void)data;
  (void)bytes;
#endif
}
inline void advise_huge(ffi::Result<ffi::AnyBuffer>& b) {
  advise_huge(b->untyped_data(), b->size_bytes());
}

// Run body(i0, i1) over [0, items) in chunks of per_chunk items, claimed from an atomic
// counter by the calling thread and by tasks on XLA's intra-op pool; the caller never waits
// on a task that has not claimed a chunk, so the call cannot deadlock.  Chunk c is
// [c * per_chunk, min(items, (c + 1) * per_chunk)): a body may index per-chunk scratch by
// i0 / per_chunk.
template <typename Body>
void parallel_chunks(ffi::ThreadPool& pool, int64_t items, int64_t per_chunk, Body body) {
  const int64_t chunks = (items + per_chunk - 1) / per_chunk;
  const int64_t workers = std::min<int64_t>(pool.num_threads(), chunks - 1);
  if (workers <= 0) {
    body(0, items);
    return;
  }
  struct State {
    std::atomic<int64_t> next{0};
    std::atomic<int64_t> done{0};
    std::mutex mu;
    std::condition_variable cv;
  };
  auto state = std::make_shared<State>();
  // Tasks may start after the call returned (no chunk left): they only touch `state`.
  auto run = [state, chunks, per_chunk, items, body]() {
    for (int64_t c; (c = state->next.fetch_add(1)) < chunks;) {
      body(c * per_chunk, std::min(items, (c + 1) * per_chunk));
      if (state->done.fetch_add(1) + 1 == chunks) {
        std::lock_guard<std::mutex> lock(state->mu);
        state->cv.notify_all();
      }
    }
  };
  for (int64_t k = 0; k < workers; ++k) {
    auto task = run;
    pool.Schedule(std::move(task));
  }
  run();
  std::unique_lock<std::mutex> lock(state->mu);
  state->cv.wait(lock, [&] { return state->done.load() == chunks; });
}

}  // namespace
