/** \file comm_records.h
 *  \brief Typed records over a Communicator's byte all-to-all: allToAll (each rank's vectors of a
 *  trivially copyable type to every rank) and ask (queries to the ranks that own them, the answers back in
 *  the queries' order). Collective, as every Communicator call. */
#pragma once

#include <cstddef>
#include <cstring>
#include <type_traits>
#include <vector>

#include "pcl_multigpu/runtime/comm.h"

namespace pcl {
namespace multigpu {

/** \brief Typed all-to-all: send[r] to rank r; returns what each rank sent here. */
template <typename T>
std::vector<std::vector<T>>
allToAll (Communicator& comm, const std::vector<std::vector<T>>& send)
{
  static_assert (std::is_trivially_copyable<T>::value, "records are sent as bytes");
  std::vector<std::vector<char>> s (send.size ()), r;
  for (std::size_t i = 0; i < send.size (); ++i) {
    s[i].resize (send[i].size () * sizeof (T));
    if (!send[i].empty ()) std::memcpy (s[i].data (), send[i].data (), s[i].size ());
  }
  comm.alltoallv (s, r);
  s.clear ();
  std::vector<std::vector<T>> out (r.size ());
  for (std::size_t i = 0; i < r.size (); ++i) {
    out[i].resize (r[i].size () / sizeof (T));
    if (!out[i].empty ()) std::memcpy (out[i].data (), r[i].data (), r[i].size ());
  }
  return out;
}

/** \brief Collective: each query to the rank owner(q) names, its answer(q) there, the answers back in
 *  the queries' order. */
template <typename A, typename Q, typename Owner, typename Answer>
std::vector<A>
ask (Communicator& comm, const std::vector<Q>& queries, const Owner& owner, const Answer& answer)
{
  const std::size_t R = static_cast<std::size_t> (comm.size ());
  std::vector<std::vector<Q>> send (R);
  std::vector<std::vector<std::size_t>> where (R);
  for (std::size_t i = 0; i < queries.size (); ++i) {
    const std::size_t r = static_cast<std::size_t> (owner (queries[i]));
    send[r].push_back (queries[i]);
    where[r].push_back (i);
  }
  const std::vector<std::vector<Q>> got = allToAll (comm, send);
  std::vector<std::vector<A>> replies (R);
  for (std::size_t r = 0; r < R; ++r) {
    replies[r].resize (got[r].size ());
    for (std::size_t j = 0; j < got[r].size (); ++j) replies[r][j] = answer (got[r][j]);
  }
  const std::vector<std::vector<A>> back = allToAll (comm, replies);
  std::vector<A> out (queries.size ());
  for (std::size_t r = 0; r < R; ++r)
    for (std::size_t j = 0; j < back[r].size (); ++j) out[where[r][j]] = back[r][j];
  return out;
}

} // namespace multigpu
} // namespace pcl
