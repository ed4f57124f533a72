/** \file host_knn.h
 *  \brief kNN and radius queries of single points on a HostGrid (grid/host_grid.h), on the calling
 *  thread: the functors of knn_kernel.h, so the same answers as KnnIndex. For the PCL adapter's point
 *  calls and the geodesic path's endpoint snapping, where a device round trip would cost more. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

#include "pcl_multigpu/grid/host_grid.h"

namespace pcl {
namespace multigpu {

/** \brief Exact kNN (squared distance < cap2) of one query: writes min(k, grid.validSize()) entries,
 *  returns how many were found. scratch holds k entries. */
int hostKnn (const HostGrid& grid, float x, float y, float z, int k, float cap2, std::uint64_t* scratch, std::int32_t* idx, float* d2);

/** \brief Every point with squared distance < radius^2, in grid order (unsorted), appended. */
std::size_t hostRadius (const HostGrid& grid, float x, float y, float z, float radius, std::vector<std::int32_t>& idx,
                        std::vector<float>& d2);

} // namespace multigpu
} // namespace pcl
