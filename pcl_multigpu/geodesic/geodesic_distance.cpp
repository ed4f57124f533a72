#include "pcl_multigpu/geodesic/geodesic_distance.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <mutex>
#include <queue>
#include <string>
#include <thread>
#include <utility>

#include "pcl_multigpu/geodesic/sssp_backend.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/host_parallel.h"
#include "pcl_multigpu/smoothing/taubin_smoother.h"

namespace pcl {
namespace multigpu {

GeodesicGraph
gabrielGraph (const DevicePool::Ptr& pool, const float* xyz, std::size_t n, std::size_t stride, int k, float alpha)
{
  TaubinSmoother s (pool);
  s.build (xyz, n, stride, k, alpha);
  std::vector<std::int64_t> off;
  std::vector<std::int32_t> dir;
  s.graph (off, dir);
  // Symmetrise: every directed edge in both rows, then sorted and unique. The rows are filled in
  // parallel, each edge's two places taken by atomic counters: a row's entries come in any order, and the
  // sort makes it the same row whatever the order (these scatters, serial, were 0.38 s at 1.8M points).
  const std::int64_t rows = static_cast<std::int64_t> (n);
  std::vector<std::int64_t> deg (n + 1, 0);
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < rows; ++i) {
    const std::size_t u = static_cast<std::size_t> (i);
    const std::int64_t c = off[u + 1] - off[u];
#pragma omp atomic
    deg[u + 1] += c;
    for (std::int64_t e = off[u]; e < off[u + 1]; ++e) {
      const std::size_t j = static_cast<std::size_t> (dir[static_cast<std::size_t> (e)]);
#pragma omp atomic
      ++deg[j + 1];
    }
  }
  for (std::size_t i = 0; i < n; ++i) deg[i + 1] += deg[i];
  std::vector<std::int32_t> both (static_cast<std::size_t> (deg[n]));
  std::vector<std::int64_t> fill (deg.begin (), deg.end () - 1);
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < rows; ++i) {
    const std::size_t u = static_cast<std::size_t> (i);
    for (std::int64_t e = off[u]; e < off[u + 1]; ++e) {
      const std::size_t j = static_cast<std::size_t> (dir[static_cast<std::size_t> (e)]);
      std::int64_t a, b;
#pragma omp atomic capture
      a = fill[u]++;
#pragma omp atomic capture
      b = fill[j]++;
      both[static_cast<std::size_t> (a)] = static_cast<std::int32_t> (j);
      both[static_cast<std::size_t> (b)] = static_cast<std::int32_t> (u);
    }
  }
  GeodesicGraph g;
  g.n = n;
  g.offsets.assign (n + 1, 0);
  const char* base = reinterpret_cast<const char*> (xyz);
  auto at = [&] (std::size_t i) { return reinterpret_cast<const float*> (base + i * stride); };
  // Each row sorted and made unique in place, then copied to its place with its lengths (rows in parallel).
#pragma omp parallel for schedule(dynamic, 4096)
  for (std::int64_t i = 0; i < rows; ++i) {
    auto b = both.begin () + deg[static_cast<std::size_t> (i)], e = both.begin () + deg[static_cast<std::size_t> (i) + 1];
    std::sort (b, e);
    g.offsets[static_cast<std::size_t> (i) + 1] = std::unique (b, e) - b;
  }
  for (std::size_t i = 0; i < n; ++i) g.offsets[i + 1] += g.offsets[i];
  g.nbr.resize (static_cast<std::size_t> (g.offsets[n]));
  g.length.resize (g.nbr.size ());
#pragma omp parallel for schedule(dynamic, 4096)
  for (std::int64_t i = 0; i < rows; ++i) {
    const std::size_t u = static_cast<std::size_t> (i);
    const float* p = at (u);
    const std::int64_t c = g.offsets[u + 1] - g.offsets[u];
    for (std::int64_t t = 0; t < c; ++t) {
      const std::int32_t v = both[static_cast<std::size_t> (deg[u] + t)];
      const float* q = at (static_cast<std::size_t> (v));
      const double dx = double (q[0]) - p[0], dy = double (q[1]) - p[1], dz = double (q[2]) - p[2];
      g.nbr[static_cast<std::size_t> (g.offsets[u] + t)] = v;
      g.length[static_cast<std::size_t> (g.offsets[u] + t)] = static_cast<float> (std::sqrt (dx * dx + dy * dy + dz * dz));
    }
  }
  return g;
}

double
meanEdgeLength (const GeodesicGraph& g)
{
  double sum = 0;
  for (float l : g.length) sum += l;
  return g.length.empty () ? 0.0 : sum / static_cast<double> (g.length.size ());
}

