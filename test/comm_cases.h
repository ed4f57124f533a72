// The Communicator's cases, written once for every implementation: test_runtime runs them on the self and
// thread communicators, test_mpi on the MPI communicator across processes. Each is called on every rank
// of the communicator; the expected values follow from rank() and size() alone. Only EXPECT (never
// ASSERT): a rank that left a case early would leave the others waiting in the next collective.
#pragma once

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "pcl_multigpu/runtime/comm.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/ghost_exchange.h"

namespace comm_cases {

using pcl::multigpu::Communicator;

/** Rank r's value i for the reductions of doubles: distinct, signs mixed, infinities in places. */
inline double
realValue (int r, std::size_t i)
{
  if (i % 97 == 5) return r == 1 ? -std::numeric_limits<double>::infinity () : 1.0;
  if (i % 89 == 7) return r == 0 ? std::numeric_limits<double>::infinity () : -1.0;
  return std::sin (0.37 * static_cast<double> (i) + 1.3 * r) * 1e3 + 1e-9 * r;
}

/** allreduceSum (64-bit, beyond 2^32), allreduceMin, allreduceMax, on n = 0, 1, 1000 and 300000. */
inline void
allreduce (Communicator& c)
{
  const int R = c.size (), me = c.rank ();
  for (std::size_t n : {std::size_t (0), std::size_t (1), std::size_t (1000), std::size_t (300000)}) {
    std::vector<std::uint64_t> sum (n);
    for (std::size_t i = 0; i < n; ++i) sum[i] = (std::uint64_t (me + 1) << 40) + i * std::uint64_t (me + 1);
    c.allreduceSum (sum.data (), n);
    const std::uint64_t ranks = std::uint64_t (R) * std::uint64_t (R + 1) / 2; // 1 + 2 + ... + R
    std::size_t wrong = 0;
    for (std::size_t i = 0; i < n; ++i) wrong += sum[i] != (ranks << 40) + i * ranks;
    EXPECT_EQ (wrong, 0u) << "allreduceSum n " << n << " on rank " << me;

    std::vector<double> lo (n), hi (n);
    for (std::size_t i = 0; i < n; ++i) lo[i] = hi[i] = realValue (me, i);
    c.allreduceMin (lo.data (), n);
    c.allreduceMax (hi.data (), n);
    std::size_t wrongLo = 0, wrongHi = 0;
    for (std::size_t i = 0; i < n; ++i) {
      double a = realValue (0, i), b = a;
      for (int r = 1; r < R; ++r) {
        a = std::min (a, realValue (r, i));
        b = std::max (b, realValue (r, i));
      }
      wrongLo += lo[i] != a;
      wrongHi += hi[i] != b;
    }
    EXPECT_EQ (wrongLo, 0u) << "allreduceMin n " << n << " on rank " << me;
    EXPECT_EQ (wrongHi, 0u) << "allreduceMax n " << n << " on rank " << me;
  }
}

inline char
byteOf (int from, int to, std::size_t i)
{
  return static_cast<char> ((from * 31 + to * 7 + i * 13 + i / 251) & 0xff);
}

/** allgather of 0, 1, 13 and 200001 bytes a rank. */
inline void
allgather (Communicator& c)
{
  const int R = c.size (), me = c.rank ();
  for (std::size_t bytes : {std::size_t (0), std::size_t (1), std::size_t (13), std::size_t (200001)}) {
    std::vector<char> mine (bytes), all (bytes * R + 1, 'x'); // one more: nothing is written past R * bytes
    for (std::size_t i = 0; i < bytes; ++i) mine[i] = byteOf (me, -1, i);
    c.allgather (mine.data (), bytes, all.data ());
    std::size_t wrong = 0;
    for (int r = 0; r < R; ++r)
      for (std::size_t i = 0; i < bytes; ++i) wrong += all[r * bytes + i] != byteOf (r, -1, i);
    EXPECT_EQ (wrong, 0u) << "allgather of " << bytes << " bytes on rank " << me;
    EXPECT_EQ (all.back (), 'x');
  }
}

enum class Sizes { Empty, Uneven, Large };

/** Bytes from rank `from` to rank `to`: none; uneven (some empty, the diagonal too); or uneven plus one
 *  message of more than 1 MB from each rank (to the next rank, to itself when alone). */
inline std::size_t
messageBytes (Sizes kind, int from, int to, int R)
{
  if (kind == Sizes::Empty) return 0;
  const std::size_t uneven = static_cast<std::size_t> ((from * 3 + to * 5) % 7) * 11;
  if (kind == Sizes::Large && to == (from + 1) % R) return (std::size_t (3) << 19) + 17 * from; // 1.5 MB
  return uneven;
}

/** alltoallv: empty, uneven and large messages; the received vectors replace what recv held; send and recv
 *  may be the same vector. */
inline void
alltoallv (Communicator& c)
{
  const int R = c.size (), me = c.rank ();
  for (Sizes kind : {Sizes::Empty, Sizes::Uneven, Sizes::Large}) {
    for (bool aliased : {false, true}) {
      std::vector<std::vector<char>> send (R);
      for (int to = 0; to < R; ++to) {
        send[to].resize (messageBytes (kind, me, to, R));
        for (std::size_t i = 0; i < send[to].size (); ++i) send[to][i] = byteOf (me, to, i);
      }
      std::vector<std::vector<char>> recv (R + 2, std::vector<char> (5, 'x')); // stale content
      if (aliased) {
        c.alltoallv (send, send);
        recv.swap (send);
      } else {
        c.alltoallv (send, recv);
      }
      EXPECT_EQ (recv.size (), static_cast<std::size_t> (R));
      if (recv.size () != static_cast<std::size_t> (R)) continue;
      std::size_t wrongSize = 0, wrong = 0;
      for (int from = 0; from < R; ++from) {
        const std::vector<char>& m = recv[from];
        if (m.size () != messageBytes (kind, from, me, R)) {
          ++wrongSize;
          continue;
        }
        for (std::size_t i = 0; i < m.size (); ++i) wrong += m[i] != byteOf (from, me, i);
      }
      EXPECT_EQ (wrongSize, 0u) << "alltoallv kind " << int (kind) << " aliased " << aliased << " on rank " << me;
      EXPECT_EQ (wrong, 0u) << "alltoallv kind " << int (kind) << " aliased " << aliased << " on rank " << me;
    }
  }
}

/** A send of the wrong length on one rank is an InvalidArgument on every rank (none is left waiting); the
 *  communicator still works afterwards. */
inline void
alltoallvMisuse (Communicator& c)
{
  const int R = c.size (), me = c.rank ();
  std::vector<std::vector<char>> send (me == R - 1 ? R + 1 : R), recv;
  EXPECT_THROW (c.alltoallv (send, recv), pcl::multigpu::InvalidArgument) << "on rank " << me;
  send.resize (R);
  EXPECT_NO_THROW (c.alltoallv (send, recv)) << "on rank " << me;
  EXPECT_EQ (recv.size (), static_cast<std::size_t> (R));
}

/** exclusiveScan and anyRank, and barrier as a plain call. */
inline void
scanAndAny (Communicator& c)
{
  const int R = c.size (), me = c.rank ();
  std::uint64_t total = 0, before = 0;
  for (int r = 0; r < me; ++r) before += std::uint64_t (r) * r + (std::uint64_t (1) << 33);
  EXPECT_EQ (c.exclusiveScan (std::uint64_t (me) * me + (std::uint64_t (1) << 33), &total), before);
  std::uint64_t expected = 0;
  for (int r = 0; r < R; ++r) expected += std::uint64_t (r) * r + (std::uint64_t (1) << 33);
  EXPECT_EQ (total, expected);
  EXPECT_EQ (c.exclusiveScan (5), 5u * me);

  EXPECT_FALSE (c.anyRank (false));
  EXPECT_TRUE (c.anyRank (true));
  EXPECT_TRUE (c.anyRank (me == R - 1));
  EXPECT_TRUE (c.anyRank (me == 0));
  c.barrier ();
}

/** GhostExchange: rank r owns 3 r + 2 points (row i of global point g: {g, 7 g + 1}); it asks for every
 *  third global index, its own, -1 and repeats among them, and gets each other rank's rows in ascending
 *  order of the ghosts; an index beyond every rank's points throws on every rank. */
inline void
ghostExchange (Communicator& c)
{
  const int me = c.rank (), R = c.size ();
  const std::size_t n = static_cast<std::size_t> (3 * me + 2);
  std::uint64_t total = 0, first = 0;
  for (int r = 0; r < R; ++r) {
    if (r == me) first = total;
    total += static_cast<std::uint64_t> (3 * r + 2);
  }
  std::vector<std::int64_t> ids = {-1};
  for (std::uint64_t g = static_cast<std::uint64_t> (me) % 3; g < total; g += 3) ids.push_back (static_cast<std::int64_t> (g));
  ids.insert (ids.end (), ids.begin (), ids.end ()); // repeats
  pcl::multigpu::GhostExchange gx (c, n, ids.data (), ids.size ());
  EXPECT_EQ (gx.localOffset (), first);
  EXPECT_EQ (gx.globalSize (), total);
  std::vector<std::int64_t> want;
  for (std::uint64_t g = static_cast<std::uint64_t> (me) % 3; g < total; g += 3)
    if (g < first || g >= first + n) want.push_back (static_cast<std::int64_t> (g));
  EXPECT_EQ (gx.ghosts (), want);
  for (std::size_t j = 0; j < want.size (); ++j) EXPECT_EQ (gx.node (want[j]), static_cast<std::int64_t> (n + j));
  EXPECT_EQ (gx.node (static_cast<std::int64_t> (first)), n > 0 ? 0 : -1);
  EXPECT_EQ (gx.node (-1), -1);
  for (std::uint64_t g = 0; g < total; ++g) {
    const int owner = gx.ownerOf (g);
    std::uint64_t lo = 0;
    for (int r = 0; r < owner; ++r) lo += static_cast<std::uint64_t> (3 * r + 2);
    EXPECT_TRUE (g >= lo && g < lo + static_cast<std::uint64_t> (3 * owner + 2)) << g << " said to be rank " << owner << "'s";
  }
  std::vector<std::int64_t> rows (2 * n), got (2 * want.size (), -7);
  for (std::size_t i = 0; i < n; ++i) {
    rows[2 * i] = static_cast<std::int64_t> (first + i);
    rows[2 * i + 1] = 7 * static_cast<std::int64_t> (first + i) + 1;
  }
  for (int twice = 0; twice < 2; ++twice) { // the pattern is kept: a second exchange moves the rows again
    gx.exchange (rows.data (), 2 * sizeof (std::int64_t), got.data ());
    for (std::size_t j = 0; j < want.size (); ++j) {
      EXPECT_EQ (got[2 * j], want[j]);
      EXPECT_EQ (got[2 * j + 1], 7 * want[j] + 1);
    }
  }
  const std::int64_t beyond[2] = {0, me == R - 1 ? static_cast<std::int64_t> (total) : -1};
  EXPECT_THROW (pcl::multigpu::GhostExchange (c, n, beyond, 2), pcl::multigpu::InvalidArgument);
}

/** Every case above, in one order on every rank. */
inline void
everything (Communicator& c)
{
  EXPECT_GE (c.rank (), 0);
  EXPECT_LT (c.rank (), c.size ());
  allreduce (c);
  allgather (c);
  alltoallv (c);
  alltoallvMisuse (c);
  scanAndAny (c);
  ghostExchange (c);
}

} // namespace comm_cases
