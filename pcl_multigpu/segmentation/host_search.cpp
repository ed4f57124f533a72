#include "pcl_multigpu/segmentation/host_search.h"

#include <string>

#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/host_parallel.h"

namespace pcl {
namespace multigpu {
namespace segmentation {

HostGraph::HostGraph (const GeodesicGraph& g, const std::vector<std::int32_t>* order)
    : n (g.n)
{
  renumbered = n >= kRenumberMinPoints;
  if (!renumbered) {
    edges.reserve (g.nbr.size ());
    to_new.resize (n);
    for (std::size_t i = 0; i < n; ++i) to_new[i] = static_cast<std::int32_t> (i);
    to_old = to_new;
    offsets = g.offsets;
    for (std::size_t e = 0; e < g.nbr.size (); ++e) edges.push_back ({g.nbr[e], g.length[e]});
    return;
  }
  to_old = order && order->size () == n ? *order : breadthFirstOrder (g);
  // The rows in the new order, in parallel (their gathers from g's random order were most of the time;
  // hostParallelChunks: a part of the deeper level builds its graph inside a task).
  permutedRowOffsets (g, to_old, to_new, offsets);
  edges.resize (g.nbr.size ());
  detail::hostParallelChunks (n, 4096, [&] (std::size_t j0, std::size_t j1) {
    for (std::size_t j = j0; j < j1; ++j) {
      const std::size_t u = static_cast<std::size_t> (to_old[j]);
      std::size_t o = static_cast<std::size_t> (offsets[j]);
      for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e, ++o)
        edges[o] = {to_new[static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)])], g.length[static_cast<std::size_t> (e)]};
    }
  });
}

bool
distancesFrom (const HostGraph& h, const GeodesicSearch* search, std::int32_t source, std::vector<double>& out)
{
  if (onDevice (search)) {
    GeodesicField f;
    search->distances (&source, 1, f);
    out.swap (f.distance);
    return false;
  }
  out.assign (h.n, kInf);
  PointHeap heap;
  dijkstra (h, h.to_new[static_cast<std::size_t> (source)], out.data (), heap, [] (std::int32_t) { return true; });
  return h.renumbered;
}

void
distancesTo (const HostGraph& h, std::int32_t source, const std::int32_t* targets, std::size_t count, double* out)
{
  std::vector<double> dist (h.n, kInf);
  std::vector<std::uint8_t> wanted (h.n, 0);
  std::size_t left = 0;
  for (std::size_t t = 0; t < count; ++t) {
    std::uint8_t& want = wanted[static_cast<std::size_t> (h.to_new[static_cast<std::size_t> (targets[t])])];
    left += want ? 0 : 1;
    want = 1;
  }
  PointHeap heap;
  if (left > 0)
    dijkstra (h, h.to_new[static_cast<std::size_t> (source)], dist.data (), heap,
              [&] (std::int32_t u) { return !(wanted[static_cast<std::size_t> (u)] && --left == 0); });
  // A target not settled when the search ends is unreachable (the search stops only once all are).
  for (std::size_t t = 0; t < count; ++t) out[t] = dist[static_cast<std::size_t> (h.to_new[static_cast<std::size_t> (targets[t])])];
}

void
lowerToDistances (const HostGraph& h, std::int32_t source, std::vector<double>& dmin, PointHeap& heap)
{
  dijkstra (h, source, dmin.data (), heap, [] (std::int32_t) { return true; });
}

void
hostField (const HostGraph& h, const std::int32_t* sources, std::size_t n_sources, GeodesicField& out)
{
  const std::size_t n = h.n;
  std::vector<double> dist (n, kInf);
  std::vector<std::int32_t> src (n, -1), pred (n, -1); // pred: g's numbers
  std::vector<std::uint8_t> done (n, 0);
  PointHeapT<true> heap;
  heap.reset (dist.data (), n, h.to_old.data ());
  for (std::size_t s = 0; s < n_sources; ++s) {
    const std::int32_t v = sources[s];
    if (v < 0 || static_cast<std::size_t> (v) >= n) throw InvalidArgument ("pcl_multigpu: geodesic source index out of range: " + std::to_string (v));
    const std::size_t j = static_cast<std::size_t> (h.to_new[static_cast<std::size_t> (v)]);
    if (src[j] >= 0) throw InvalidArgument ("pcl_multigpu: geodesic source given twice: " + std::to_string (v));
    dist[j] = 0.0;
    src[j] = static_cast<std::int32_t> (s);
    heap.update (static_cast<std::int32_t> (j));
  }
  const HostGraph::Edge* edges = h.edges.data ();
  while (!heap.empty ()) {
    const std::size_t u = static_cast<std::size_t> (heap.pop ());
    done[u] = 1;
    const double d = dist[u];
    const std::int32_t su = src[u], uo = h.to_old[u];
    for (std::int64_t e = h.offsets[u]; e < h.offsets[u + 1]; ++e) {
      const HostGraph::Edge& edge = edges[e];
      const std::size_t v = static_cast<std::size_t> (edge.v);
      if (done[v]) continue;
      const double nd = d + static_cast<double> (edge.length);
      const bool moved = nd < dist[v];
      if (!moved && !(nd == dist[v] && (su < src[v] || (su == src[v] && uo < pred[v])))) continue;
      dist[v] = nd;
      src[v] = su;
      pred[v] = uo;
      if (moved) heap.update (edge.v);
    }
  }
  out.distance.resize (n);
  out.source.resize (n);
  out.predecessor.resize (n);
  for (std::size_t j = 0; j < n; ++j) {
    const std::size_t i = static_cast<std::size_t> (h.to_old[j]);
    out.distance[i] = dist[j];
    out.source[i] = src[j];
    out.predecessor[i] = pred[j];
  }
}

void
field (const HostGraph& h, const GeodesicSearch* search, const std::int32_t* sources, std::size_t n, GeodesicField& out)
{
  if (search) search->distances (sources, n, out);
  else hostField (h, sources, n, out);
}

} // namespace segmentation
} // namespace multigpu
} // namespace pcl
