// copyStaged(): pageable host memory <-> device memory through pinned chunks (staging.h). Two ways:
// - pipelined (the default): one OpenMP region for the whole copy; thread 0 issues each chunk's DMA and
//   watches its event, the other threads copy 256 KB pieces in order, each waiting only for its own chunk's
//   buffer (up: free again, its previous DMA done; down: filled, its DMA done). The host copies and the
//   DMAs flow without a fork and join per chunk.
// - in turns (inside an OpenMP region, or on one thread): two buffers, the host copy of one chunk on the
//   team while the DMA of the other runs, a stream synchronize between chunks.
#include "pcl_multigpu/runtime/staging.h"

#include <omp.h>

#include <atomic>
#include <cstring>
#include <exception>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include "pcl_multigpu/runtime/cuda_api.h"
#include "pcl_multigpu/runtime/host_parallel.h"

namespace pcl {
namespace multigpu {
namespace detail {

namespace {

constexpr int kBuffers = 4; ///< pinned buffers a lease holds (the pipelined copy uses all, in turns two)

/** \brief kBuffers pinned chunks (portable: any device's stream may use them). */
struct StagingSet
{
  char* buf[kBuffers] = {};
  std::size_t bytes = 0; ///< each buffer's size
};

/** \brief The free sets, shared by every thread. Never destroyed: pinned memory would outlive the CUDA
 *  runtime's teardown at exit otherwise, and the process's end returns it. */
struct StagingFreeList
{
  std::mutex mutex;
  std::vector<StagingSet> sets;
};

StagingFreeList&
freeList ()
{
  static StagingFreeList* list = new StagingFreeList;
  return *list;
}

/** \brief A set taken from the free list (or made) for one copy; given back only when the copy ended
 *  cleanly: after a device error a DMA may still read or write it, so it is left to the process. */
class StagingLease
{
public:
  explicit StagingLease (std::size_t chunk)
  {
    StagingFreeList& f = freeList ();
    {
      std::lock_guard<std::mutex> lock (f.mutex);
      for (std::size_t i = 0; i < f.sets.size (); ++i)
        if (f.sets[i].bytes == chunk) {
          set_ = f.sets[i];
          f.sets.erase (f.sets.begin () + static_cast<std::ptrdiff_t> (i));
          return;
        }
    }
    set_.bytes = chunk;
    try {
      for (char*& b : set_.buf) b = static_cast<char*> (cuda::hostMalloc (chunk));
    } catch (...) {
      for (char* b : set_.buf) cuda::hostFree (b);
      throw;
    }
  }
  ~StagingLease ()
  {
    if (!done_) return;
    StagingFreeList& f = freeList ();
    std::lock_guard<std::mutex> lock (f.mutex);
    f.sets.push_back (set_);
  }
  StagingLease (const StagingLease&) = delete;
  StagingLease& operator= (const StagingLease&) = delete;

