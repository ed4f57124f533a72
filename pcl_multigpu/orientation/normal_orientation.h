/** \file normal_orientation.h
 *  \brief Consistent orientation of unoriented normals by a minimum spanning forest of the kNN graph
 *  (Hoppe's method; parallel Borůvka, see boruvka_kernel.h), on the device pool. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <vector>

#include "pcl_multigpu/knn/knn_index.h"

namespace pcl {
namespace multigpu {

/** \brief Progress of an orientation (OrientationOptions::progress): (step, done, total), on the caller's
 *  thread except where said, each step begun with done == 0 and ended with done == total:
 *  - "normals" (orientedNormals() only): the queries done of all, from the pool's threads, one call at a
 *    time (NormalsProgress);
 *  - "index" (orientNormals() over a pool only: the graph's grid), then "graph" (the kNN graph): (0, 1), (1, 1);
 *  - "forest": after every Borůvka round, the forest's edges so far of total = points - 1 (their most),
 *    then (total, total).
 *  Must not throw. */
using OrientationProgress = std::function<void (const char* step, std::size_t done, std::size_t total)>;

/** \brief Options of orientNormals(). */
struct OrientationOptions
{
  int k = 12;                           ///< neighbours per point in the graph (CloudCompare and MeshLab use 12)
  bool use_viewpoint = false;           ///< anchor each component at the point nearest the viewpoint
  float viewpoint[3] = {0.f, 0.f, 0.f}; ///< ... its normal toward it; otherwise the largest z toward +z
  /** \brief Across creases (normals more than 60 degrees apart) weight and sign from the reflected
   *  relation (OrientGraph::relation, after König and Gumhold 2009) instead of n_i . n_j: for scans with
   *  sharp edges (buildings, machined parts: building.ply 43% -> 87% in sign with its given normals); off,
   *  Hoppe's weights everywhere, which smooth noisy surfaces orient slightly better with. */
  bool crease_aware = false;
  /** \brief Also return the per-point arrays of OrientationResult (flipped, component, forest): on CUDA
   *  13 bytes a point more to download (at 30M points about 150 ms of host page faults and copies); off,
   *  only the counts. */
  bool per_point = false;
  /** \brief Optional (none by default, and then nothing is done for it): see OrientationProgress. The same
   *  result with or without it, bit for bit. */
  OrientationProgress progress;
};

/** \brief What orientNormals() did. */
struct OrientationResult
{
  std::size_t components = 0;  ///< trees of the forest over the valid points (isolated points included)
  std::size_t tree_edges = 0;  ///< edges of the forest
  int rounds = 0;              ///< Borůvka rounds
  std::size_t valid = 0;       ///< points with a finite position and normal
  std::size_t flipped_count = 0; ///< normals negated
  double normals_ms = 0.0;     ///< orientedNormals(): the normals (kNN, covariance, eigenvector)
  double knn_ms = 0.0;         ///< building the graph
  double mst_ms = 0.0;         ///< forest and orientation (orientedNormals(): the normals' download included)
  // With OrientationOptions::per_point only (else empty):
  std::vector<std::uint8_t> flipped;  ///< 1 where the normal was negated
  std::vector<std::int32_t> component; ///< the component (its root's index) of every point, -1 for invalid ones
  std::vector<std::uint64_t> forest;   ///< the forest's edges, as keys (weight bits << 32 | u * k + slot), sorted
};

/** \brief Orient n normals (packed nx ny nz, in place) of the n points (packed xyz) consistently: on the
 *  kNN graph with weights 1 - |n_i . n_j| (with crease_aware, across creases the reflected relation of
 *  OrientGraph::relation decides weight and sign), its minimum spanning forest by
 *  Borůvka, every normal flipped
 *  where it disagrees with its tree neighbour's, one root per connected component anchored as the options
 *  say. Non-finite points or normals are left alone (component -1). The forest is the same on every
 *  backend and every split of the pool (all edges have distinct keys, minima are order independent).
 *  Both backends split the edges of every round over the pool's logical devices (on CUDA, device 0
 *  merges the per-device minima and contracts, and sends the labels back): the same forest for every
 *  split. On CUDA the graph's rows stay where the kNN wrote them (each device's own rows, device 0 also a
 *  copy of the others'), every node's normal, point and label on each device, 4 bytes of weight an edge. */
OrientationResult orientNormals (const DevicePool::Ptr& pool, const float* points, std::size_t n, float* normals,
                                 const OrientationOptions& options = OrientationOptions ());

/** \brief The same over the points an index was built on (`points`: those index.size() points, packed
 *  xyz, the array given to its build()), its grid reused for the graph (no second grid, no second upload
 *  of the points for it): what a pipeline computing normals and then their orientation calls. normals:
 *  index.size() rows of `normal_stride` floats (3 for packed nx ny nz, 4 for selfNormals'
 *  nx ny nz curvature rows), negated in place; the options' k + 1 must not exceed the index's points. */
OrientationResult orientNormals (const KnnIndex& index, const float* points, float* normals, std::size_t normal_stride,
                                 const OrientationOptions& options = OrientationOptions ());

/** \brief Normals and their orientation in one pass over the devices: selfNormals (index, k, radius,
 *  viewpoint, out) of the index's points, then orientNormals (index, points, out, 4, options), the
 *  normals kept on the GPUs in between (no download and upload between the two steps; the graph on the
 *  same grid, the points read from it). The same out, bit for bit, as those two calls. */
OrientationResult orientedNormals (const KnnIndex& index, const float* points, int k, float radius, const float viewpoint[3],
                                   std::vector<float>& out, const OrientationOptions& options = OrientationOptions ());

} // namespace multigpu
} // namespace pcl