std::vector<std::int32_t>
breadthFirstOrder (const GeodesicGraph& g)
{
  std::vector<std::int32_t> order;
  order.reserve (g.n);
  std::vector<std::uint8_t> seen (g.n, 0);
  for (std::size_t s = 0; s < g.n; ++s) {
    if (seen[s]) continue;
    seen[s] = 1;
    order.push_back (static_cast<std::int32_t> (s));
    for (std::size_t q = order.size () - 1; q < order.size (); ++q) { // order is the queue
      const std::size_t u = static_cast<std::size_t> (order[q]);
      for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e) {
        const std::size_t v = static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]);
        if (!seen[v]) {
          seen[v] = 1;
          order.push_back (static_cast<std::int32_t> (v));
        }
      }
    }
  }
  return order;
}

void
permutedRowOffsets (const GeodesicGraph& g, const std::vector<std::int32_t>& order, std::vector<std::int32_t>& rank,
                    std::vector<std::int64_t>& offsets)
{
  const std::size_t n = g.n;
  rank.resize (n);
  offsets.assign (n + 1, 0);
  detail::hostParallelChunks (n, 8192, [&] (std::size_t j0, std::size_t j1) { // in parallel from a task too
    for (std::size_t j = j0; j < j1; ++j) {
      const std::size_t u = static_cast<std::size_t> (order[j]);
      rank[u] = static_cast<std::int32_t> (j);
      offsets[j + 1] = g.offsets[u + 1] - g.offsets[u];
    }
  });
  for (std::size_t j = 0; j < n; ++j) offsets[j + 1] += offsets[j];
}

std::vector<double>
oneRingDiskAreas (const GeodesicGraph& g)
{
  std::vector<double> area (g.n, 0.0);
  for (std::size_t i = 0; i < g.n; ++i) {
    const std::int64_t deg = g.offsets[i + 1] - g.offsets[i];
    if (!deg) continue;
    double ring = 0;
    for (std::int64_t e = g.offsets[i]; e < g.offsets[i + 1]; ++e) ring += g.length[static_cast<std::size_t> (e)];
    ring /= static_cast<double> (deg);
    area[i] = M_PI * ring * ring;
  }
  return area;
}

void
geodesicDistances (const GeodesicGraph& g, const std::int32_t* sources, std::size_t n_sources, GeodesicField& out, std::int32_t stop_at,
                   double max_distance)
{
  const std::size_t n = g.n;
  out.distance.assign (n, std::numeric_limits<double>::infinity ());
  out.source.assign (n, -1);
  out.predecessor.assign (n, -1);
  using Item = std::pair<double, std::int32_t>;
  std::priority_queue<Item, std::vector<Item>, std::greater<Item>> heap;
  for (std::size_t s = 0; s < n_sources; ++s) {
    const std::int32_t v = sources[s];
    if (v < 0 || static_cast<std::size_t> (v) >= n) throw InvalidArgument ("pcl_multigpu: geodesic source index out of range: " + std::to_string (v));
    if (out.source[static_cast<std::size_t> (v)] >= 0) throw InvalidArgument ("pcl_multigpu: geodesic source given twice: " + std::to_string (v));
    out.distance[static_cast<std::size_t> (v)] = 0.0;
    out.source[static_cast<std::size_t> (v)] = static_cast<std::int32_t> (s);
    heap.emplace (0.0, v);
  }
  std::vector<char> done (n, 0);
  while (!heap.empty ()) {
    const auto [d, u] = heap.top ();
    heap.pop ();
    const std::size_t uu = static_cast<std::size_t> (u);
    if (done[uu] || d > out.distance[uu]) continue;
    if (d > max_distance) break; // everything left is farther
    done[uu] = 1;
    if (u == stop_at) break;
    for (std::int64_t e = g.offsets[uu]; e < g.offsets[uu + 1]; ++e) {
      const std::size_t v = static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]);
      if (done[v]) continue;
      const double nd = d + static_cast<double> (g.length[static_cast<std::size_t> (e)]);
      const bool better = nd < out.distance[v] ||
                          (nd == out.distance[v] && (out.source[uu] < out.source[v] ||
                                                     (out.source[uu] == out.source[v] && u < out.predecessor[v])));
      if (!better) continue;
      const bool moved = nd < out.distance[v];
      out.distance[v] = nd;
      out.source[v] = out.source[uu];
      out.predecessor[v] = u;
      if (moved) heap.emplace (nd, static_cast<std::int32_t> (v));
    }
  }
}