  char* buffer (std::size_t i) const { return set_.buf[i]; }
  void finished () { done_ = true; }

private:
  StagingSet set_;
  bool done_ = false;
};

/** \brief The events of one pipelined copy, made on the current device, destroyed with it. */
struct Events
{
  void* e[kBuffers] = {};
  Events ()
  {
    try {
      for (void*& x : e) x = cuda::createEvent ();
    } catch (...) {
      for (void* x : e) cuda::destroyEvent (x);
      throw;
    }
  }
  ~Events ()
  {
    for (void* x : e) cuda::destroyEvent (x);
  }
};

/** \brief The chunked copy in turns: two buffers, a stream synchronize between chunks. */
void
inTurns (char* d, const char* s, std::size_t bytes, void* stream, std::size_t C, std::size_t piece, bool up, const StagingLease& lease)
{
  const std::size_t chunks = (bytes + C - 1) / C;
  auto len = [&] (std::size_t c) { return bytes - c * C < C ? bytes - c * C : C; };
  auto hostCopy = [&] (char* to, const char* from, std::size_t n) {
    hostParallelChunks (n, piece, [&] (std::size_t b, std::size_t e) { std::memcpy (to + b, from + b, e - b); });
  };
  if (up) {
    // Chunk c into buffer c & 1 while chunk c - 1's DMA runs; the synchronize before chunk c's DMA also
    // ends chunk c - 1's, whose buffer chunk c + 1 fills next.
    for (std::size_t c = 0; c < chunks; ++c) {
      hostCopy (lease.buffer (c & 1), s + c * C, len (c));
      if (c > 0) cuda::streamSynchronize (stream);
      cuda::memcpyAsync (d + c * C, lease.buffer (c & 1), len (c), stream);
    }
    cuda::streamSynchronize (stream);
  } else {
    // Chunk c + 1's DMA into buffer (c + 1) & 1 while the host copies chunk c out of buffer c & 1.
    cuda::memcpyAsync (lease.buffer (0), s, len (0), stream);
    for (std::size_t c = 0; c < chunks; ++c) {
      cuda::streamSynchronize (stream);
      if (c + 1 < chunks) cuda::memcpyAsync (lease.buffer ((c + 1) & 1), s + (c + 1) * C, len (c + 1), stream);
      hostCopy (d + c * C, lease.buffer (c & 1), len (c));
    }
  }
}

/** \brief The pipelined copy on `threads` (>= 2) OpenMP threads: thread 0 issues the DMAs, the others
 *  copy pieces. Chunk c uses buffer c % kBuffers and event c % kBuffers. False, having copied nothing,
 *  when the region got one thread only (a thread limit). */
bool
pipelined (char* d, const char* s, std::size_t bytes, void* stream, std::size_t C, std::size_t piece, bool up, const StagingLease& lease,
           int threads)
{
  const std::size_t chunks = (bytes + C - 1) / C;
  const std::size_t per_chunk = (C + piece - 1) / piece;
  auto len = [&] (std::size_t c) { return bytes - c * C < C ? bytes - c * C : C; };
  std::unique_ptr<std::atomic<int>[]> left (new std::atomic<int>[chunks]); // pieces of chunk c not yet copied
  for (std::size_t c = 0; c < chunks; ++c) left[c].store (static_cast<int> ((len (c) + piece - 1) / piece), std::memory_order_relaxed);
  std::atomic<std::size_t> next{0};     // the next piece to take (pieces of chunk c: [c per_chunk, (c + 1) per_chunk))
  std::atomic<std::size_t> dma_done{0}; // chunks whose DMA is known to have ended, in order
  std::atomic<bool> failed{false};
  std::exception_ptr error;
  Events ev;
  const std::size_t pieces = chunks * per_chunk;
  const std::size_t K = static_cast<std::size_t> (kBuffers);

  bool alone = false;
#pragma omp parallel num_threads(threads)
  {
    if (omp_get_num_threads () < 2) {
      alone = true;
    } else if (omp_get_thread_num () == 0) {
      // The issuer. issued: chunks whose DMA is queued; advance() notes the ended ones, in order.
      std::size_t issued = 0;
      try {
        auto advance = [&] {
          std::size_t done = dma_done.load (std::memory_order_relaxed);
          while (done < issued && cuda::eventQuery (ev.e[done % K])) dma_done.store (++done, std::memory_order_release);
        };
        for (std::size_t c = 0; c < chunks && !failed.load (std::memory_order_relaxed); ++c) {
          if (up) { // chunk c once its pieces are in the buffer
            while (left[c].load (std::memory_order_acquire) != 0 && !failed.load (std::memory_order_relaxed)) {
              advance ();
              std::this_thread::yield ();
            }
            if (failed.load (std::memory_order_relaxed)) break;
            cuda::memcpyAsync (d + c * C, lease.buffer (c % K), len (c), stream);
          } else { // chunk c once chunk c - K's pieces are out of the buffer
            while (c >= K && left[c - K].load (std::memory_order_acquire) != 0 && !failed.load (std::memory_order_relaxed)) {
              advance ();
              std::this_thread::yield ();
            }
            if (failed.load (std::memory_order_relaxed)) break;
            cuda::memcpyAsync (lease.buffer (c % K), s + c * C, len (c), stream);
          }
          cuda::eventRecord (ev.e[c % K], stream);
          ++issued;
          advance ();
        }
        while (!failed.load (std::memory_order_relaxed) && dma_done.load (std::memory_order_relaxed) < issued) {
          advance ();
          std::this_thread::yield ();
        }
      } catch (...) {
        error = std::current_exception ();
        failed.store (true, std::memory_order_relaxed);
      }
    } else {
      // A copier: pieces in order; up, a piece of chunk c waits for chunk c - K's DMA (its buffer free);
      // down, for chunk c's DMA (its buffer filled).
      for (;;) {
        const std::size_t p = next.fetch_add (1, std::memory_order_relaxed);
        if (p >= pieces) break;
        const std::size_t c = p / per_chunk, at = (p % per_chunk) * piece;
        if (at >= len (c)) continue; // past the last chunk's end
        const std::size_t need = up ? (c >= K ? c - K + 1 : 0) : c + 1;
        while (dma_done.load (std::memory_order_acquire) < need && !failed.load (std::memory_order_relaxed)) std::this_thread::yield ();
        if (failed.load (std::memory_order_relaxed)) break;
        const std::size_t n = len (c) - at < piece ? len (c) - at : piece;
        if (up) std::memcpy (lease.buffer (c % K) + at, s + c * C + at, n);
        else std::memcpy (d + c * C + at, lease.buffer (c % K) + at, n);
        left[c].fetch_sub (1, std::memory_order_release);
      }
    }
  }
  if (error) std::rethrow_exception (error);
  return !alone;
}

} // namespace

void
copyStaged (void* dst, const void* src, std::size_t bytes, void* stream)
{
  copyStagedWith (dst, src, bytes, stream, kStagingChunkBytes, kStagingPieceBytes, true);
}

void
copyStagedWith (void* dst, const void* src, std::size_t bytes, void* stream, std::size_t C, std::size_t piece, bool pipeline)
{
  if (!bytes) return;
  const bool up = bytes >= kStagedMinBytes && cuda::memoryKind (src) == cuda::MemoryKind::Pageable &&
                  cuda::memoryKind (dst) == cuda::MemoryKind::Device;
  const bool down = !up && bytes >= kStagedMinBytes && cuda::memoryKind (dst) == cuda::MemoryKind::Pageable &&
                    cuda::memoryKind (src) == cuda::MemoryKind::Device;
  if (!up && !down) {
    cuda::memcpyAsync (dst, src, bytes, stream);
    cuda::streamSynchronize (stream);
    return;
  }
  char* d = static_cast<char*> (dst);
  const char* s = static_cast<const char*> (src);
  piece = piece < C ? piece : C;
  StagingLease lease (C);
  // Inside a parallel region a new one would run on one thread: there the copy goes in turns, its host
  // copies as tasks of the enclosing team.
  const int threads = omp_in_parallel () ? 1 : omp_get_max_threads ();
  if (!(pipeline && threads >= 2 && pipelined (d, s, bytes, stream, C, piece, up, lease, threads)))
    inTurns (d, s, bytes, stream, C, piece, up, lease);
  lease.finished ();
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
