/** \file host_search.h
 *  \brief Internal to the segmentation: the host searches its steps share. A 4-ary indexed heap of points
 *  (PointHeapT), the graph the host searches run on (HostGraph: renumbered in breadth-first order when
 *  large), and the single-source and multi-source Dijkstra searches over it, each giving the values of
 *  geodesicDistances() bit for bit, so that a step's fields may come from the devices or the host alike. */
#pragma once

#include <omp.h>

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <vector>

#include "pcl_multigpu/geodesic/geodesic_distance.h"

namespace pcl {
namespace multigpu {
namespace segmentation {

constexpr double kInf = std::numeric_limits<double>::infinity ();

/** \brief Whether the calling thread's next single-source field goes to the search's devices: with a
 *  search, on the even threads only; the odd ones run host searches meanwhile. The device's lanes are
 *  latency-bound and slow each other down, so half of them and the host together finish sooner (156k
 *  points, 16 threads, an H200: the salient rows, when they were single-source fields, 177 ms with half
 *  of the threads on the device, 257 ms with all of them; they are now one distancesBetween call).
 *  Either way the same distances, bit for bit. */
inline bool
onDevice (const GeodesicSearch* search)
{
  return search && omp_get_thread_num () % 2 == 0;
}

/** \brief A min-heap of points keyed by their entries of a distance array: 4-ary and indexed, so that a
 *  lowered distance moves its point up in place (no stale entries: about twice as fast as a binary heap
 *  of (distance, point) pairs at 150k-2M points). With kTies, equal keys are ordered by tie[point] (the
 *  original numbering of a renumbered graph: the pair heap's order), or by the point itself where tie is
 *  null (a pair heap's order on the graph's own numbering); without, arbitrarily (and the
 *  comparisons stay plain ones: the distances-only searches). The positions are kept between searches
 *  (-1: not in it). */
template <bool kTies>
class PointHeapT
{
public:
  /** \brief Keys from `key` (n entries) for the next search. */
  void
  reset (const double* key, std::size_t n, const std::int32_t* tie = nullptr)
  {
    key_ = key;
    tie_ = tie;
    if (pos_.size () < n) pos_.resize (n, -1);
  }
  bool empty () const { return heap_.empty (); }
  /** \brief The point of smallest key (not empty). */
  std::int32_t top () const { return heap_.front (); }
  /** \brief Insert v, or move it up after its key was lowered. */
  void
  update (std::int32_t v)
  {
    const std::int32_t at = pos_[static_cast<std::size_t> (v)];
    if (at >= 0) {
      up (static_cast<std::size_t> (at));
    } else {
      heap_.push_back (v);
      up (heap_.size () - 1);
    }
  }
  /** \brief Remove and return the point of smallest key. */
  std::int32_t
  pop ()
  {
    const std::int32_t top = heap_.front ();
    pos_[static_cast<std::size_t> (top)] = -1;
    const std::int32_t last = heap_.back ();
    heap_.pop_back ();
    if (!heap_.empty ()) {
      heap_.front () = last;
      down (0);
    }
    return top;
  }
  /** \brief Empty it (a search stopped early). */
  void
  clear ()
  {
    for (std::int32_t v : heap_) pos_[static_cast<std::size_t> (v)] = -1;
    heap_.clear ();
  }

private:
  /** \brief Whether a (key ka) comes before b (key kb). */
  bool
  before (std::int32_t a, double ka, std::int32_t b, double kb) const
  {
    if (!kTies) return ka < kb;
    return ka < kb || (ka == kb && (tie_ ? tie_[static_cast<std::size_t> (a)] < tie_[static_cast<std::size_t> (b)] : a < b));
  }
  void
  place (std::size_t i, std::int32_t v)
  {
    heap_[i] = v;
    pos_[static_cast<std::size_t> (v)] = static_cast<std::int32_t> (i);
  }
  void
  up (std::size_t i)
  {
    const std::int32_t v = heap_[i];
    const double k = key_[static_cast<std::size_t> (v)];
    while (i > 0) {
      const std::size_t parent = (i - 1) / 4;
      const std::int32_t p = heap_[parent];
      if (!before (v, k, p, key_[static_cast<std::size_t> (p)])) break;
      place (i, p);
      i = parent;
    }
    place (i, v);
  }
  void
  down (std::size_t i)
  {
    const std::int32_t v = heap_[i];
    const double k = key_[static_cast<std::size_t> (v)];
    const std::size_t n = heap_.size ();
    for (;;) {
      const std::size_t first = 4 * i + 1;
      if (first >= n) break;
      std::size_t best = first;
      std::int32_t bv = heap_[first];
      double bk = key_[static_cast<std::size_t> (bv)];
      for (std::size_t c = first + 1; c < std::min (first + 4, n); ++c) {
        const std::int32_t cv = heap_[c];
        const double ck = key_[static_cast<std::size_t> (cv)];
        if (before (cv, ck, bv, bk)) {
          bk = ck;
          bv = cv;
          best = c;
        }
      }
      if (!before (bv, bk, v, k)) break;
      place (i, bv);
      i = best;
    }
    place (i, v);
  }

