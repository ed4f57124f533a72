/** \file grid_cpu.h
 *  \brief Internal: the CPU backend's DeviceGrid (a HostGrid) and the query loops the algorithms' CPU
 *  files run over it (OpenMP on the device's threads). */
#pragma once

#include <cmath>
#include <cstdint>
#include <vector>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/grid/host_grid.h"

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief Point i of a host array of structs, stride bytes apart. */
inline const float*
pointAt (const char* base, std::size_t stride, std::size_t i)
{
  return reinterpret_cast<const float*> (base + i * stride);
}

/** \brief A CPU logical device's grid. */
class CpuGrid : public DeviceGrid
{
public:
  CpuGrid (const DevicePool& pool, std::size_t i);

  const Device& device () const override { return device_; }
  void build (const char* xyz, std::size_t n, std::size_t stride, GridParams& params, bool refine, double target,
              const BoundsRule* rule) override;
  std::size_t cells () const override { return grid_.cells (); }
  GridView view () const override { return grid_.view (); }
  const std::uint32_t* positions () const override { return grid_.positions (); }
  void sortedIndices (std::uint32_t* host) override;
  /** \brief Keyed pairs and the order (the queries are read in place). */
  std::size_t queryBytesPerQuery (std::size_t, bool sorted) const override { return sorted ? 16 + 4 : 4; }
  void copy (void* dst, const void* src, std::size_t bytes) override;

  const HostGrid& host () const { return grid_; }
  /** \brief OpenMP threads this logical device runs on. */
  int threads () const { return threads_; }

  /** \brief Query t of a batch (NaN for a self query of an invalid point). */
  void queryAt (const QueryBatch& b, std::size_t t, float q[3]) const;
  /** \brief The order in which to visit a host batch's queries: by cell (neighbouring iterations then
   *  read the same cells), or as given when the batch says so. */
  void sortQueries (const QueryBatch& b, std::vector<std::uint32_t>& order) const;

  /** \brief search(x, y, z, row, scratch) for the self queries of the batch, in the grid's own (cell)
   *  order; the invalid points' rows with NaN coordinates. scratch holds max(1, k) entries a thread. */
  template <typename Search>
  void
  forSelf (const QueryBatch& b, Search& search, int k) const
  {
#pragma omp parallel num_threads(threads_)
    {
      std::vector<std::uint64_t> scratch (static_cast<std::size_t> (k > 1 ? k : 1));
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

private:
  Device device_;
  int threads_;
  HostGrid grid_;
};

} // namespace detail
} // namespace multigpu
} // namespace pcl
