// The CPU backend's grid: a HostGrid in the device's host memory, and the helpers both backends share
// (the dense table rule, the host bounding box, the clock).
#include "pcl_multigpu/grid/grid_cpu.h"

#include <parallel/algorithm>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <utility>

namespace pcl {
namespace multigpu {
namespace detail {

double
nowMs ()
{
  return std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now ().time_since_epoch ()).count ();
}

namespace {

/** \brief Dense cell table when the Morton space of the grid is small: O(1) lookups at every level. */
inline std::uint64_t
denseSize (const GridParams& p)
{
  return std::uint64_t (1) << (3 * mortonBitsPerAxis (p));
}

} // namespace

/** \brief Whether a grid gets a dense cell table: its Morton space is at most 4 entries per point (or
 *  2^22 entries). Shared by both backends so that their lookups agree. */
bool
useDenseTable (const GridParams& p)
{
  const std::uint64_t limit = std::max<std::uint64_t> (std::uint64_t (1) << 22, 4 * static_cast<std::uint64_t> (p.n_valid));
  return denseSize (p) <= limit;
}

std::uint64_t denseTableSize (const GridParams& p) { return denseSize (p); }

void
hostBoundingBox (const char* xyz, std::size_t n, std::size_t stride, float bmin[3], float bmax[3], std::size_t& n_valid)
{
  float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  std::size_t count = 0;
#pragma omp parallel
  {
    float l[3] = {INFINITY, INFINITY, INFINITY}, h[3] = {-INFINITY, -INFINITY, -INFINITY};
    std::size_t c = 0;
#pragma omp for nowait schedule(static)
    for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
      const float* p = pointAt (xyz, stride, static_cast<std::size_t> (i));
      if (!finite3 (p[0], p[1], p[2])) continue;
      ++c;
      for (int a = 0; a < 3; ++a) {
        l[a] = std::min (l[a], p[a]);
        h[a] = std::max (h[a], p[a]);
      }
    }
#pragma omp critical
    {
      count += c;
      for (int a = 0; a < 3; ++a) {
        lo[a] = std::min (lo[a], l[a]);
        hi[a] = std::max (hi[a], h[a]);
      }
    }
  }
  n_valid = count;
  for (int a = 0; a < 3; ++a) { // + 0.f: a zero bound is +0 whichever zero came first (as on the devices)
    bmin[a] = count ? lo[a] + 0.f : 0.f;
    bmax[a] = count ? hi[a] + 0.f : 0.f;
  }
}

CpuGrid::CpuGrid (const DevicePool& pool, std::size_t i) : device_ (pool.device (i)), threads_ (pool.cpuThreads (i)) {}

void
CpuGrid::build (const char* xyz, std::size_t n, std::size_t stride, GridParams& params, bool refine, double target, const BoundsRule* rule)
{
  const double t0 = nowMs ();
  timings = GridTimings{};
  if (rule) {
    float bmin[3], bmax[3];
    std::size_t n_valid = 0;
    hostBoundingBox (xyz, n, stride, bmin, bmax, n_valid);
    params = rule->params (bmin, bmax, n_valid);
  }
  grid_.build (xyz, n, stride, params, refine, target, threads_);
  timings.build_ms = nowMs () - t0;
}

void
CpuGrid::sortedIndices (std::uint32_t* host)
{
  const std::vector<GridPoint>& pts = grid_.points ();
  for (std::size_t j = 0; j < pts.size (); ++j) host[j] = static_cast<std::uint32_t> (pts[j].index);
}

void
CpuGrid::copy (void* dst, const void* src, std::size_t bytes)
{
  if (bytes) std::memcpy (dst, src, bytes);
}

void
CpuGrid::queryAt (const QueryBatch& b, std::size_t t, float q[3]) const
{
  if (b.self) {
    const std::uint32_t pos = grid_.position (b.begin + t);
    if (pos == HostGrid::kInvalid) {
      q[0] = q[1] = q[2] = NAN;
    } else {
      q[0] = grid_.points ()[pos].x;
      q[1] = grid_.points ()[pos].y;
      q[2] = grid_.points ()[pos].z;
    }
    return;
  }
  const float* p = pointAt (b.host, b.stride, b.begin + t);
  q[0] = p[0];
  q[1] = p[1];
  q[2] = p[2];
}

void
CpuGrid::sortQueries (const QueryBatch& b, std::vector<std::uint32_t>& order) const
{
  const GridView g = view ();
  const std::size_t m = b.size ();
  if (!b.cell_order) {
    order.resize (m);
    for (std::size_t t = 0; t < m; ++t) order[t] = static_cast<std::uint32_t> (t);
    return;
  }
  std::vector<std::pair<std::uint64_t, std::uint32_t>> keyed (m);
#pragma omp parallel for schedule(static) num_threads(threads_)
  for (std::int64_t t = 0; t < static_cast<std::int64_t> (m); ++t) {
    const float* q = pointAt (b.host, b.stride, b.begin + static_cast<std::size_t> (t));
    const std::uint64_t key = finite3 (q[0], q[1], q[2]) ? g.pointKey (q[0], q[1], q[2]) : ~std::uint64_t (0);
    keyed[static_cast<std::size_t> (t)] = {key, static_cast<std::uint32_t> (t)};
  }
  __gnu_parallel::sort (keyed.begin (), keyed.end ());
  order.resize (m);
  for (std::size_t t = 0; t < m; ++t) order[t] = keyed[t].second;
}

std::unique_ptr<DeviceGrid>
makeCpuGrid (const DevicePool& pool, std::size_t i)
{
  return std::make_unique<CpuGrid> (pool, i);
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