std::vector<double>
geodesicDistancesTo (const GeodesicGraph& g, std::int32_t source, const std::vector<std::int32_t>& targets)
{
  const std::size_t n = g.n;
  if (source < 0 || static_cast<std::size_t> (source) >= n) throw InvalidArgument ("pcl_multigpu: geodesic source index out of range");
  for (std::int32_t t : targets)
    if (t < 0 || static_cast<std::size_t> (t) >= n) throw InvalidArgument ("pcl_multigpu: geodesic target index out of range");
  // A per-thread workspace of n entries kept between calls (distancesBetween calls this a source at a
  // time: a stopped search touches a fraction of the points, an allocation of n entries a call would
  // cost more than it), only the entries touched put back afterwards.
  struct Work
  {
    std::vector<double> dist;
    std::vector<char> done, wanted;
    std::vector<std::int32_t> touched;
  };
  thread_local Work w;
  if (w.dist.size () != n) {
    w.dist.assign (n, std::numeric_limits<double>::infinity ());
    w.done.assign (n, 0);
    w.wanted.assign (n, 0);
  }
  struct Reset
  {
    Work& w;
    const std::vector<std::int32_t>& targets;
    ~Reset ()
    {
      for (std::int32_t v : w.touched) {
        w.dist[static_cast<std::size_t> (v)] = std::numeric_limits<double>::infinity ();
        w.done[static_cast<std::size_t> (v)] = 0;
      }
      for (std::int32_t t : targets) w.wanted[static_cast<std::size_t> (t)] = 0;
      w.touched.clear ();
    }
  } reset{w, targets};
  std::vector<double>& dist = w.dist;
  std::vector<char>& done = w.done;
  std::vector<char>& wanted = w.wanted;
  std::size_t left = 0;
  for (std::int32_t t : targets) {
    if (!wanted[static_cast<std::size_t> (t)]) ++left;
    wanted[static_cast<std::size_t> (t)] = 1;
  }
  using Item = std::pair<double, std::int32_t>;
  std::priority_queue<Item, std::vector<Item>, std::greater<Item>> heap;
  dist[static_cast<std::size_t> (source)] = 0.0;
  w.touched.push_back (source);
  heap.emplace (0.0, source);
  while (!heap.empty () && left > 0) {
    const auto [d, u] = heap.top ();
    heap.pop ();
    const std::size_t uu = static_cast<std::size_t> (u);
    if (done[uu] || d > dist[uu]) continue;
    done[uu] = 1;
    if (wanted[uu]) --left;
    for (std::int64_t e = g.offsets[uu]; e < g.offsets[uu + 1]; ++e) {
      const std::size_t v = static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]);
      const double nd = d + static_cast<double> (g.length[static_cast<std::size_t> (e)]);
      if (!done[v] && nd < dist[v]) {
        if (dist[v] == std::numeric_limits<double>::infinity ()) w.touched.push_back (static_cast<std::int32_t> (v));
        dist[v] = nd;
        heap.emplace (nd, static_cast<std::int32_t> (v));
      }
    }
  }
  std::vector<double> out (targets.size ());
  for (std::size_t i = 0; i < targets.size (); ++i) {
    const std::size_t t = static_cast<std::size_t> (targets[i]);
    out[i] = done[t] ? dist[t] : std::numeric_limits<double>::infinity ();
  }
  return out;
}

GeodesicLandmarks
makeLandmarks (const GeodesicGraph& g, const float* xyz, std::size_t count, const GeodesicSearch* search)
{
  GeodesicLandmarks lm;
  const std::size_t n = g.n;
  if (!xyz && n > 0) throw InvalidArgument ("pcl_multigpu: makeLandmarks needs the points");
  std::vector<std::int32_t> candidates;
  double c[3] = {0, 0, 0};
  for (std::size_t i = 0; i < n; ++i)
    if (g.offsets[i + 1] > g.offsets[i]) {
      candidates.push_back (static_cast<std::int32_t> (i));
      for (int a = 0; a < 3; ++a) c[a] += xyz[3 * i + a];
    }
  if (candidates.empty () || count == 0) return lm;
  for (double& v : c) v /= static_cast<double> (candidates.size ());
  count = std::min (count, candidates.size ());
  auto d2 = [&] (std::int32_t i, const double* q) {
    const float* p = xyz + 3 * static_cast<std::size_t> (i);
    const double dx = p[0] - q[0], dy = p[1] - q[1], dz = p[2] - q[2];
    return dx * dx + dy * dy + dz * dz;
  };
  // Farthest-point sampling (Euclidean), from the point farthest from the centroid; ties to the smaller index.
  std::vector<double> near (candidates.size (), std::numeric_limits<double>::infinity ());
  std::size_t pick = 0;
  for (std::size_t j = 0; j < candidates.size (); ++j)
    if (d2 (candidates[j], c) > d2 (candidates[pick], c)) pick = j;
  while (lm.points.size () < count) {
    const std::int32_t l = candidates[pick];
    lm.points.push_back (l);
    const float* p = xyz + 3 * static_cast<std::size_t> (l);
    const double q[3] = {p[0], p[1], p[2]};
    const std::int64_t m = static_cast<std::int64_t> (candidates.size ());
#pragma omp parallel for schedule(static)
    for (std::int64_t j = 0; j < m; ++j) near[static_cast<std::size_t> (j)] = std::min (near[static_cast<std::size_t> (j)], d2 (candidates[static_cast<std::size_t> (j)], q));
    pick = 0;
    for (std::size_t j = 1; j < candidates.size (); ++j)
      if (near[j] > near[pick]) pick = j;
    if (!(near[pick] > 0.0)) break; // every candidate coincides with a landmark
  }
  lm.count = lm.points.size ();
  // The fields, all at once (a device lane or a host thread each), kept until the unit is known.
  std::vector<std::vector<double>> fields (lm.count);
  FirstError error;
  const std::int64_t L = static_cast<std::int64_t> (lm.count);
#pragma omp parallel for schedule(dynamic, 1)
  for (std::int64_t l = 0; l < L; ++l) {
    try {
      GeodesicField f;
      if (search) search->distances (&lm.points[static_cast<std::size_t> (l)], 1, f);
      else geodesicDistances (g, &lm.points[static_cast<std::size_t> (l)], 1, f);
      fields[static_cast<std::size_t> (l)] = std::move (f.distance);
    } catch (...) {
      error.capture ();
    }
  }
  error.rethrow ();
  double top = 0.0;
  for (const auto& f : fields)
    for (double d : f)
      if (d > top && d != std::numeric_limits<double>::infinity ()) top = d;
  lm.unit = top > 0.0 ? top / 65534.0 : 1.0;
  lm.table.assign (n * lm.count, GeodesicLandmarks::kUnreachable);
  const std::int64_t rows = static_cast<std::int64_t> (n);
#pragma omp parallel for schedule(static)
  for (std::int64_t v = 0; v < rows; ++v)
    for (std::size_t l = 0; l < lm.count; ++l) {
      const double d = fields[l][static_cast<std::size_t> (v)];
      if (d != std::numeric_limits<double>::infinity ())
        lm.table[static_cast<std::size_t> (v) * lm.count + l] = static_cast<std::uint16_t> (std::min (65534.0, std::floor (d / lm.unit)));
    }
  return lm;
}

