/** \file partitioned_normals.h
 *  \brief Normals over a PartitionedKnnIndex (issue 29): each rank gets the normals of its share of the
 *  points, computed from the exact kNN rows of the partitioned index and its neighbours' coordinates (a
 *  neighbour another rank owns is asked of that rank once, through a GhostExchange).
 *
 *  The rows are selfNormals()' of one KnnIndex over all ranks' points (the ranks' shares one after
 *  another), bit for bit on the CPU backend: the same neighbourhood (the k smallest (squared distance,
 *  global index), at most k within a finite radius), accumulated in the same order (the row's), with the
 *  same functors (normal_kernel.h). The rows are computed on the host (OpenMP): on CUDA the search runs
 *  on the devices, the covariances after it on the host. A neighbourhood of every point within a radius
 *  (k == 0) is accumulated in the grid's visiting order, which a partition does not reproduce: it is not
 *  offered here (InvalidArgument). */
#pragma once

#include <cstddef>
#include <cstdint>
#include <limits>
#include <vector>

#include "pcl_multigpu/knn/partitioned_knn.h"
#include "pcl_multigpu/runtime/host_memory.h"

namespace pcl {
namespace multigpu {

/** \brief Collective: normals (nx, ny, nz, curvature; NaN where fewer than 3 neighbours or for a NaN
 *  point) of this rank's points of the index, which was built on `xyz` (index.localSize() points,
 *  stride_bytes apart). k >= 1 neighbours, at most k within `radius` when it is finite; flipped toward
 *  the viewpoint (null: the origin) as PCL does. out gets 4 x index.localSize() floats. */
void partitionedSelfNormals (PartitionedKnnIndex& index, const float* xyz, std::size_t stride_bytes, int k, float radius,
                             const float viewpoint[3], std::vector<float>& out);

/** \brief The same from rows already searched: the first min(k, rows.k) entries of each row of
 *  `rows` (index.selfKnn() with at least k, or exactly k with the radius cap). */
void partitionedNormalsFromRows (PartitionedKnnIndex& index, const float* xyz, std::size_t stride_bytes, const PartitionedKnnResult& rows,
                                 int k, const float viewpoint[3], std::vector<float>& out);

namespace detail {
/** \brief Packed xyz of n points stride_bytes apart. */
HostVector<float> packedPoints (const float* xyz, std::size_t n, std::size_t stride_bytes);
} // namespace detail

} // namespace multigpu
} // namespace pcl
