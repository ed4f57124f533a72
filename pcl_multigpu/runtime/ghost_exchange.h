/** \file ghost_exchange.h
 *  \brief GhostExchange: rows of other ranks' points, asked for by global index, for the steps that need
 *  a neighbour's data after a partitioned search (the normals' neighbour coordinates, the orientation's
 *  neighbour normals and component labels).
 *
 *  The numbering is the partitioned index's: the ranks' points one share after another, rank r's point i
 *  is global index offset(r) + i. The ghosts are the distinct global indices asked for that other ranks
 *  own, in ascending order. The pattern (who asks whom for which rows) is exchanged once, at
 *  construction; every exchange() then moves only the rows, so a step repeated every round (a label
 *  refreshed) costs one all-to-all of its bytes. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

#include "pcl_multigpu/runtime/comm.h"

namespace pcl {
namespace multigpu {

class GhostExchange
{
public:
  /** \brief Collective: this rank owns n_local points; ids (any order, repeats and -1 allowed; -1 and this
   *  rank's own indices are not ghosts) are the global indices it will need. Throws InvalidArgument on
   *  every rank when an id on some rank is beyond the points of all ranks. */
  GhostExchange (Communicator& comm, std::size_t n_local, const std::int64_t* ids, std::size_t n_ids);

  /** \brief Global index of this rank's first point. */
  std::uint64_t localOffset () const { return offsets_[static_cast<std::size_t> (rank_)]; }
  std::size_t localSize () const { return n_local_; }
  /** \brief Points over all ranks. */
  std::uint64_t globalSize () const { return offsets_.back (); }
  /** \brief First global index of every rank, and the total last (size() + 1 entries). */
  const std::vector<std::uint64_t>& rankOffsets () const { return offsets_; }
  /** \brief The rank that owns global index g (< globalSize()). */
  int ownerOf (std::uint64_t g) const;

  /** \brief The ghosts, ascending. */
  const std::vector<std::int64_t>& ghosts () const { return ghosts_; }
  std::size_t ghostCount () const { return ghosts_.size (); }
  /** \brief A node number for global index g: local i as i, ghost j as localSize() + j, -1 for -1 (and for
   *  an index neither local nor asked for). */
  std::int64_t node (std::int64_t g) const;

  /** \brief Collective: every rank's rows of row_bytes bytes (local: localSize() rows, in local order) to
   *  the ranks that asked; ghost_rows gets ghostCount() rows, in ghosts() order. */
  void exchange (const void* local_rows, std::size_t row_bytes, void* ghost_rows);

  /** \brief Bytes this rank sent in its last exchange(). */
  std::uint64_t bytesSent () const { return bytes_sent_; }

private:
  Communicator& comm_;
  int rank_ = 0;
  std::size_t n_local_ = 0;
  std::vector<std::uint64_t> offsets_;
  std::vector<std::int64_t> ghosts_;                   ///< ascending, so grouped by owner
  std::vector<std::size_t> ghost_begin_;               ///< size() + 1: rank r's ghosts are [begin[r], begin[r + 1])
  std::vector<std::vector<std::uint32_t>> requested_;  ///< per rank: the local indices it asked for, in its order
  std::uint64_t bytes_sent_ = 0;
};

} // namespace multigpu
} // namespace pcl