double
GeodesicLandmarks::bound (std::size_t u, std::size_t v) const
{
  return landmarkBound (table.data () + u * count, table.data () + v * count, count, unit);
}

namespace {

/** \brief shortestPathAStar's workspace of n entries (a thread's, kept between calls: a path at 1M points
 *  would otherwise allocate and fault in 13 MB each time). */
struct AStarWork
{
  std::vector<double> dist, h; // h: the heuristic of the points reached
  std::vector<std::int32_t> pred;
  std::vector<char> done;
  std::vector<std::int32_t> touched;
  /** \brief Sized for n points, every entry at rest. */
  void
  prepare (std::size_t n)
  {
    if (dist.size () != n) {
      dist.assign (n, std::numeric_limits<double>::infinity ());
      h.assign (n, 0.0);
      pred.assign (n, -1);
      done.assign (n, 0);
    }
    touched.clear ();
  }
  /** \brief Puts the touched entries back to rest when the search ends (returns or throws). */
  struct Reset
  {
    AStarWork& w;
    ~Reset ()
    {
      for (std::int32_t v : w.touched) {
        w.dist[static_cast<std::size_t> (v)] = std::numeric_limits<double>::infinity ();
        w.pred[static_cast<std::size_t> (v)] = -1;
        w.done[static_cast<std::size_t> (v)] = 0;
      }
    }
  };
};

/** \brief The path from `from` to `to` (settled) by a rule that does not depend on the heap's history (the
 *  CUDA search walks the same): from `to` back, at each v the smallest settled neighbour u with
 *  fl(d(u) + l) == d(v) that comes first in (distance, index) order. Its predecessor pred[v] is one such u;
 *  among equally short ways, the choice no longer depends on which was relaxed first. */
std::vector<std::int32_t>
tightPath (const GeodesicGraph& g, const std::vector<double>& dist, const std::vector<char>& done, const std::vector<std::int32_t>& pred,
           std::int32_t from, std::int32_t to)
{
  std::vector<std::int32_t> path;
  std::int32_t v = to;
  path.push_back (v);
  while (v != from && path.size () <= g.n) {
    const std::size_t vv = static_cast<std::size_t> (v);
    const double dv = dist[vv];
    std::int32_t best = -1;
    for (std::int64_t e = g.offsets[vv]; e < g.offsets[vv + 1]; ++e) {
      const std::int32_t u = g.nbr[static_cast<std::size_t> (e)];
      const std::size_t uu = static_cast<std::size_t> (u);
      if (!done[uu] || (best >= 0 && u > best)) continue;
      const double du = dist[uu];
      if (du + static_cast<double> (g.length[static_cast<std::size_t> (e)]) != dv) continue;
      if (du < dv || (du == dv && u < v)) best = u;
    }
    v = best >= 0 ? best : pred[vv]; // pred[v] qualifies but for rounding in the key (a guard)
    path.push_back (v);
  }
  std::reverse (path.begin (), path.end ());
  return path;
}

} // namespace

