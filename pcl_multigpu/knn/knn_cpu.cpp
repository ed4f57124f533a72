// The CPU backend: the grid in host memory, the knn_kernel.h functors in OpenMP loops.
#include <parallel/algorithm>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <limits>
#include <numeric>
#include <vector>

#include "pcl_multigpu/knn/grid_replica.h"
#include "pcl_multigpu/knn/host_grid.h"
#include "pcl_multigpu/knn/knn_kernel.h"
#include "pcl_multigpu/normals/normal_search.h"
#include "pcl_multigpu/smoothing/gabriel_search.h"
#include "pcl_multigpu/runtime/error.h"

#ifdef _OPENMP
#include <omp.h>
#endif

namespace pcl {
namespace multigpu {
namespace detail {

double
nowMs ()
{
  return std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now ().time_since_epoch ()).count ();
}

namespace {

inline const float*
pointAt (const char* base, std::size_t stride, std::size_t i)
{
  return reinterpret_cast<const float*> (base + i * stride);
}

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

namespace {

class CpuReplica : public GridReplica
{
public:
  CpuReplica (const DevicePool& pool, std::size_t i) : device_ (pool.device (i)), threads_ (pool.cpuThreads (i)) {}

  const Device& device () const override { return device_; }
  std::size_t cells () const override { return grid_.cells (); }
  std::size_t bytesPerQuery (std::size_t, int) const override { return sizeof (std::uint64_t) + sizeof (std::uint32_t) + 16; }
  std::size_t queryBytesPerQuery (std::size_t, bool sorted) const override { return sorted ? 16 + 4 : 4; } // keyed pairs and the order (queries read in place)

