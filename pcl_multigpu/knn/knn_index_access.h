/** \file knn_index_access.h
 *  \brief Internal: what the engine's other modules (normals, smoothing, orientation, ICP) read of a built
 *  KnnIndex to run their own kernels on its device-resident grids: each logical device's grid, the
 *  chunking rule, and the index's timings. Not part of the public API. */
#pragma once

#include <cstddef>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/knn/knn_index.h"

namespace pcl {
namespace multigpu {
namespace detail {

struct KnnIndexAccess
{
  /** \brief Whether build() ran. */
  static bool built (const KnnIndex& index) { return !index.grids_.empty (); }
  /** \brief Logical device i's grid (after build()); throws InvalidArgument before build(). */
  static DeviceGrid& grid (const KnnIndex& index, std::size_t i);
  /** \brief Queries per chunk on device i for per_query working bytes (see KnnIndex::chunkSize). */
  static std::size_t chunkSize (const KnnIndex& index, std::size_t i, std::size_t per_query, std::size_t range)
  {
    return index.chunkSize (i, per_query, range);
  }
  /** \brief The timings lastTimings() reports. */
  static KnnTimings& timings (const KnnIndex& index) { return index.timings_; }
};

/** \brief Fold one device's times into the call's (the slowest device; chunks added). Thread-safe. */
void mergeTimings (KnnTimings& into, const KnnTimings& t);

} // namespace detail
} // namespace multigpu
} // namespace pcl
