// The CPU backend of the normals: normalOfQuery (normal_search.h) in OpenMP loops over the grid.
#include <algorithm>
#include <vector>

#include "pcl_multigpu/grid/grid_cpu.h"
#include "pcl_multigpu/normals/normal_search.h"
#include "pcl_multigpu/normals/normals_backend.h"

namespace pcl {
namespace multigpu {
namespace detail {

void
normalRowsCpu (DeviceGrid& dg, const QueryBatch& b, int k, float radius, const float vp[3], float* out)
{
  CpuGrid& grid = static_cast<CpuGrid&> (dg);
  const double t0 = nowMs ();
  grid.timings = GridTimings{};
  const GridView g = grid.view ();
  const std::uint32_t* where = grid.positions ();
  if (b.self) { // the grid's points in their (cell) order, rows by input index; NaN rows for invalid ones
    auto one = [&] (float x, float y, float z, std::size_t row, std::uint64_t* scratch) {
      KnnList list{scratch, k, 0};
      normalOfQuery (g, where, x, y, z, k, radius, vp, list, out + 4 * row);
    };
    grid.forSelf (b, one, k);
    grid.timings.search_ms = nowMs () - t0;
    return;
  }
#pragma omp parallel num_threads(grid.threads ())
  {
    std::vector<std::uint64_t> scratch (static_cast<std::size_t> (std::max (1, k)));
#pragma omp for schedule(dynamic, 256)
    for (std::int64_t t = 0; t < static_cast<std::int64_t> (b.size ()); ++t) {
      float q[3];
      grid.queryAt (b, static_cast<std::size_t> (t), q);
      KnnList list{scratch.data (), k, 0};
      normalOfQuery (g, where, q[0], q[1], q[2], k, radius, vp, list, out + 4 * t);
    }
  }
  grid.timings.search_ms = nowMs () - t0;
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
