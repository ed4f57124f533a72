/** \file spatial_rows.h
 *  \brief SpatialRows: the points of a PartitionedKnnIndex's ranks, with their kNN rows, moved to the rank
 *  whose partition owns them (issue 29), for the algorithms whose work after the search reads the
 *  neighbours' data again and again (the orientation's Borůvka rounds, the smoothing's passes).
 *
 *  A rank's share is in its input order, which need not follow space (a scan in random order): the
 *  neighbours of its points are then on every rank, and a step that reads them exchanges nearly the whole
 *  cloud. Moved to their partitions' ranks, the points' neighbours are mostly there too, and the ghosts
 *  are about the partitions' halos (the demo scan: from 990k to 7k ghosts a 1M points, bench/RESULTS.md).
 *
 *  Rank r holds the points [lo, lo + n) in new numbers, in ascending global index (the records of each
 *  source rank arrive in its order, the sources in rank order), or, where the caller gives each point a
 *  key, in ascending (key, global index): a grid's cell order, so that a step's reads of the neighbours
 *  stay near in memory. orig gives each one's global index, by which the algorithms still rank and order
 *  what one process would. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include "pcl_multigpu/knn/partitioned_knn.h"
#include "pcl_multigpu/runtime/comm_records.h"
#include "pcl_multigpu/runtime/ghost_exchange.h"
#include "pcl_multigpu/runtime/host_memory.h"

namespace pcl {
namespace multigpu {

struct SpatialRows
{
  std::size_t n = 0;                 ///< points held here
  std::int64_t lo = 0;               ///< the new number of the first
  std::size_t width = 0;             ///< floats of data a point
  HostVector<std::int64_t> orig;     ///< n: each point's global index, ascending
  HostVector<float> data;            ///< (n + ghosts) x width: the points' data, then the ghosts'
  HostVector<std::int32_t> nbr;      ///< n x K: node (i < n: point i here; n + j: ghost j) of each row entry, -1: none
  std::unique_ptr<GhostExchange> gx; ///< the ghosts, by new number
  std::vector<std::size_t> from;     ///< per source rank: how many of the points came from it (in its order)
  std::vector<int> dest;             ///< per point of this rank's share: the rank it went to
  std::vector<std::uint32_t> placed; ///< with keys: the place of each arrived point (sources in rank order); empty: its arrival
  /** \brief The local number of the i-th point to arrive (the sources in rank order, each in its order). */
  std::size_t placeOf (std::size_t i) const { return placed.empty () ? i : static_cast<std::size_t> (placed[i]); }
};

/** \brief Collective: move this rank's points (index.localSize() of them, `width` floats of data each,
 *  packed) with the first K entries of their rows (rows.k >= K) to the ranks of their partitions; a point
 *  with stay[x] set (invalid: no finite position) stays on its rank. keys (optional, one a point): the
 *  order the points are placed in there. The row entries become nodes, the ghosts' data is fetched once.
 *  `what` names the caller in the trace. */
SpatialRows moveToPartitionRanks (PartitionedKnnIndex& index, const float* data, std::size_t width, const std::uint8_t* stay,
                                  const PartitionedKnnResult& rows, int K, const char* what, const std::uint64_t* keys = nullptr);

/** \brief Collective: per-point values of the moved points (rows.n of them, in their order) back to the
 *  shares they came from, in the shares' order: out gets index.localSize() values. */
template <typename T>
void
backToShares (Communicator& comm, const SpatialRows& rows, const T* moved, std::vector<T>& out)
{
  const std::size_t R = static_cast<std::size_t> (comm.size ());
  std::vector<std::vector<T>> send (R);
  for (std::size_t r = 0, i = 0; r < R; ++r) {
    send[r].resize (rows.from[r]);
    for (std::size_t j = 0; j < rows.from[r]; ++j, ++i) send[r][j] = moved[rows.placeOf (i)];
  }
  const std::vector<std::vector<T>> back = allToAll (comm, send);
  send.clear ();
  out.resize (rows.dest.size ());
  std::vector<std::size_t> at (R, 0);
  for (std::size_t x = 0; x < rows.dest.size (); ++x) {
    const std::size_t d = static_cast<std::size_t> (rows.dest[x]);
    out[x] = back[d][at[d]++];
  }
}

} // namespace multigpu
} // namespace pcl
