// The CPU backend of kNN and radius search: the knn_kernel.h functors in OpenMP loops over the grid.
#include <algorithm>
#include <vector>

#include "pcl_multigpu/grid/grid_cpu.h"
#include "pcl_multigpu/knn/knn_backend.h"
#include "pcl_multigpu/knn/knn_kernel.h"

namespace pcl {
namespace multigpu {
namespace detail {

std::size_t
knnBytesPerQueryCpu (const DeviceGrid&, std::size_t, int)
{
  return sizeof (std::uint64_t) + sizeof (std::uint32_t) + 16;
}

void
knnRowsCpu (DeviceGrid& dg, const QueryBatch& b, int k, float cap2, KnnKernel, std::int32_t* idx, float* d2, std::int32_t* counts)
{
  CpuGrid& grid = static_cast<CpuGrid&> (dg);
  const double t0 = nowMs ();
  grid.timings = GridTimings{};
  const GridView g = grid.view ();
  const std::size_t kk = static_cast<std::size_t> (k);
  auto search = [&] (float x, float y, float z, std::size_t row, std::uint64_t* scratch) {
    KnnList list{scratch, k, 0};
    knnSearch (g, x, y, z, cap2, list);
    list.write (idx + row * kk, d2 + row * kk);
    counts[row] = list.count;
  };
  if (b.self) {
    grid.forSelf (b, search, k);
  } else {
    // Visit the queries in cell order: neighbouring iterations then read the same cells.
    std::vector<std::uint32_t> order;
    grid.sortQueries (b, order);
    // The sort's keyed pairs (freed by now) and the order; the threads' k-entry lists.
    grid.timings.scratch_bytes =
        (b.cell_order ? b.size () * 16 : 0) + order.size () * 4 + static_cast<std::size_t> (grid.threads ()) * 8 * kk;
#pragma omp parallel num_threads(grid.threads ())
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
  grid.timings.search_ms = nowMs () - t0;
}

void
radiusCountsCpu (DeviceGrid& dg, const QueryBatch& b, float radius, std::uint32_t* counts)
{
  const CpuGrid& grid = static_cast<const CpuGrid&> (dg);
  const GridView g = grid.view ();
#pragma omp parallel for schedule(dynamic, 256) num_threads(grid.threads ())
  for (std::int64_t t = 0; t < static_cast<std::int64_t> (b.size ()); ++t) {
    float q[3];
    grid.queryAt (b, static_cast<std::size_t> (t), q);
    counts[t] = radiusCount (g, q[0], q[1], q[2], radius);
  }
}

void
radiusRowsCpu (DeviceGrid& dg, const QueryBatch& b, float radius, const std::int64_t* offsets, std::int32_t* idx, float* d2)
{
  const CpuGrid& grid = static_cast<const CpuGrid&> (dg);
  const GridView g = grid.view ();
#pragma omp parallel for schedule(dynamic, 256) num_threads(grid.threads ())
  for (std::int64_t t = 0; t < static_cast<std::int64_t> (b.size ()); ++t) {
    float q[3];
    grid.queryAt (b, static_cast<std::size_t> (t), q);
    radiusFill (g, q[0], q[1], q[2], radius, idx + offsets[t], d2 + offsets[t]);
  }
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
