/** \file partitioned_smoother.h
 *  \brief PartitionedSmoother: elliptic Gabriel Taubin smoothing of a cloud spread over ranks (issue 29),
 *  each rank holding its share and a halo of the others' points, with the per-pass halo exchange between
 *  the ranks.
 *
 *  build() takes the exact k + 1 nearest of each of this rank's points from a PartitionedKnnIndex, moves
 *  the points with their rows to the ranks of their partitions (SpatialRows: a point's neighbours are then
 *  mostly on its rank, whatever the order of the shares), fetches the coordinates of the neighbours other
 *  ranks hold (the ghosts, once), and runs the elliptic Gabriel test of gabriel_kernel.h on them. smooth()
 *  then runs the passes: each rank updates the points it holds, and after every pass sends each other
 *  rank the new positions of the points in that rank's halo (the same pattern every pass; 16 bytes a
 *  ghost). result() brings the points back to the shares they came from.
 *
 *  The result is TaubinSmoother's on one CPU device over all ranks' points (their shares one after
 *  another), bit for bit:
 *  - the same rows: the k smallest (squared distance, global index), the test in that order;
 *  - each row's entries in the order of that smoother's passes, ascending in its grid's sorted order. The
 *    ranks compute that grid (globalGridParams: the box, the occupied cells' exact count and the surface
 *    rule) and sort a row by (cell key, global index);
 *  - the same centre (the valid points' box), the same update functions (addShare, combine, updated);
 *  - the same sigma: the mean edge length from the exact sum of the rows' float lengths (ExactFloatSum,
 *    reduced over the ranks as integers), which is what TaubinSmoother computes on either backend.
 *  The passes run on the host (OpenMP), whatever the index's devices; on CUDA ranks the search runs on the
 *  devices. NaN/Inf points are not smoothed and are nobody's neighbour. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <vector>

#include "pcl_multigpu/knn/partitioned_knn.h"
#include "pcl_multigpu/knn/spatial_rows.h"
#include "pcl_multigpu/runtime/ghost_exchange.h"
#include "pcl_multigpu/runtime/host_memory.h"
#include "pcl_multigpu/smoothing/gabriel_kernel.h"
#include "pcl_multigpu/smoothing/taubin_smoother.h"

namespace pcl {
namespace multigpu {

/** \brief This rank's costs of the last build() and smooth(), in milliseconds, and its halo. */
struct PartitionedSmoothTimings
{
  double search_ms = 0.0;         ///< the partitioned kNN of the rows
  double gabriel_ms = 0.0;        ///< the ghosts' coordinates, the tests, the rows' order and the mean edge
  double smooth_ms = 0.0;         ///< the passes' updates (this rank's points)
  double exchange_ms = 0.0;       ///< the per-pass halo exchanges (with the waits for the other ranks)
  double wall_ms = 0.0;           ///< smooth() from call to return
  std::size_t passes = 0;         ///< passes of the last smooth()
  std::size_t held_points = 0;    ///< points this rank smooths (moved to its partitions)
  std::size_t ghost_points = 0;   ///< other ranks' points this rank reads
  std::uint64_t bytes_per_pass = 0; ///< bytes this rank sends after each pass
};

/** \brief Elliptic Gabriel Taubin smoothing over the ranks of a PartitionedKnnIndex. Every method but the
 *  getters is collective. Not copyable. */
class PartitionedSmoother
{
public:
  /** \brief Over `index`, built (collectively) on this rank's points; the index must outlive build(). */
  explicit PartitionedSmoother (PartitionedKnnIndex& index) : index_ (index) {}
  PartitionedSmoother (const PartitionedSmoother&) = delete;
  PartitionedSmoother& operator= (const PartitionedSmoother&) = delete;

  /** \brief The neighbourhoods of this rank's points (xyz: the index.localSize() points given to the
   *  index's build(), stride_bytes apart): the k nearest (1 <= k <= 127; fewer when the cloud has fewer
   *  other valid points), pruned by the elliptic Gabriel test with aspect ratio alpha in (0, 1]. Bad
   *  arguments on any rank throw InvalidArgument on every rank. */
  void build (const float* xyz, std::size_t stride_bytes, int k, float alpha);

  /** \brief `iterations` Taubin iterations (a lambda pass then a mu pass each) from the current positions;
   *  sigma as TaubinSmoother::smooth (0: TaubinSmoother::kDefaultSigmaFactor x meanEdgeLength(); +inf:
   *  uniform weights). progress (optional; iterations done, asked) about every 1% and at the end. */
  void smooth (int iterations, float lambda, float mu, double sigma = 0.0, const SmoothProgress& progress = {});
  /** \brief Back to the positions given to build(). */
  void reset ();
  /** \brief Collective: the current positions of this rank's valid points into xyz (index.localSize()
   *  points at stride_bytes); the invalid points' entries are not touched. */
  void result (float* xyz, std::size_t stride_bytes) const;

  /** \brief Directed edges over all ranks. */
  std::uint64_t edges () const { return edges_; }
  /** \brief Mean edge length over all ranks (0 without edges). */
  double meanEdgeLength () const { return mean_edge_; }
  /** \brief Collective: the rows of this rank's points in global indices (CSR over its share, in the
   *  passes' order). */
  void graph (std::vector<std::int64_t>& offsets, std::vector<std::int64_t>& nbr) const;
  const PartitionedSmoothTimings& timings () const { return timings_; }

private:
  void initialPositions ();

  PartitionedKnnIndex& index_;
  SpatialRows moved_;                 ///< the points held here (moved to their partitions' ranks), their ghosts
  std::vector<std::uint8_t> share_valid_; ///< per point of this rank's share: finite (smoothed; result() writes it)
  bool built_ = false;
  HostVector<std::int64_t> global_;   ///< each node's global index (the points held here, then the ghosts)
  std::vector<std::int64_t> offsets_; ///< moved_.n + 1
  std::vector<std::int32_t> nbr_;     ///< node numbers (point i here: i; ghost j: moved_.n + j), in the passes' order
  HostVector<SmoothPoint> P_[2];      ///< positions minus the centre: own points then ghosts
  int cur_ = 0;
  float centre_[3] = {0.f, 0.f, 0.f};
  std::uint64_t edges_ = 0;
  double mean_edge_ = 0.0;
  PartitionedSmoothTimings timings_;
};

} // namespace multigpu
} // namespace pcl
