// The CPU backend of the Taubin smoother: OpenMP loops over the gabriel_kernel.h functors.
#include <algorithm>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <vector>

#include "pcl_multigpu/grid/device_grid.h"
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
  pass (const SmoothPoint* in, SmoothPoint* out, std::size_t begin, std::size_t end, const RowHeader* hdr, const std::int16_t* n16,
        const std::int32_t* n32, float scale, float inv_sigma2) override
  {
    const float neg_k = weightScale (inv_sigma2);
#pragma omp parallel for schedule(static, 4096) num_threads(threads_)
    for (std::int64_t t = 0; t < static_cast<std::int64_t> (end - begin); ++t) {
      const std::size_t i = begin + static_cast<std::size_t> (t);
      out[i] = taubinUpdate (in, i, hdr[t], n16, n32, scale, neg_k);
    }
  }

  void
  encode (const std::int64_t* offsets, const std::int32_t* nbr, std::size_t begin, std::size_t rows, DeviceBuffer<RowHeader>& hdr,
          DeviceBuffer<std::int16_t>& n16, DeviceBuffer<std::int32_t>& n32, const LocalRows* local) override
  {
    const Device cpu;
    hdr.reserve (cpu, rows);
    // Entry j as written (see SmoothDevice::encode), and row r's point.
    const std::int64_t lo = static_cast<std::int64_t> (begin), hi = lo + static_cast<std::int64_t> (rows);
    auto place = [&] (std::int32_t j) -> std::int64_t {
      if (!local) return j;
      if (j >= lo && j < hi) return j - lo;
      const std::uint32_t* h = local->halo;
      return hi - lo + (std::lower_bound (h, h + local->halo_n, static_cast<std::uint32_t> (j)) - h);
    };
    auto point = [&] (std::size_t r) { return static_cast<std::int64_t> ((local ? 0 : begin) + r); };
    std::size_t narrow = 0, wide = 0;
    for (std::size_t r = 0; r < rows; ++r) {
      const std::int64_t i = point (r);
      bool w = false;
      for (std::int64_t e = offsets[r]; e < offsets[r + 1]; ++e) w = w || std::abs (place (nbr[e]) - i) > kMaxDelta16;
      const std::size_t c = static_cast<std::size_t> (offsets[r + 1] - offsets[r]);
      hdr.data ()[r] = RowHeader{static_cast<std::uint32_t> (w ? wide : narrow), static_cast<std::uint16_t> (c), w ? kRowWide : kRowNarrow};
      (w ? wide : narrow) += c;
    }
    n16.reserve (cpu, narrow);
    n32.reserve (cpu, wide);
#pragma omp parallel num_threads(threads_)
    {
      std::int32_t row[128]; // rows hold at most k <= 127 entries (TaubinSmoother::build)
#pragma omp for schedule(static, 4096)
      for (std::int64_t r = 0; r < static_cast<std::int64_t> (rows); ++r) {
        const RowHeader h = hdr.data ()[r];
        const std::int64_t i = point (static_cast<std::size_t> (r));
        std::copy (nbr + offsets[r], nbr + offsets[r + 1], row);
        std::sort (row, row + h.count); // by sorted position (see RowHeader), before any renumbering
        for (int c = 0; c < h.count; ++c) {
          const std::int64_t j = place (row[c]);
          if (h.kind == kRowWide) n32.data ()[h.start + c] = static_cast<std::int32_t> (j);
          else n16.data ()[h.start + c] = static_cast<std::int16_t> (j - i);
        }
      }
    }
  }

  void
  gather (const SmoothPoint* src, const std::uint32_t* idx, std::size_t n, SmoothPoint* dst) override
  {
#pragma omp parallel for schedule(static) num_threads(threads_)
    for (std::int64_t t = 0; t < static_cast<std::int64_t> (n); ++t) dst[t] = src[idx[t]];
  }

  void
  unpermute (const SmoothPoint* in, const std::uint32_t* where, std::size_t n, SmoothPoint* out) override
  {
    const float nan = std::numeric_limits<float>::quiet_NaN ();
#pragma omp parallel for schedule(static) num_threads(threads_)
    for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i)
      out[i] = where[i] == ~std::uint32_t (0) ? SmoothPoint{nan, nan, nan, nan} : in[where[i]];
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