std::vector<std::int32_t>
shortestPathAStar (const GeodesicGraph& g, const float* xyz, std::int32_t from, std::int32_t to, double& length,
                   const GeodesicLandmarks* landmarks, std::int64_t* settled)
{
  length = std::numeric_limits<double>::infinity ();
  std::vector<std::int32_t> path;
  const std::size_t n = g.n;
  if (from < 0 || to < 0 || static_cast<std::size_t> (from) >= n || static_cast<std::size_t> (to) >= n)
    throw InvalidArgument ("pcl_multigpu: geodesic path endpoint out of range");
  if (landmarks && landmarks->table.size () != n * landmarks->count)
    throw InvalidArgument ("pcl_multigpu: shortestPathAStar given landmarks of another graph");
  const float* t = xyz + 3 * static_cast<std::size_t> (to);
  auto heuristic = [&] (std::size_t v) {
    const float* p = xyz + 3 * v;
    const double dx = double (p[0]) - t[0], dy = double (p[1]) - t[1], dz = double (p[2]) - t[2];
    const double h = std::sqrt (dx * dx + dy * dy + dz * dz);
    // The landmarks' bound too (all of them: measured, reading a point's whole row beats choosing a few
    // "active" landmarks a search).
    return landmarks ? std::max (h, landmarks->bound (static_cast<std::size_t> (to), v)) : h;
  };
  // A per-thread workspace of n entries, kept between calls; only the entries touched are reset afterwards.
  thread_local AStarWork w;
  w.prepare (n);
  std::vector<double>& dist = w.dist;
  std::vector<std::int32_t>& pred = w.pred;
  std::vector<char>& done = w.done;
  const AStarWork::Reset reset{w};
  w.touched.push_back (from);
  using Item = std::pair<double, std::int32_t>; // (distance + heuristic, point)
  std::priority_queue<Item, std::vector<Item>, std::greater<Item>> heap;
  dist[static_cast<std::size_t> (from)] = 0.0;
  heap.emplace (heuristic (static_cast<std::size_t> (from)), from);
  std::int64_t count = 0;
  while (!heap.empty ()) {
    const double heap_key = heap.top ().first;
    const std::int32_t u = heap.top ().second;
    heap.pop ();
    const std::size_t uu = static_cast<std::size_t> (u);
    if (done[uu]) continue;
    // Past `to`, on until the keys leave the margin of its distance: every tight predecessor of a path
    // point has a key within rounding of the path's length, so the walk below sees all of them.
    if (done[static_cast<std::size_t> (to)] && !(heap_key <= dist[static_cast<std::size_t> (to)] * (1 + 1e-6))) break;
    done[uu] = 1;
    ++count;
    for (std::int64_t e = g.offsets[uu]; e < g.offsets[uu + 1]; ++e) {
      const std::size_t v = static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]);
      const double nd = dist[uu] + static_cast<double> (g.length[static_cast<std::size_t> (e)]);
      if (done[v]) { // settled: again only if this way is shorter (a heuristic consistent but for rounding)
        if (!(nd < dist[v])) continue;
        done[v] = 0;
      }
      if (nd < dist[v] || (nd == dist[v] && u < pred[v])) {
        const bool moved = nd < dist[v];
        if (dist[v] == std::numeric_limits<double>::infinity ()) { // first reached: its bound, once
          w.touched.push_back (static_cast<std::int32_t> (v));
          w.h[v] = heuristic (v);
        }
        dist[v] = nd;
        pred[v] = u;
        if (moved) heap.emplace (nd + w.h[v], static_cast<std::int32_t> (v));
      }
    }
  }
  if (settled) *settled = count;
  if (!done[static_cast<std::size_t> (to)]) return path;
  length = dist[static_cast<std::size_t> (to)];
  return tightPath (g, dist, done, pred, from, to);
}

std::vector<std::int32_t>
shortestPath (const GeodesicField& field, std::int32_t to)
{
  std::vector<std::int32_t> path;
  if (to < 0 || static_cast<std::size_t> (to) >= field.distance.size () || field.source[static_cast<std::size_t> (to)] < 0) return path;
  for (std::int32_t v = to; v >= 0; v = field.predecessor[static_cast<std::size_t> (v)]) path.push_back (v);
  std::reverse (path.begin (), path.end ());
  return path;
}

struct GeodesicSearch::Impl
{
  /** \brief One logical device: its copy of the graph (CUDA, made on first use) and a set of lanes, each
   *  with its own work arrays and stream, handed to one caller at a time. */
  struct PerDevice
  {
    std::mutex lock;
    std::condition_variable freed;
    std::shared_ptr<detail::SsspGraph> graph;
    std::vector<std::unique_ptr<detail::SsspDevice>> idle;
    int made = 0, max_lanes = 1;
    std::int64_t last_rounds = 0, last_buckets = 0;
    std::mutex batch_lock; ///< one batch user at a time
    std::unique_ptr<detail::SsspBatch> batch;
    SsspOptions options; ///< GeodesicSearch::setOptions(), taken when the graph and the batch are made
  };
  std::vector<PerDevice> per;
  explicit Impl (std::size_t d) : per (d) {}
};

