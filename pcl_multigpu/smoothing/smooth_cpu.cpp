// The CPU backend of the Taubin smoother: OpenMP loops over the gabriel_kernel.h functors.
#include <algorithm>
#include <cstring>
#include <vector>

#include "pcl_multigpu/knn/grid_replica.h"
#include "pcl_multigpu/smoothing/smooth_backend.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

class CpuSmoothDevice : public SmoothDevice
{
public:
  explicit CpuSmoothDevice (int threads) : threads_ (threads) {}

  void
  pass (const SmoothPoint* in, SmoothPoint* out, std::size_t begin, std::size_t end, const std::int64_t* offsets,
        const std::int32_t* nbr, float scale, float inv_sigma2) override
  {
#pragma omp parallel for schedule(static, 4096) num_threads(threads_)
    for (std::int64_t t = 0; t < static_cast<std::int64_t> (end - begin); ++t) {
      const std::size_t i = begin + static_cast<std::size_t> (t);
      out[i] = taubinUpdate (in, i, nbr, offsets[t], offsets[t + 1], scale, inv_sigma2);
    }
  }

  void
  gather (const SmoothPoint* src, const std::uint32_t* idx, std::size_t n, SmoothPoint* dst) override
  {
#pragma omp parallel for schedule(static) num_threads(threads_)
    for (std::int64_t t = 0; t < static_cast<std::int64_t> (n); ++t) dst[t] = src[idx[t]];
  }

  void
  scatter (const SmoothPoint* src, const std::uint32_t* idx, std::size_t n, SmoothPoint* dst) override
  {
#pragma omp parallel for schedule(static) num_threads(threads_)
    for (std::int64_t t = 0; t < static_cast<std::int64_t> (n); ++t) dst[idx[t]] = src[t];
  }

  void copy (void* dst, const void* src, std::size_t bytes) override
  {
    if (bytes) std::memcpy (dst, src, bytes);
  }
  void sync () override {}

  void
  halo (const std::int32_t* nbr, std::size_t m, std::size_t begin, std::size_t end, std::vector<std::uint32_t>& out) override
  {
    out.clear ();
    for (std::size_t e = 0; e < m; ++e) {
      const std::size_t p = static_cast<std::size_t> (nbr[e]);
      if (p < begin || p >= end) out.push_back (static_cast<std::uint32_t> (p));
    }
    std::sort (out.begin (), out.end ());
    out.erase (std::unique (out.begin (), out.end ()), out.end ());
  }

  void mark (int slot) override { marks_[slot & 7] = nowMs (); }
  double elapsed (int from, int to) override { return marks_[to & 7] - marks_[from & 7]; }

private:
  int threads_;
  double marks_[8] = {};
};

} // namespace

std::unique_ptr<SmoothDevice>
makeCpuSmoothDevice (const DevicePool& pool, std::size_t i)
{
  return std::make_unique<CpuSmoothDevice> (pool.cpuThreads (i));
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