  const double* key_ = nullptr;
  const std::int32_t* tie_ = nullptr;
  std::vector<std::int32_t> heap_;
  std::vector<std::int32_t> pos_;
};
using PointHeap = PointHeapT<false>;

/** \brief Graphs of fewer points keep their own numbering on the host: they fit in the caches, and the
 *  renumbering and the fields' reordering cost more than they save (the figure, 2 cores: 43k points, the
 *  function step 171 -> 213 ms renumbered; 156k even; 1.6M a field 2x faster). */
constexpr std::size_t kRenumberMinPoints = 300000;

/** \brief The graph the host searches run on: g's points renumbered in breadthFirstOrder(), each edge's
 *  neighbour and length side by side. Neighbours in the graph are then near in memory (g's own order is
 *  the cloud's: on the figure at 1.6M points an edge joins points 116k apart on average, 1.4k here; a
 *  host field 470 ms -> 245 ms, a multi-source one 860 ms -> 460 ms, on 2 cores). Only the memory order
 *  changes: every distance is the same fold of the same lengths, and where an order decides (the
 *  farthest point, a field's ties) the original numbers do (to_old). Built once per graph the
 *  segmentation works on (about two fields' time: 480 ms there, most of it the first touch of its
 *  pages), shared by all of its fields (over a hundred on the first level). */
struct HostGraph
{
  struct Edge
  {
    std::int32_t v;
    float length;
  };
  std::size_t n = 0;
  bool renumbered = false;          ///< false: g's own numbering (small graphs, kRenumberMinPoints)
  std::vector<std::int32_t> to_new; ///< g's point i is point to_new[i] here
  std::vector<std::int32_t> to_old; ///< point j here is g's to_old[j]
  std::vector<std::int64_t> offsets;
  std::vector<Edge> edges;

  /** \brief g's rows. `order`: breadthFirstOrder (g) when the caller has it (else computed here, where
   *  renumbered). */
  explicit HostGraph (const GeodesicGraph& g, const std::vector<std::int32_t>* order = nullptr);
};

/** \brief The host single-source Dijkstra the segmentation's steps share, distances only, on the renumbered graph
 *  (h's numbers throughout): from `source`, over dist (n entries, lowered in place: a point is relaxed
 *  only to a distance below its entry, and +inf entries are reached as usual). `settled (u)` is called for
 *  every point as it is settled and stops the search by returning false. The distances are the left folds
 *  d(u) + (double) length that geodesicDistances() computes: any label-setting order, and any numbering,
 *  gives the same minimum over paths of those folds, bit for bit, since rounding is monotone. */
template <typename Settled>
void
dijkstra (const HostGraph& h, std::int32_t source, double* dist, PointHeap& heap, Settled settled)
{
  heap.reset (dist, h.n);
  dist[static_cast<std::size_t> (source)] = 0.0;
  heap.update (source);
  const HostGraph::Edge* edges = h.edges.data ();
  while (!heap.empty ()) {
    const std::int32_t u = heap.pop ();
    const std::size_t uu = static_cast<std::size_t> (u);
    if (!settled (u)) break;
    // No settled flags: a settled point's distance is at most d + length.
    const double d = dist[uu];
    for (std::int64_t e = h.offsets[uu]; e < h.offsets[uu + 1]; ++e) {
      const HostGraph::Edge& edge = edges[e];
      const std::size_t v = static_cast<std::size_t> (edge.v);
      const double nd = d + static_cast<double> (edge.length);
      if (!(nd < dist[v])) continue;
      dist[v] = nd;
      heap.update (edge.v);
    }
  }
  heap.clear ();
}

/** \brief The distances from `source` (g's number) to every point (+inf where unreachable), as
 *  geodesicDistances() gives them: on the search's devices (onDevice()), in g's order, else by the host
 *  Dijkstra above, in h's order. Returns whether out is in h's order and that differs from g's.
 *  The work arrays are the call's own (none stay with the threads: 50 MB a thread at 2M points). */
bool distancesFrom (const HostGraph& h, const GeodesicSearch* search, std::int32_t source, std::vector<double>& out);

/** \brief distancesFrom() into out in g's order, converted to T. */
template <typename T>
void
distancesFromInOrder (const HostGraph& h, const GeodesicSearch* search, std::int32_t source, std::vector<T>& out)
{
  std::vector<double> d;
  const bool renumbered = distancesFrom (h, search, source, d);
  out.resize (h.n);
  if (renumbered)
    for (std::size_t i = 0; i < h.n; ++i) out[i] = static_cast<T> (d[static_cast<std::size_t> (h.to_new[i])]);
  else
    for (std::size_t i = 0; i < h.n; ++i) out[i] = static_cast<T> (d[i]);
}

/** \brief geodesicDistancesTo() by the host Dijkstra above: the distances from `source` to `targets`
 *  (g's numbers; +inf where unreachable) into out, the search stopped once every target is settled. */
void distancesTo (const HostGraph& h, std::int32_t source, const std::int32_t* targets, std::size_t count, double* out);

/** \brief dmin[j] = min(dmin[j], d(source, j)) for every point (h's numbers), touching only the points it
 *  lowers: the search relaxes no point past its dmin. Exact: the shortest path to a point i with
 *  d(source, i) < dmin[i] has d(source, v) < dmin[v] at every point v on it (were d(s, v) <= d(source, v)
 *  for an earlier source s, going on from v along the path would give d(s, i) <= d(source, i), rounding
 *  being monotone), so every such i gets its distance bit for bit, and the others keep theirs. */
void lowerToDistances (const HostGraph& h, std::int32_t source, std::vector<double>& dmin, PointHeap& heap);

/** \brief geodesicDistances() (whole fields: distance, source, predecessor) by a host Dijkstra on the
 *  renumbered graph, into out in g's order. The same values bit for bit: the distances as above, and the
 *  ties decided as there in g's numbers (a point's nearest source, then predecessor, the smallest; the
 *  points settled in the order of (distance, g's number), the pair heap's). */
void hostField (const HostGraph& h, const std::int32_t* sources, std::size_t n_sources, GeodesicField& out);

/** \brief A field over g: on the search's devices when there is one, else the host Dijkstra. */
void field (const HostGraph& h, const GeodesicSearch* search, const std::int32_t* sources, std::size_t n, GeodesicField& out);

} // namespace segmentation
} // namespace multigpu
} // namespace pcl
