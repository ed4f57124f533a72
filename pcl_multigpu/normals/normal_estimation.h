/** \file normal_estimation.h
 *  \brief Surface normals over a built KnnIndex, as pcl::NormalEstimation computes them: neighbourhood =
 *  the k nearest (k > 0; at most k within a finite radius) or every point within the radius (k == 0);
 *  covariance in double, smallest eigenvector (normal_kernel.h), curvature lambda0 / trace, flipped toward
 *  the viewpoint. Rows are (nx, ny, nz, curvature), NaN where fewer than 3 neighbours or for a non-finite
 *  query. The neighbourhoods never leave the devices. Throws InvalidArgument for k < 0, k == 0 without a
 *  radius > 0, a bad stride, or an index that was never built. */
#pragma once

#include <cstddef>
#include <functional>
#include <vector>

#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/runtime/buffer.h"

namespace pcl {
namespace multigpu {

/** \brief Progress of a normals call (optional: none by default, and then nothing is done for it):
 *  (queries done, queries in all). On CPU devices as the rows are done (every 4096 rows of the device's
 *  first thread), on CUDA devices after each chunk of queries: with a callback their queries go in chunks
 *  of at most a 32nd of each device's range (at least 65536 queries), each waited for. The same rows, bit
 *  for bit. Called on the pool's threads, one call at a time, done never decreasing, the last call with
 *  done == total (none when there is no query). Must not throw. */
using NormalsProgress = std::function<void (std::size_t done, std::size_t total)>;

/** \brief Normals left on the devices (selfNormalsOnDevices): one part per logical device, its query
 *  range's rows of (nx, ny, nz, curvature). */
struct DeviceNormals
{
  struct Part
  {
    std::size_t pool_index = 0;
    void* stream = nullptr; ///< the pool's stream of its device: toHost's copies run on it
    Range queries;
    DeviceBuffer<float> rows; ///< 4 floats a query
  };
  std::size_t n_queries = 0;
  std::vector<Part> parts;

  /** \brief Copy every row to host memory (in the query order): out gets 4 x n_queries floats. */
  void toHost (std::vector<float>& out) const;
};

/** \brief Normals of nq host queries (stride bytes apart) against the index's points: out gets
 *  4 x nq floats. */
void normals (const KnnIndex& index, const float* queries, std::size_t nq, std::size_t stride_bytes, int k, float radius,
              const float viewpoint[3], std::vector<float>& out, const NormalsProgress& progress = {});
/** \brief Normals of the index's own points, in their input order (NaN rows for the non-finite ones):
 *  nothing uploaded or sorted again, the grid's own order visited. */
void selfNormals (const KnnIndex& index, int k, float radius, const float viewpoint[3], std::vector<float>& out,
                  const NormalsProgress& progress = {});
/** \brief selfNormals() left on the devices (each its query range's rows), for a next step there (the
 *  orientation's forest: orientedNormals() of orientation/normal_orientation.h). */
void selfNormalsOnDevices (const KnnIndex& index, int k, float radius, const float viewpoint[3], DeviceNormals& out,
                           const NormalsProgress& progress = {});

} // namespace multigpu
} // namespace pcl
