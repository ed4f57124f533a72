// copyStaged(): chunks through two pinned buffers, the host copy of one overlapped with the DMA of the
// other (staging.h).
#include "pcl_multigpu/runtime/staging.h"

#include <cstring>
#include <mutex>
#include <vector>

#include "pcl_multigpu/runtime/cuda_api.h"
#include "pcl_multigpu/runtime/host_parallel.h"

namespace pcl {
namespace multigpu {
namespace detail {

namespace {

/** \brief Two pinned chunks (portable: any device's stream may read them). */
struct StagingPair
{
  char* buf[2] = {nullptr, nullptr};
};

/** \brief The free pairs, shared by every thread. Never destroyed: pinned memory outlives the CUDA
 *  runtime's teardown at exit otherwise, and the process's end returns it. */
struct StagingFreeList
{
  std::mutex mutex;
  std::vector<StagingPair> pairs;
};

StagingFreeList&
freeList ()
{
  static StagingFreeList* list = new StagingFreeList;
  return *list;
}

/** \brief A pair taken from the free list (or made) for one copy; given back only when the copy ended
 *  cleanly: after a device error a DMA may still read or write it, so it is left to the process. */
class StagingLease
{
public:
  StagingLease ()
  {
    StagingFreeList& f = freeList ();
    {
      std::lock_guard<std::mutex> lock (f.mutex);
      if (!f.pairs.empty ()) {
        pair_ = f.pairs.back ();
        f.pairs.pop_back ();
        return;
      }
    }
    pair_.buf[0] = static_cast<char*> (cuda::hostMalloc (kStagingChunkBytes));
    try {
      pair_.buf[1] = static_cast<char*> (cuda::hostMalloc (kStagingChunkBytes));
    } catch (...) {
      cuda::hostFree (pair_.buf[0]);
      throw;
    }
  }
  ~StagingLease ()
  {
    if (!done_) return;
    StagingFreeList& f = freeList ();
    std::lock_guard<std::mutex> lock (f.mutex);
    f.pairs.push_back (pair_);
  }
  StagingLease (const StagingLease&) = delete;
  StagingLease& operator= (const StagingLease&) = delete;

  char* buffer (std::size_t chunk) const { return pair_.buf[chunk & 1]; }
  void finished () { done_ = true; }

private:
  StagingPair pair_;
  bool done_ = false;
};

/** \brief memcpy on the host's threads, 1 MB a piece. */
void
hostCopy (char* dst, const char* src, std::size_t n)
{
  hostParallelChunks (n, std::size_t (1) << 20, [&] (std::size_t b, std::size_t e) { std::memcpy (dst + b, src + b, e - b); });
}

std::size_t
chunkBytes (std::size_t bytes, std::size_t c)
{
  const std::size_t at = c * kStagingChunkBytes;
  return bytes - at < kStagingChunkBytes ? bytes - at : kStagingChunkBytes;
}

} // namespace

void
copyStaged (void* dst, const void* src, std::size_t bytes, void* stream)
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
  const std::size_t chunks = (bytes + kStagingChunkBytes - 1) / kStagingChunkBytes;
  StagingLease lease;
  if (up) {
    // Chunk c into buffer c & 1 while chunk c - 1's DMA runs; the synchronize before chunk c's DMA also
    // ends chunk c - 1's, whose buffer chunk c + 1 fills next.
    for (std::size_t c = 0; c < chunks; ++c) {
      const std::size_t at = c * kStagingChunkBytes, n = chunkBytes (bytes, c);
      hostCopy (lease.buffer (c), s + at, n);
      if (c > 0) cuda::streamSynchronize (stream);
      cuda::memcpyAsync (d + at, lease.buffer (c), n, stream);
    }
    cuda::streamSynchronize (stream);
  } else {
    // Chunk c + 1's DMA into buffer (c + 1) & 1 while the host copies chunk c out of buffer c & 1.
    cuda::memcpyAsync (lease.buffer (0), s, chunkBytes (bytes, 0), stream);
    for (std::size_t c = 0; c < chunks; ++c) {
      cuda::streamSynchronize (stream);
      if (c + 1 < chunks)
        cuda::memcpyAsync (lease.buffer (c + 1), s + (c + 1) * kStagingChunkBytes, chunkBytes (bytes, c + 1), stream);
      hostCopy (d + c * kStagingChunkBytes, lease.buffer (c), chunkBytes (bytes, c));
    }
  }
  lease.finished ();
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
