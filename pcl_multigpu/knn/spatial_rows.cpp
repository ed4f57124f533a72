// The points of a partitioned index moved, with their rows, to their partitions' ranks (spatial_rows.h).
#include "pcl_multigpu/knn/spatial_rows.h"

#include <omp.h>

#include <algorithm>
#include <cstring>
#include <string>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/trace.h"

namespace pcl {
namespace multigpu {

SpatialRows
moveToPartitionRanks (PartitionedKnnIndex& index, const float* data, std::size_t width, const std::uint8_t* stay, const PartitionedKnnResult& rows,
                      int kg, const char* what, const std::uint64_t* keys)
{
  Communicator& comm = *index.communicator ();
  const int R = comm.size (), me = comm.rank ();
  const std::size_t n_in = index.localSize (), K = static_cast<std::size_t> (kg);
  const int ppr = std::max (1, index.stats ().parts_per_rank);
  const SpatialPartition& partition = index.partition ();
  SpatialRows sg;
  sg.width = width;
  double tm[6];
  tm[0] = detail::nowMs ();
  sg.dest.resize (n_in);
#pragma omp parallel for schedule(static)
  for (std::int64_t xi = 0; xi < static_cast<std::int64_t> (n_in); ++xi) {
    const std::size_t x = static_cast<std::size_t> (xi);
    const float* p = data + width * x;
    sg.dest[x] = stay[x] ? me : partition.ownerOfPoint (p[0], p[1], p[2]) / ppr;
  }
  // Records: global index, data, the row's global indices, the key (when given).
  const std::size_t kb = keys ? sizeof (std::uint64_t) : 0;
  const std::size_t rec = sizeof (std::int64_t) + width * sizeof (float) + K * sizeof (std::int64_t) + kb;
  std::vector<std::size_t> count (static_cast<std::size_t> (R), 0);
  for (const int d : sg.dest) ++count[static_cast<std::size_t> (d)];
  std::vector<std::vector<char>> send (static_cast<std::size_t> (R)), recv;
  for (int r = 0; r < R; ++r) detail::growForWrite (send[static_cast<std::size_t> (r)], count[static_cast<std::size_t> (r)] * rec);
  {
    std::vector<std::size_t> at (static_cast<std::size_t> (R), 0);
    const std::int64_t lo_in = static_cast<std::int64_t> (index.localOffset ());
    for (std::size_t x = 0; x < n_in; ++x) {
      char* o = send[static_cast<std::size_t> (sg.dest[x])].data () + at[static_cast<std::size_t> (sg.dest[x])]++ * rec;
      const std::int64_t g = lo_in + static_cast<std::int64_t> (x);
      std::memcpy (o, &g, sizeof g);
      std::memcpy (o + sizeof g, data + width * x, width * sizeof (float));
      if (K) std::memcpy (o + sizeof g + width * sizeof (float), rows.row (x), K * sizeof (std::int64_t)); // rows.k >= kg: its first kg entries
      if (kb) std::memcpy (o + rec - kb, keys + x, kb);
    }
  }
  tm[1] = detail::nowMs ();
  comm.alltoallv (send, recv);
  send.clear ();
  tm[2] = detail::nowMs ();
  // Concatenated in source order, the records are in ascending global index (each source's are); with
  // keys they are then placed in ascending (key, global index).
  sg.from.resize (static_cast<std::size_t> (R));
  for (int r = 0; r < R; ++r) sg.from[static_cast<std::size_t> (r)] = recv[static_cast<std::size_t> (r)].size () / rec;
  for (const std::size_t c : sg.from) sg.n += c;
  const std::size_t n = sg.n;
  sg.lo = static_cast<std::int64_t> (comm.exclusiveScan (n));
  std::vector<const char*> arrived (n);
  for (std::size_t r = 0, i = 0; r < static_cast<std::size_t> (R); ++r)
    for (std::size_t j = 0; j < sg.from[r]; ++j, ++i) arrived[i] = recv[r].data () + j * rec;
  if (kb) {
    std::vector<std::uint64_t> key (n);
    std::vector<std::uint32_t> order (n);
    for (std::size_t i = 0; i < n; ++i) {
      std::memcpy (&key[i], arrived[i] + rec - kb, kb);
      order[i] = static_cast<std::uint32_t> (i);
    }
    std::sort (order.begin (), order.end (), [&] (std::uint32_t a, std::uint32_t b) {
      return key[a] != key[b] ? key[a] < key[b] : a < b; // arrival order is ascending global index
    });
    sg.placed.resize (n);
    for (std::size_t p = 0; p < n; ++p) sg.placed[order[p]] = static_cast<std::uint32_t> (p);
  }
  sg.orig.resize (n);
  HostVector<std::int64_t> grows (n * K);
  HostVector<float> pn (width * n);
#pragma omp parallel for schedule(static)
  for (std::int64_t ii = 0; ii < static_cast<std::int64_t> (n); ++ii) {
    const std::size_t i = static_cast<std::size_t> (ii), p = sg.placeOf (i);
    const char* o = arrived[i];
    std::memcpy (&sg.orig[p], o, sizeof (std::int64_t));
    std::memcpy (&pn[width * p], o + sizeof (std::int64_t), width * sizeof (float));
    if (K) std::memcpy (&grows[p * K], o + sizeof (std::int64_t) + width * sizeof (float), K * sizeof (std::int64_t));
  }
  arrived.clear ();
  // Each source learns the new index of its points; then ghosts are asked of the share that holds them.
  std::vector<std::vector<char>> ids (static_cast<std::size_t> (R)), back;
  for (std::size_t r = 0, i = 0; r < static_cast<std::size_t> (R); ++r) {
    ids[r].resize (sg.from[r] * sizeof (std::int64_t));
    for (std::size_t j = 0; j < sg.from[r]; ++j, ++i) {
      const std::int64_t v = sg.lo + static_cast<std::int64_t> (sg.placeOf (i));
      std::memcpy (ids[r].data () + j * sizeof v, &v, sizeof v);
    }
  }
  recv.clear ();
  comm.alltoallv (ids, back);
  ids.clear ();
  HostVector<std::int64_t> new_of (n_in); // this share's points: their new index
  {
    std::vector<std::size_t> at (static_cast<std::size_t> (R), 0);
    for (std::size_t x = 0; x < n_in; ++x) {
      const std::size_t d = static_cast<std::size_t> (sg.dest[x]);
      std::memcpy (&new_of[x], back[d].data () + at[d]++ * sizeof (std::int64_t), sizeof (std::int64_t));
    }
  }
  back.clear ();
  tm[3] = detail::nowMs ();
  // Row entries here: local by a hash table of orig (open addressing, at most half full); the rest are
  // ghosts, whose new index their share gives.
  std::size_t cap = 16;
  while (cap < 2 * n) cap <<= 1;
  HostVector<std::int64_t> slot_key (cap);
  HostVector<std::int32_t> slot_val (cap);
  const auto slotOf = [cap] (std::int64_t g) { return static_cast<std::size_t> ((static_cast<std::uint64_t> (g) * 0x9e3779b97f4a7c15ull) >> 20) & (cap - 1); };
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (cap); ++i) slot_key[static_cast<std::size_t> (i)] = -1;
  for (std::size_t i = 0; i < n; ++i) {
    std::size_t h = slotOf (sg.orig[i]);
    while (slot_key[h] >= 0) h = (h + 1) & (cap - 1);
    slot_key[h] = sg.orig[i];
    slot_val[h] = static_cast<std::int32_t> (i);
  }
  const auto localOf = [&] (std::int64_t g) -> std::int64_t {
    for (std::size_t h = slotOf (g);; h = (h + 1) & (cap - 1)) {
      if (slot_key[h] == g) return slot_val[h];
      if (slot_key[h] < 0) return -1;
    }
  };
  sg.nbr.resize (n * K);
  std::vector<std::vector<std::int64_t>> away (static_cast<std::size_t> (omp_get_max_threads ()));
#pragma omp parallel
  {
    std::vector<std::int64_t>& mine = away[static_cast<std::size_t> (omp_get_thread_num ())];
#pragma omp for schedule(static)
    for (std::int64_t ei = 0; ei < static_cast<std::int64_t> (n * K); ++ei) {
      const std::int64_t g = grows[static_cast<std::size_t> (ei)];
      const std::int64_t l = g >= 0 ? localOf (g) : -1;
      sg.nbr[static_cast<std::size_t> (ei)] = static_cast<std::int32_t> (l);
      if (g >= 0 && l < 0) {
        sg.nbr[static_cast<std::size_t> (ei)] = -2; // a ghost, numbered below
        mine.push_back (g);
      }
    }
  }
  tm[4] = detail::nowMs ();
  std::vector<std::int64_t> ghost_orig;
  for (const auto& a : away) ghost_orig.insert (ghost_orig.end (), a.begin (), a.end ());
  away.clear ();
  std::sort (ghost_orig.begin (), ghost_orig.end ());
  ghost_orig.erase (std::unique (ghost_orig.begin (), ghost_orig.end ()), ghost_orig.end ());
  const std::vector<std::uint64_t>& in_offsets = index.rankOffsets ();
  const std::int64_t lo_in = static_cast<std::int64_t> (index.localOffset ());
  const std::vector<std::int64_t> ghost_new = ask<std::int64_t> (
    comm, ghost_orig,
    [&in_offsets] (std::int64_t g) {
      return static_cast<int> (std::upper_bound (in_offsets.begin (), in_offsets.end (), static_cast<std::uint64_t> (g)) - in_offsets.begin ()) - 1;
    },
    [&new_of, lo_in] (std::int64_t g) { return new_of[static_cast<std::size_t> (g - lo_in)]; });
  sg.gx = std::make_unique<GhostExchange> (comm, n, ghost_new.data (), ghost_new.size ());
#pragma omp parallel for schedule(static)
  for (std::int64_t ei = 0; ei < static_cast<std::int64_t> (n * K); ++ei) {
    const std::size_t e = static_cast<std::size_t> (ei);
    if (sg.nbr[e] != -2) continue;
    const std::size_t j = static_cast<std::size_t> (std::lower_bound (ghost_orig.begin (), ghost_orig.end (), grows[e]) - ghost_orig.begin ());
    sg.nbr[e] = static_cast<std::int32_t> (sg.gx->node (ghost_new[j]));
  }
  const std::size_t G = sg.gx->ghostCount ();
  pn.resize (width * (n + G));
  sg.gx->exchange (pn.data (), width * sizeof (float), pn.data () + width * n);
  sg.data = std::move (pn);
  tm[5] = detail::nowMs ();
  detail::trace ("%s: moved: pack %.1f, exchange %.1f, unpack and new indices %.1f, rows %.1f, ghosts %.1f ms", what, tm[1] - tm[0],
                 tm[2] - tm[1], tm[3] - tm[2], tm[4] - tm[3], tm[5] - tm[4]);
  return sg;
}

} // namespace multigpu
} // namespace pcl