GeodesicSearch::GeodesicSearch (DevicePool::Ptr pool, std::shared_ptr<const GeodesicGraph> graph, const float* xyz)
    : pool_ (pool ? std::move (pool) : defaultDevicePool ()), graph_ (std::move (graph))
{
  if (!graph_) throw InvalidArgument ("pcl_multigpu: GeodesicSearch given no graph");
  if (xyz) xyz_.assign (xyz, xyz + 3 * graph_->n);
  impl_.reset (new Impl (pool_->size ()));
}

GeodesicSearch::~GeodesicSearch () = default;

void
GeodesicSearch::setOptions (const SsspOptions& options)
{
  if (!(options.bucket_edges > 0) || !(options.batch_bucket_edges >= 0) || options.max_batch_blocks < 0)
    throw InvalidArgument ("pcl_multigpu: GeodesicSearch::setOptions given a bucket width <= 0 or a negative count");
  for (auto& p : impl_->per) {
    std::lock_guard<std::mutex> batch_guard (p.batch_lock), guard (p.lock); // ensureBatch's order
    if (p.graph || p.batch) throw InvalidArgument ("pcl_multigpu: GeodesicSearch::setOptions called after the first search");
    p.options = options;
  }
  options_ = options;
}

namespace {

constexpr int kMaxLanes = 16; ///< concurrent searches a GPU: enough to hide a round's launch and sync latency
constexpr int kMaxBatch = 2048; ///< concurrent A* searches (blocks) a device in paths(), memory permitting
/** \brief Batches from this size on go to the batch engine (a block a search); smaller ones to the lanes
 *  (a grid-wide search each, up to kMaxLanes at once): a single path was measured faster on a lane than
 *  through the engine (bench/RESULTS.md, geodesic). The threshold itself is not swept. */
constexpr std::int64_t kEngineFrom = 16;

/** \brief Logical device d's copy of the graph (CUDA), made on first use; p.lock held. */
void
ensureGraph (const DevicePool& pool, std::size_t d, GeodesicSearch::Impl::PerDevice& p, const GeodesicGraph& g, const std::vector<float>& xyz)
{
  if (p.graph) return;
  p.graph = detail::makeCudaSsspGraph (pool, d, g, xyz.empty () ? nullptr : xyz.data (), p.options);
  const std::size_t free = detail::cudaSsspFreeMemory (*p.graph) / std::max<std::size_t> (1, pool.size ());
  p.max_lanes = static_cast<int> (std::max<std::size_t> (1, std::min<std::size_t> (kMaxLanes, free / 2 / p.graph->laneBytes ())));
}

/** \brief Logical device d's batch engine (CUDA), made on first use; p.batch_lock held. */
void
ensureBatch (const DevicePool& pool, std::size_t d, GeodesicSearch::Impl::PerDevice& p, const GeodesicGraph& g, const std::vector<float>& xyz)
{
  if (p.batch) return;
  {
    std::lock_guard<std::mutex> graph_guard (p.lock);
    ensureGraph (pool, d, p, g, xyz);
  }
  const std::size_t per_search = g.n * 37 + 1024;
  const std::size_t free = detail::cudaSsspFreeMemory (*p.graph) / std::max<std::size_t> (1, pool.size ());
  const int slots = static_cast<int> (std::max<std::size_t> (1, std::min<std::size_t> (kMaxBatch, free / 3 / per_search)));
  p.batch = detail::makeCudaSsspBatch (p.graph, slots, p.options);
}

/** \brief f(d, batch) on a host thread for each logical device d (CUDA), with its batch engine made and
 *  held; the first error rethrown after all have finished. */
template <typename F>
void
onEachBatch (const DevicePool& pool, GeodesicSearch::Impl& impl, const GeodesicGraph& g, const std::vector<float>& xyz, F f)
{
  FirstError error;
  std::vector<std::thread> workers;
  for (std::size_t d = 0; d < pool.size (); ++d)
    workers.emplace_back ([&, d] {
      try {
        auto& p = impl.per[d];
        std::lock_guard<std::mutex> guard (p.batch_lock);
        ensureBatch (pool, d, p, g, xyz);
        f (d, p);
      } catch (...) {
        error.capture ();
      }
    });
  for (auto& w : workers) w.join ();
  error.rethrow ();
}

/** \brief f(lane) with a lane of logical device d (CUDA), made on first use, waiting while all are busy. */
template <typename F>
void
withLane (const DevicePool& pool, std::size_t d, GeodesicSearch::Impl::PerDevice& p, const GeodesicGraph& g, const std::vector<float>& xyz, F f)
{
  std::unique_ptr<detail::SsspDevice> lane;
  {
    std::unique_lock<std::mutex> guard (p.lock);
    ensureGraph (pool, d, p, g, xyz);
    p.freed.wait (guard, [&] { return !p.idle.empty () || p.made < p.max_lanes; });
    if (!p.idle.empty ()) {
      lane = std::move (p.idle.back ());
      p.idle.pop_back ();
    } else {
      ++p.made;
    }
  }
  struct Return
  {
    GeodesicSearch::Impl::PerDevice& p;
    std::unique_ptr<detail::SsspDevice>& lane;
    ~Return ()
    {
      std::lock_guard<std::mutex> guard (p.lock);
      if (lane) {
        lane->lastCounts (p.last_rounds, p.last_buckets);
        p.idle.push_back (std::move (lane));
      } else {
        --p.made; // its making failed
      }
      p.freed.notify_one ();
    }
  } give_back{p, lane};
  if (!lane) lane = detail::makeCudaSsspLane (p.graph);
  f (*lane);
}

} // namespace