  void
  build (const char* xyz, std::size_t n, std::size_t stride, GridParams& params, bool refine, double target, const BoundsRule* rule) override
  {
    const double t0 = nowMs ();
    timings = KnnTimings{};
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
  knn (const QueryBatch& b, int k, float cap2, std::int32_t* idx, float* d2, std::int32_t* counts) override
  {
    const double t0 = nowMs ();
    timings = KnnTimings{};
    const GridView g = view ();
    const std::size_t kk = static_cast<std::size_t> (k);
    auto search = [&] (float x, float y, float z, std::size_t row, std::uint64_t* scratch) {
      KnnList list{scratch, k, 0};
      knnSearch (g, x, y, z, cap2, list);
      list.write (idx + row * kk, d2 + row * kk);
      counts[row] = list.count;
    };
    if (b.self) {
      forSelf (b, search, k);
    } else {
      // Visit the queries in cell order: neighbouring iterations then read the same cells.
      std::vector<std::uint32_t> order;
      sortQueries (b, order);
      // The sort's keyed pairs (freed by now) and the order; the threads' k-entry lists.
      timings.scratch_bytes = (b.cell_order ? b.size () * 16 : 0) + order.size () * 4 + static_cast<std::size_t> (threads_) * 8 * kk;
#pragma omp parallel num_threads(threads_)
      {
        std::vector<std::uint64_t> scratch (std::max<std::size_t> (1, kk));
#pragma omp for schedule(dynamic, 256)
        for (std::int64_t t = 0; t < static_cast<std::int64_t> (order.size ()); ++t) {
          const std::size_t r = order[static_cast<std::size_t> (t)];
          const float* q = pointAt (b.host, b.stride, b.begin + r);
          search (q[0], q[1], q[2], r, scratch.data ());
        }
      }
    }
    timings.search_ms = nowMs () - t0;
  }

  void
  radiusCount (const QueryBatch& b, float radius, std::uint32_t* counts) override
  {
    const GridView g = view ();
#pragma omp parallel for schedule(dynamic, 256) num_threads(threads_)
    for (std::int64_t t = 0; t < static_cast<std::int64_t> (b.size ()); ++t) {
      float q[3];
      queryAt (b, static_cast<std::size_t> (t), q);
      counts[t] = ::pcl::multigpu::radiusCount (g, q[0], q[1], q[2], radius);
    }
  }

  void
  radiusFill (const QueryBatch& b, float radius, const std::int64_t* offsets, std::int32_t* idx, float* d2) override
  {
    const GridView g = view ();
#pragma omp parallel for schedule(dynamic, 256) num_threads(threads_)
    for (std::int64_t t = 0; t < static_cast<std::int64_t> (b.size ()); ++t) {
      float q[3];
      queryAt (b, static_cast<std::size_t> (t), q);
      ::pcl::multigpu::radiusFill (g, q[0], q[1], q[2], radius, idx + offsets[t], d2 + offsets[t]);
    }
  }

  void
  normals (const QueryBatch& b, int k, float radius, const float vp[3], float* out) override
  {
    const double t0 = nowMs ();
    timings = KnnTimings{};
    const GridView g = view ();
    const std::uint32_t* where = grid_.positions ();
    if (b.self) { // the grid's points in their (cell) order, rows by input index; NaN rows for invalid ones
      auto one = [&] (float x, float y, float z, std::size_t row, std::uint64_t* scratch) {
        KnnList list{scratch, k, 0};
        normalOfQuery (g, where, x, y, z, k, radius, vp, list, out + 4 * row);
      };
      forSelf (b, one, k);
      timings.search_ms = nowMs () - t0;
      return;
    }
#pragma omp parallel num_threads(threads_)
    {
      std::vector<std::uint64_t> scratch (static_cast<std::size_t> (std::max (1, k)));
#pragma omp for schedule(dynamic, 256)
      for (std::int64_t t = 0; t < static_cast<std::int64_t> (b.size ()); ++t) {
        float q[3];
        queryAt (b, static_cast<std::size_t> (t), q);
        KnnList list{scratch.data (), k, 0};
        normalOfQuery (g, where, q[0], q[1], q[2], k, radius, vp, list, out + 4 * t);
      }
    }
    timings.search_ms = nowMs () - t0;
  }

  double
  gabriel (std::size_t begin, std::size_t end, int k, float alpha, std::size_t budget, DeviceBuffer<std::int64_t>& offsets,
           DeviceBuffer<std::int32_t>& nbr) override
  {
    const GridView g = view ();
    const std::uint32_t* where = grid_.positions ();
    const std::size_t n = end - begin, kk = static_cast<std::size_t> (std::max (k, 0));
    const float alpha2 = alpha * alpha;
    offsets.reserve (device_, n + 1);
    offsets.data ()[0] = 0;
    // Chunks: rows of width k in scratch, then appended to nbr (which grows as needed).
    const std::size_t chunk = std::max<std::size_t> (1024, budget / (4 * kk + 16));
    std::vector<std::int32_t> rows;
    std::vector<std::int32_t> counts;
    std::vector<double> lens;
    std::vector<std::int32_t> all;
    all.reserve (n * std::min<std::size_t> (kk, 12));
    double total = 0.0;
    for (std::size_t c0 = 0; c0 < n; c0 += chunk) {
      const std::size_t m = std::min (chunk, n - c0);
      rows.resize (m * kk);
      counts.assign (m, 0);
      lens.assign (m, 0.0);
#pragma omp parallel num_threads(threads_)
      {
        std::vector<std::uint64_t> keys (kk + 1);
        std::vector<float> cx (kk + 1), cy (kk + 1), cz (kk + 1);
        std::vector<std::int32_t> pos (kk + 1);
        const GabrielScratch s{keys.data (), cx.data (), cy.data (), cz.data (), pos.data ()};
#pragma omp for schedule(dynamic, 256)
        for (std::int64_t t = 0; t < static_cast<std::int64_t> (m); ++t) {
          float len = 0.f;
          const std::size_t r = static_cast<std::size_t> (t);
          counts[r] = k > 0 ? gabrielRow (g, where, begin + c0 + r, k, alpha2, s, rows.data () + r * kk, len) : 0;
          lens[r] = len;
        }
      }
      for (std::size_t r = 0; r < m; ++r) {
        all.insert (all.end (), rows.begin () + static_cast<std::ptrdiff_t> (r * kk),
                    rows.begin () + static_cast<std::ptrdiff_t> (r * kk + static_cast<std::size_t> (counts[r])));
        offsets.data ()[c0 + r + 1] = static_cast<std::int64_t> (all.size ());
        total += lens[r];
      }
    }
    nbr.reserve (device_, all.size ());
    if (!all.empty ()) std::memcpy (nbr.data (), all.data (), all.size () * sizeof (std::int32_t));
    return total;
  }

  void
  exportPoints (const float centre[3], SmoothPoint* out) override
  {
    const std::vector<GridPoint>& pts = grid_.points ();
#pragma omp parallel for schedule(static) num_threads(threads_)
    for (std::int64_t j = 0; j < static_cast<std::int64_t> (pts.size ()); ++j) {
      const GridPoint& p = pts[static_cast<std::size_t> (j)];
      out[j] = SmoothPoint{p.x - centre[0], p.y - centre[1], p.z - centre[2], 0.f};
    }
  }

  void
  sortedIndices (std::uint32_t* host) override
  {
    const std::vector<GridPoint>& pts = grid_.points ();
    for (std::size_t j = 0; j < pts.size (); ++j) host[j] = static_cast<std::uint32_t> (pts[j].index);
  }

  GridView gridView () const override { return view (); }
  const std::uint32_t* positions () const override { return grid_.positions (); }
  void copy (void* dst, const void* src, std::size_t bytes) override { std::memcpy (dst, src, bytes); }

private:
  void
  queryAt (const QueryBatch& b, std::size_t t, float q[3]) const
  {
    if (b.self) {
      const std::size_t i = b.begin + t;
      const std::uint32_t pos = grid_.position (i);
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

  template <typename Search>
  void
  forSelf (const QueryBatch& b, Search& search, int k)
  {
    // Self queries in the grid's own (cell) order; rows of the batch's range only.
#pragma omp parallel num_threads(threads_)
    {
      std::vector<std::uint64_t> scratch (std::max (1, k));
      const std::vector<GridPoint>& points = grid_.points ();
#pragma omp for schedule(dynamic, 256)
      for (std::int64_t j = 0; j < static_cast<std::int64_t> (points.size ()); ++j) {
        const GridPoint& p = points[static_cast<std::size_t> (j)];
        const std::size_t i = static_cast<std::size_t> (p.index);
        if (i >= b.begin && i < b.end) search (p.x, p.y, p.z, i - b.begin, scratch.data ());
      }
#pragma omp single
      for (std::uint32_t i : grid_.invalid ())
        if (i >= b.begin && i < b.end) search (NAN, NAN, NAN, i - b.begin, scratch.data ());
    }
  }

  void
  sortQueries (const QueryBatch& b, std::vector<std::uint32_t>& order) const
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

  GridView view () const { return grid_.view (); }

  Device device_;
  int threads_;
  HostGrid grid_;
};

} // namespace

std::unique_ptr<GridReplica>
makeCpuReplica (const DevicePool& pool, std::size_t i)
{
  return std::make_unique<CpuReplica> (pool, i);
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
