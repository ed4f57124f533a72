// The CPU backend of the Gabriel rows: gabrielRow (gabriel_search.h) in OpenMP loops over the grid.
#include <algorithm>
#include <cstring>
#include <vector>

#include "pcl_multigpu/grid/grid_cpu.h"
#include "pcl_multigpu/runtime/exact_sum.h"
#include "pcl_multigpu/smoothing/gabriel_rows.h"
#include "pcl_multigpu/smoothing/gabriel_search.h"

namespace pcl {
namespace multigpu {
namespace detail {

namespace {

/** \brief Add n floats to sum, on the host's threads (each thread's own sum, merged: exact, so the
 *  split does not matter). */
void
addLengths (ExactFloatSum& sum, const float* lens, std::size_t n)
{
#pragma omp parallel
  {
    ExactFloatSum mine;
#pragma omp for schedule(static) nowait
    for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) mine.add (lens[i]);
#pragma omp critical
    sum.merge (mine);
  }
}

} // namespace

ExactFloatSum
gabrielRowsCpu (DeviceGrid& dg, std::size_t begin, std::size_t end, int k, float alpha, std::size_t budget,
                DeviceBuffer<std::int64_t>& offsets, DeviceBuffer<std::int32_t>& nbr)
{
  const CpuGrid& grid = static_cast<const CpuGrid&> (dg);
  const GridView g = grid.view ();
  const std::uint32_t* where = grid.positions ();
  const std::size_t n = end - begin, kk = static_cast<std::size_t> (std::max (k, 0));
  const float alpha2 = alpha * alpha;
  offsets.reserve (grid.device (), n + 1);
  offsets.data ()[0] = 0;
  // Chunks: rows of width k in scratch, then appended to nbr (which grows as needed).
  const std::size_t chunk = std::max<std::size_t> (1024, budget / (4 * kk + 16));
  std::vector<std::int32_t> rows;
  std::vector<std::int32_t> counts;
  std::vector<float> lens;
  std::vector<std::int32_t> all;
  all.reserve (n * std::min<std::size_t> (kk, 12));
  ExactFloatSum total; // the same bits however the rows are split (devices, ranks)
  for (std::size_t c0 = 0; c0 < n; c0 += chunk) {
    const std::size_t m = std::min (chunk, n - c0);
    rows.resize (m * kk);
    counts.assign (m, 0);
    lens.assign (m, 0.f);
#pragma omp parallel num_threads(grid.threads ())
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
    }
    addLengths (total, lens.data (), m);
  }
  nbr.reserve (grid.device (), all.size ());
  if (!all.empty ()) std::memcpy (nbr.data (), all.data (), all.size () * sizeof (std::int32_t));
  return total;
}

void
exportPointsCpu (DeviceGrid& dg, const float centre[3], std::size_t begin, std::size_t end, const std::uint32_t* halo, std::size_t halo_n,
                 SmoothPoint* out)
{
  const CpuGrid& grid = static_cast<const CpuGrid&> (dg);
  const std::vector<GridPoint>& pts = grid.host ().points ();
  const std::size_t own = end - begin;
#pragma omp parallel for schedule(static) num_threads(grid.threads ())
  for (std::int64_t t = 0; t < static_cast<std::int64_t> (own + halo_n); ++t) {
    const std::size_t u = static_cast<std::size_t> (t);
    const GridPoint& p = pts[u < own ? begin + u : halo[u - own]];
    out[t] = SmoothPoint{p.x - centre[0], p.y - centre[1], p.z - centre[2], 0.f};
  }
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