void
GeodesicSearch::distances (const std::int32_t* sources, std::size_t n_sources, GeodesicField& out, std::int32_t stop_at, double max_distance) const
{
  if (!pool_->device (0).isCuda ()) {
    geodesicDistances (*graph_, sources, n_sources, out, stop_at, max_distance);
    return;
  }
  withLane (*pool_, 0, impl_->per[0], *graph_, xyz_, [&] (detail::SsspDevice& s) { s.field (sources, n_sources, out, stop_at, max_distance); });
}

std::vector<std::int32_t>
GeodesicSearch::path (std::int32_t from, std::int32_t to, double& length, std::size_t device) const
{
  if (xyz_.empty ()) throw InvalidArgument ("pcl_multigpu: GeodesicSearch::path needs the points (made without xyz)");
  if (device >= pool_->size ()) throw InvalidArgument ("pcl_multigpu: GeodesicSearch::path on a device the pool does not have");
  if (!pool_->device (device).isCuda ()) {
    std::int64_t settled = 0;
    std::vector<std::int32_t> ids = shortestPathAStar (*graph_, xyz_.data (), from, to, length, landmarks_.get (), &settled);
    last_settled_ = settled;
    return ids;
  }
  std::vector<std::int32_t> ids;
  withLane (*pool_, device, impl_->per[device], *graph_, xyz_, [&] (detail::SsspDevice& s) { ids = s.path (from, to, length); });
  return ids;
}

void
GeodesicSearch::paths (const std::vector<std::pair<std::int32_t, std::int32_t>>& pairs, std::vector<std::vector<std::int32_t>>& out,
                       std::vector<double>& lengths) const
{
  if (xyz_.empty ()) throw InvalidArgument ("pcl_multigpu: GeodesicSearch::paths needs the points (made without xyz)");
  out.assign (pairs.size (), {});
  lengths.assign (pairs.size (), std::numeric_limits<double>::infinity ());
  const std::int64_t m = static_cast<std::int64_t> (pairs.size ());
  const std::size_t D = pool_->size ();
  FirstError error;
  if (landmarks_ && !pool_->allCuda ()) { // A* with landmarks on every host thread
    std::int64_t settled = 0;
#pragma omp parallel for schedule(dynamic, 1) reduction(+ : settled)
    for (std::int64_t i = 0; i < m; ++i) {
      try {
        const std::size_t t = static_cast<std::size_t> (i);
        std::int64_t one = 0;
        out[t] = shortestPathAStar (*graph_, xyz_.data (), pairs[t].first, pairs[t].second, lengths[t], landmarks_.get (), &one);
        settled += one;
      } catch (...) {
        error.capture ();
      }
    }
    error.rethrow ();
    last_settled_ = settled;
    return;
  }
  if (pool_->allCuda () && m >= kEngineFrom) {
    // A host thread a device, each taking the next chunk of its batch's capacity: many searches a launch.
    std::atomic<std::int64_t> next (0);
    onEachBatch (*pool_, *impl_, *graph_, xyz_, [&] (std::size_t, Impl::PerDevice& p) {
      // One call for the whole batch on one device; with several, chunks that they share out.
      const std::int64_t share = D == 1 ? m : std::max<std::int64_t> (256, (m + 4 * D - 1) / (4 * D));
      const int cap = static_cast<int> (std::min<std::int64_t> (p.batch->capacity (), share));
      std::vector<std::vector<std::int32_t>> chunk;
      for (;;) {
        const std::int64_t b = next.fetch_add (cap);
        if (b >= m) break;
        const int k = static_cast<int> (std::min<std::int64_t> (cap, m - b));
        p.batch->paths (pairs.data () + b, k, chunk, lengths.data () + b);
        for (int i = 0; i < k; ++i) out[static_cast<std::size_t> (b + i)] = std::move (chunk[static_cast<std::size_t> (i)]);
        std::int64_t rounds = 0, buckets = 0;
        p.batch->lastCounts (rounds, buckets);
        std::lock_guard<std::mutex> counts_guard (p.lock);
        p.last_rounds = rounds;
        p.last_buckets = buckets;
      }
    });
    return;
  }
  int threads = 0;
  for (std::size_t d = 0; d < D; ++d) threads += pool_->device (d).isCuda () ? kMaxLanes : pool_->cpuThreads (d);
#pragma omp parallel for schedule(dynamic, 1) num_threads(std::max (1, threads))
  for (std::int64_t i = 0; i < m; ++i) {
    try {
      const std::size_t t = static_cast<std::size_t> (i);
      out[t] = path (pairs[t].first, pairs[t].second, lengths[t], t % D);
    } catch (...) {
      error.capture ();
    }
  }
  error.rethrow ();
}

