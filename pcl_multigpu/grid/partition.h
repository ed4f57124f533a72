/** \file partition.h
 *  \brief SpatialPartition: a point set cut into contiguous Morton ranges of a coarse grid's cells,
 *  balanced by point count, and each partition's halo (the points of the other partitions in the 26 cells
 *  around its own). It knows no algorithm: an algorithm that searches partition by partition (the
 *  partitioned kNN of knn/partitioned_knn.h) asks it who owns a point, where a point's halo copies go,
 *  and how far from a query a partition's points are certainly complete.
 *
 *  The partition grid is made on the global box of the valid points (every rank's, through a
 *  Communicator), with cells of about `points_per_cell` points: the volume rule of makeGridParams(), then
 *  the cell edge rescaled by refineFactor() from the number of occupied cells (counted by a HyperLogLog
 *  sketch, mergeable across ranks), as the kNN grid does when the points lie on a surface. The cuts are
 *  found on a histogram of the keys refined where a cut falls, so that only counts cross the ranks.
 *
 *  Why the halo is one layer of cells: a query in an owned cell c has every point of the 3x3x3 cells
 *  around c in its partition's local set (own + halo), and every point outside that block is at least the
 *  distance from the query to the block's boundary away (more than one cell edge: complete()). With
 *  cells of about k points, a query's k-th neighbour lies about 0.6 cell edges away in a volume or on a
 *  surface, so nearly every query is complete in its own partition; inside a partition the blocks of
 *  larger radius are its own (complete()), so only queries near a cut or in sparse regions are sent on. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

#include "pcl_multigpu/grid/grid.h"
#include "pcl_multigpu/runtime/comm.h"

namespace pcl {
namespace multigpu {

/** \brief Largest number of partitions a point's halo can go to: the owners of the 26 cells around it. */
constexpr int kMaxHaloParts = 26;
/** \brief Largest block radius (in cells) that SpatialPartition::complete() tries. */
constexpr int kMaxCoveredReach = 4;

/** \brief A spatial partition of the valid points of one or more ranks (identical on every rank). */
class SpatialPartition
{
public:
  /** \brief Collective over comm: partition the valid points that every rank gives (n points at
   *  stride_bytes from xyz, host memory) into `parts` (>= 1) contiguous Morton ranges of the partition
   *  grid, balanced by point count (a part may be empty where the points are fewer than the parts, or a
   *  cell holds more than a part's share). points_per_cell: the partition grid's target occupancy. */
  static SpatialPartition make (const float* xyz, std::size_t n, std::size_t stride_bytes, int parts, double points_per_cell,
                                Communicator& comm);

  /** \brief Number of partitions. */
  int parts () const { return static_cast<int> (first_key_.size ()) - 1; }
  /** \brief The partition grid (the same on every rank). */
  const GridParams& grid () const { return grid_; }
  /** \brief Valid points over all ranks. */
  std::uint64_t validPoints () const { return n_valid_; }
  /** \brief Valid points of each partition (over all ranks). */
  const std::vector<std::uint64_t>& partSizes () const { return part_sizes_; }
  /** \brief Occupied cells of the partition grid, as the sketch estimated them. */
  double occupiedCellsEstimate () const { return occupied_; }

  /** \brief The partition that owns a cell key. */
  int ownerOfKey (std::uint64_t key) const;
  /** \brief The partition that owns the cell of a finite point (a point outside the box: the cell it is
   *  clamped to). */
  int ownerOfPoint (float x, float y, float z) const;
  /** \brief The partitions other than the owner whose cells touch a finite point's cell (its halo
   *  copies go there), written to out (kMaxHaloParts entries), ascending; returns how many. */
  int haloParts (float x, float y, float z, int* out) const;
  /** \brief True when every valid point missing from the local set (own + halo) of ownerOfPoint(q) is
   *  provably farther than sqrt(bound2) from q (finite): the grid outside the block of cells around q's cell
   *  of radius r is farther (less the rounding margin), for r = 1 (the halo covers that block), or r up to
   *  kMaxCoveredReach where the owner owns every cell of the block of radius r - 1 (then the halo covers
   *  the block of radius r). A Morton key grows with each coordinate, so a block is all one partition's
   *  when its two corners are. */
  bool complete (const float q[3], float bound2) const;

private:
  GridView view () const;

  GridParams grid_;
  std::vector<std::uint64_t> first_key_; ///< parts + 1: partition p owns the keys [first_key_[p], first_key_[p + 1])
  std::vector<std::uint64_t> part_sizes_;
  std::uint64_t n_valid_ = 0;
  double occupied_ = 0.0;
};

/** \brief Collective over comm: the grid that one KnnIndex over every rank's points (n points at stride_bytes
 *  from xyz on each, host memory) would build with this target occupancy (defaultPointsPerCell(k hint)
 *  for the index's backend): the tight box of the valid points, makeGridParams, then at most twice the
 *  surface rule (refineFactor) from the exact count of occupied cells (each rank's distinct cell keys sent
 *  to a rank by hash, there counted once). Its cells and their Morton keys, with the global index to break
 *  ties, give the index's sorted order of the points (PartitionedSmoother's rows follow it). */
GridParams globalGridParams (const float* xyz, std::size_t n, std::size_t stride_bytes, double points_per_cell, Communicator& comm);

} // namespace multigpu
} // namespace pcl
