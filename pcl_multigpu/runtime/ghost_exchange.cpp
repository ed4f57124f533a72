#include "pcl_multigpu/runtime/ghost_exchange.h"

#include <algorithm>
#include <cstring>
#include <stdexcept>
#include <string>

#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {

GhostExchange::GhostExchange (Communicator& comm, std::size_t n_local, const std::int64_t* ids, std::size_t n_ids)
  : comm_ (comm), rank_ (comm.rank ()), n_local_ (n_local)
{
  const int R = comm.size ();
  std::vector<std::uint64_t> sizes (static_cast<std::size_t> (R));
  const std::uint64_t mine = n_local;
  comm.allgather (&mine, sizeof mine, sizes.data ());
  offsets_.assign (static_cast<std::size_t> (R) + 1, 0);
  for (int r = 0; r < R; ++r) offsets_[static_cast<std::size_t> (r) + 1] = offsets_[static_cast<std::size_t> (r)] + sizes[static_cast<std::size_t> (r)];
  const std::int64_t lo = static_cast<std::int64_t> (localOffset ()), hi = lo + static_cast<std::int64_t> (n_local);
  const std::int64_t total = static_cast<std::int64_t> (globalSize ());
  bool bad = false;
  for (std::size_t i = 0; i < n_ids; ++i) {
    const std::int64_t g = ids[i];
    if (g < -1 || g >= total) bad = true;
    else if (g >= 0 && (g < lo || g >= hi)) ghosts_.push_back (g);
  }
  if (comm.anyRank (bad)) throw InvalidArgument ("pcl_multigpu: GhostExchange: an index beyond the points of all ranks on some rank");
  std::sort (ghosts_.begin (), ghosts_.end ());
  ghosts_.erase (std::unique (ghosts_.begin (), ghosts_.end ()), ghosts_.end ());

  // Ascending ghosts are grouped by owner: each group's local indices go to its owner once.
  ghost_begin_.assign (static_cast<std::size_t> (R) + 1, 0);
  std::vector<std::vector<char>> send (static_cast<std::size_t> (R)), recv;
  for (int r = 0, j = 0; r < R; ++r) {
    ghost_begin_[static_cast<std::size_t> (r)] = static_cast<std::size_t> (j);
    std::vector<char>& s = send[static_cast<std::size_t> (r)];
    const std::int64_t end = static_cast<std::int64_t> (offsets_[static_cast<std::size_t> (r) + 1]);
    const std::int64_t base = static_cast<std::int64_t> (offsets_[static_cast<std::size_t> (r)]);
    for (; static_cast<std::size_t> (j) < ghosts_.size () && ghosts_[static_cast<std::size_t> (j)] < end; ++j) {
      const std::uint32_t local = static_cast<std::uint32_t> (ghosts_[static_cast<std::size_t> (j)] - base);
      const std::size_t at = s.size ();
      s.resize (at + sizeof local);
      std::memcpy (s.data () + at, &local, sizeof local);
    }
  }
  ghost_begin_[static_cast<std::size_t> (R)] = ghosts_.size ();
  comm.alltoallv (send, recv);
  requested_.resize (static_cast<std::size_t> (R));
  for (int r = 0; r < R; ++r) {
    const std::vector<char>& m = recv[static_cast<std::size_t> (r)];
    std::vector<std::uint32_t>& q = requested_[static_cast<std::size_t> (r)];
    q.resize (m.size () / sizeof (std::uint32_t));
    if (!q.empty ()) std::memcpy (q.data (), m.data (), m.size ());
  }
}

int
GhostExchange::ownerOf (std::uint64_t g) const
{
  return static_cast<int> (std::upper_bound (offsets_.begin (), offsets_.end (), g) - offsets_.begin ()) - 1;
}

std::int64_t
GhostExchange::node (std::int64_t g) const
{
  if (g < 0) return -1;
  const std::int64_t lo = static_cast<std::int64_t> (localOffset ());
  if (g >= lo && g < lo + static_cast<std::int64_t> (n_local_)) return g - lo;
  const auto it = std::lower_bound (ghosts_.begin (), ghosts_.end (), g);
  if (it == ghosts_.end () || *it != g) return -1;
  return static_cast<std::int64_t> (n_local_) + (it - ghosts_.begin ());
}

void
GhostExchange::exchange (const void* local_rows, std::size_t row_bytes, void* ghost_rows)
{
  const int R = comm_.size ();
  std::vector<std::vector<char>> send (static_cast<std::size_t> (R)), recv;
  const char* in = static_cast<const char*> (local_rows);
  bytes_sent_ = 0;
  for (int r = 0; r < R; ++r) {
    const std::vector<std::uint32_t>& q = requested_[static_cast<std::size_t> (r)];
    std::vector<char>& s = send[static_cast<std::size_t> (r)];
    s.resize (q.size () * row_bytes);
    for (std::size_t j = 0; j < q.size (); ++j) std::memcpy (s.data () + j * row_bytes, in + static_cast<std::size_t> (q[j]) * row_bytes, row_bytes);
    if (r != rank_) bytes_sent_ += s.size ();
  }
  comm_.alltoallv (send, recv);
  char* out = static_cast<char*> (ghost_rows);
  for (int r = 0; r < R; ++r) {
    const std::size_t b = ghost_begin_[static_cast<std::size_t> (r)], e = ghost_begin_[static_cast<std::size_t> (r) + 1];
    const std::vector<char>& m = recv[static_cast<std::size_t> (r)];
    if (m.size () != (e - b) * row_bytes)
      throw std::runtime_error ("pcl_multigpu: GhostExchange: rank " + std::to_string (r) + " sent " + std::to_string (m.size ()) + " bytes for " +
                   std::to_string (e - b) + " rows of " + std::to_string (row_bytes));
    if (!m.empty ()) std::memcpy (out + b * row_bytes, m.data (), m.size ());
  }
}

} // namespace multigpu
} // namespace pcl