void
GeodesicSearch::useLandmarks (std::size_t count)
{
  // The devices' graphs first let go of the old table (and are made where missing, to take the new one).
  auto attach = [&] (const GeodesicLandmarks* lm) {
    for (std::size_t d = 0; d < pool_->size (); ++d) {
      if (!pool_->device (d).isCuda ()) continue;
      auto& p = impl_->per[d];
      std::lock_guard<std::mutex> guard (p.lock);
      if (!lm && !p.graph) continue;
      ensureGraph (*pool_, d, p, *graph_, xyz_);
      p.graph->setLandmarks (lm);
    }
  };
  attach (nullptr);
  landmarks_.reset ();
  if (count == 0) return;
  if (xyz_.empty ()) throw InvalidArgument ("pcl_multigpu: GeodesicSearch::useLandmarks needs the points (made without xyz)");
  landmarks_.reset (new GeodesicLandmarks (makeLandmarks (*graph_, xyz_.data (), count, this)));
  attach (landmarks_.get ());
}

void
GeodesicSearch::distancesBetween (const std::int32_t* sources, std::size_t m, const std::int32_t* targets, std::size_t t, std::vector<double>& out,
                                  bool upper) const
{
  const std::size_t n = graph_->n;
  for (std::size_t s = 0; s < m; ++s)
    if (sources[s] < 0 || static_cast<std::size_t> (sources[s]) >= n)
      throw InvalidArgument ("pcl_multigpu: geodesic source index out of range: " + std::to_string (sources[s]));
  for (std::size_t j = 0; j < t; ++j)
    if (targets[j] < 0 || static_cast<std::size_t> (targets[j]) >= n)
      throw InvalidArgument ("pcl_multigpu: geodesic target index out of range: " + std::to_string (targets[j]));
  if (upper && m > t) throw InvalidArgument ("pcl_multigpu: distancesBetween (upper): more sources than targets");
  out.assign (m * t, std::numeric_limits<double>::infinity ());
  if (m == 0 || t == 0) return;
  FirstError error;
  if (pool_->allCuda ()) {
    // Chunks of sources (at most 2^25 distances each) shared out over the devices, a host thread each.
    const std::size_t chunk = std::max<std::size_t> (1, std::min<std::size_t> (std::size_t (1) << 14, (std::size_t (1) << 25) / t));
    std::atomic<std::size_t> next (0);
    onEachBatch (*pool_, *impl_, *graph_, xyz_, [&] (std::size_t, Impl::PerDevice& p) {
      for (;;) {
        const std::size_t b = next.fetch_add (chunk);
        if (b >= m) break;
        const std::size_t k = std::min (chunk, m - b);
        p.batch->distancesTo (sources + b, static_cast<int> (k), targets, static_cast<int> (t), out.data () + b * t,
                              upper ? static_cast<int> (b) : -1);
      }
    });
    return;
  }
  // The host Dijkstra stopped once the targets are settled, a source a task.
  const std::vector<std::int32_t> tv (targets, targets + t);
  int threads = 0;
  for (std::size_t d = 0; d < pool_->size (); ++d) threads += pool_->device (d).isCuda () ? 1 : pool_->cpuThreads (d);
#pragma omp parallel for schedule(dynamic, 1) num_threads(std::max (1, threads))
  for (std::int64_t s = 0; s < static_cast<std::int64_t> (m); ++s) {
    try {
      if (upper) {
        if (static_cast<std::size_t> (s) + 1 >= t) continue; // nothing after it
        const std::vector<std::int32_t> after (tv.begin () + s + 1, tv.end ());
        const std::vector<double> row = geodesicDistancesTo (*graph_, sources[s], after);
        std::copy (row.begin (), row.end (), out.begin () + s * static_cast<std::int64_t> (t) + s + 1);
        continue;
      }
      const std::vector<double> row = geodesicDistancesTo (*graph_, sources[s], tv);
      std::copy (row.begin (), row.end (), out.begin () + s * static_cast<std::int64_t> (t));
    } catch (...) {
      error.capture ();
    }
  }
  error.rethrow ();
}

void
GeodesicSearch::lastCounts (std::int64_t& rounds, std::int64_t& buckets) const
{
  auto& p = impl_->per[0];
  std::lock_guard<std::mutex> guard (p.lock);
  rounds = p.last_rounds;
  buckets = p.last_buckets;
}

} // namespace multigpu
} // namespace pcl
