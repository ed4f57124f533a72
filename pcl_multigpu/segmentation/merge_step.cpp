// The merge step of the segmentation (after the paper's five steps and the levels): the boundaries between
// adjacent parts measured (partBoundaries()) and the parts joined across those without a neck
// (mergeFlatBoundaries()); see protrusion.h.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <map>
#include <memory>
#include <utility>
#include <vector>

#include <omp.h>

#include "pcl_multigpu/runtime/host_parallel.h"
#include "pcl_multigpu/runtime/trace.h"
#include "pcl_multigpu/segmentation/host_search.h"
#include "pcl_multigpu/segmentation/protrusion.h"

namespace pcl {
namespace multigpu {

namespace {

using segmentation::kInf;
using segmentation::PointHeapT;

/** \brief What partBoundaries() reads of the whole graph, computed once for the merge step's calls. */
struct BoundaryContext
{
  std::vector<double> disk; ///< one-ring disk areas
  double band = 1.0;        ///< two mean edges
  double K0 = 1.0;          ///< median |K|
};

/** \brief A thread's search state for partBoundariesIn(), kept over the merge step's calls: the distances
 *  (+inf but where the last search wrote, put back after it) and the heap, so that a pair's search costs
 *  the points it reaches, not a fresh array of the whole graph (14 MB at 1.8M points, a pair). */
struct BoundaryScratch
{
  std::vector<double> dist;
  std::vector<std::int32_t> touched;
  PointHeapT<true> heap;
};

/** \brief One per OpenMP thread (a pair's task runs on one thread: tasks are tied), made when first used;
 *  a thread numbered beyond it (a caller's larger team) takes a scratch of its own for the pair. */
using BoundaryScratchPool = std::vector<std::unique_ptr<BoundaryScratch>>;

BoundaryContext
boundaryContext (const GeodesicGraph& g, const std::vector<double>& curvature)
{
  BoundaryContext c;
  c.disk = oneRingDiskAreas (g);
  c.band = g.length.empty () ? 1.0 : 2.0 * meanEdgeLength (g);
  std::vector<double> absK;
  for (double k : curvature)
    if (std::isfinite (k)) absK.push_back (std::abs (k));
  if (!absK.empty ()) {
    std::nth_element (absK.begin (), absK.begin () + static_cast<std::ptrdiff_t> (absK.size () / 2), absK.end ());
    if (absK[absK.size () / 2] > 0) c.K0 = absK[absK.size () / 2];
  }
  return c;
}

/** \brief The adjacent pairs of parts (a < b, ascending), each with its boundary points (ascending): every
 *  point of either side with a neighbour on the other (the graph is symmetric). With `only`, from that
 *  part's points alone: each of its edges into another part gives both ends. */
std::map<std::pair<std::int32_t, std::int32_t>, std::vector<std::int32_t>>
adjacentPairs (const GeodesicGraph& g, const std::vector<std::int32_t>& labels, std::int32_t only)
{
  std::map<std::pair<std::int32_t, std::int32_t>, std::vector<std::int32_t>> touch;
  for (std::size_t u = 0; u < g.n; ++u) {
    const std::int32_t lu = labels[u];
    if (lu < 0 || (only >= 0 && lu != only)) continue;
    std::int32_t last = -1; // the other label just recorded for u: a shortcut while only u's side is kept
    for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e) {
      const std::int32_t v = g.nbr[static_cast<std::size_t> (e)];
      const std::int32_t lv = labels[static_cast<std::size_t> (v)];
      if (lv < 0 || lv == lu || (only < 0 && lv == last)) continue;
      auto& pts = touch[{std::min (lu, lv), std::max (lu, lv)}];
      if (pts.empty () || pts.back () != static_cast<std::int32_t> (u)) pts.push_back (static_cast<std::int32_t> (u));
      if (only >= 0) pts.push_back (v);
      last = lv;
    }
  }
  if (only >= 0)
    for (auto& kv : touch) { // ascending and distinct (the other side's ends came in edge order)
      std::vector<std::int32_t>& pts = kv.second;
      std::sort (pts.begin (), pts.end ());
      pts.erase (std::unique (pts.begin (), pts.end ()), pts.end ());
    }
  return touch;
}

/** \brief What the measures of one pair read: the graph, its figures, the labels, and the merge step's
 *  parameters (null: every pair measured to the end). */
struct PairContext
{
  const GeodesicGraph& g;
  const BoundaryContext& ctx;
  const std::vector<double>& curvature;
  const std::vector<std::int32_t>& labels;
  int bands;
  const ProtrusionParams* merge;
  BoundaryScratchPool& pool;
};

/** \brief One side's search (label `side`) from its boundary points, over the points of that side only,
 *  summing each settled point's disk over the band width into out_bands (bands of width ctx.band): the
 *  first band only (first: returns whether any point lies beyond it), or to `reach` (returns whether the
 *  merge step's stop came: a band beyond the first at merge_widening x the perimeter). */
bool
sideSearch (const PairContext& pc, const std::vector<std::int32_t>& boundary, std::int32_t side, bool first, double reach, double perimeter,
            std::vector<double>& out_bands)
{
  const GeodesicGraph& g = pc.g;
  const std::size_t n = g.n;
  const double band = pc.ctx.band;
  const std::vector<double>& disk = pc.ctx.disk;
  const std::vector<std::int32_t>& labels = pc.labels;
  // The calling thread's scratch (a thread numbered beyond the pool: one of its own for the call).
  std::unique_ptr<BoundaryScratch> own;
  const std::size_t thread = static_cast<std::size_t> (omp_get_thread_num ());
  std::unique_ptr<BoundaryScratch>& mine = thread < pc.pool.size () ? pc.pool[thread] : own;
  if (!mine) mine = std::make_unique<BoundaryScratch> ();
  if (mine->dist.size () != n) mine->dist.assign (n, kInf);
  BoundaryScratch& sc = *mine;
  std::vector<double>& dist = sc.dist;
  std::vector<std::int32_t>& touched = sc.touched;
  PointHeapT<true>& heap = sc.heap;
  heap.reset (dist.data (), n); // ties by point: the order of a heap of (distance, point) pairs
  for (std::int32_t u : boundary)
    if (labels[static_cast<std::size_t> (u)] == side) {
      dist[static_cast<std::size_t> (u)] = 0.0;
      touched.push_back (u);
      heap.update (u);
    }
  bool result = false;
  while (!heap.empty ()) {
    if (first && dist[static_cast<std::size_t> (heap.top ())] >= band) {
      result = true;
      break;
    }
    const std::size_t u = static_cast<std::size_t> (heap.pop ());
    const double du = dist[u];
    if (du >= reach) continue;
    const std::size_t j = static_cast<std::size_t> (du / band);
    out_bands[j] += disk[u] / band;
    if (!first && pc.merge && j >= 1 && perimeter > 0 && out_bands[j] / perimeter >= pc.merge->merge_widening) {
      result = true;
      break;
    }
    for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e) {
      const std::size_t v = static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]);
      if (labels[v] != side) continue;
      const double d = du + (g.length.empty () ? 1.0 : g.length[static_cast<std::size_t> (e)]);
      if (d >= band * pc.bands || !(d < dist[v])) continue;
      if (dist[v] == kInf) touched.push_back (static_cast<std::int32_t> (v));
      dist[v] = d;
      heap.update (static_cast<std::int32_t> (v));
    }
  }
  // The scratch as it was found: the heap empty, +inf everywhere.
  heap.clear ();
  for (std::int32_t v : touched) dist[static_cast<std::size_t> (v)] = kInf;
  touched.clear ();
  return result;
}

/** \brief The bands of a pair's two sides, its perimeter and its widenings, into pb (its labels, sizes
 *  and curvature set). Bands of width `band` from the boundary into each side (distances within the
 *  side). The sides are searched apart: an edge is followed only within a side, so each side's
 *  distances, and the order of its pops (ascending distance, ties by point), are those of one search over
 *  both sides, and so are its band sums. First each side's first band (d < band), which fixes the
 *  perimeter and from it the reach; then each side to the reach, a task a side (the largest pairs have
 *  two large sides: 100k-280k points each at 2M points). The merge step's stop (a band beyond the first
 *  at merge_widening x the perimeter: the pair's widening, the largest such ratio, is at least that) ends
 *  either side's search and makes the pair's widening +inf, as it did the search over both. */
void
measureBands (const PairContext& pc, const std::vector<std::int32_t>& boundary, double reach_factor, PartBoundary& pb)
{
  const double band = pc.ctx.band;
  const int bands = pc.bands;
  pb.bands_a.assign (static_cast<std::size_t> (bands), 0.0);
  pb.bands_b.assign (static_cast<std::size_t> (bands), 0.0);
  // The first bands (d < band < 2 band, the reach before the perimeter is known).
  const bool beyond_a = sideSearch (pc, boundary, pb.a, true, 2.0 * band, 0.0, pb.bands_a);
  const bool beyond_b = sideSearch (pc, boundary, pb.b, true, 2.0 * band, 0.0, pb.bands_b);
  {
    const double pa = pb.bands_a[0], pbb = pb.bands_b[0];
    pb.perimeter = pa > 0 && pbb > 0 ? 0.5 * (pa + pbb) : std::max (pa, pbb);
  }
  double reach = 2.0 * band;
  if (beyond_a || beyond_b) {
    reach = std::min (band * bands, std::max (2.0 * band, reach_factor * pb.perimeter / (2.0 * M_PI)));
    // Each side with points beyond its first band again from its boundary, to the reach (the first band
    // summed again, in the same order: the same value); a side with none keeps its first band.
    bool stop[2] = {false, false};
    detail::hostParallelFor (2, [&] (std::size_t s) {
      if (!(s == 0 ? beyond_a : beyond_b)) return;
      std::vector<double>& side = s == 0 ? pb.bands_a : pb.bands_b;
      side.assign (static_cast<std::size_t> (bands), 0.0);
      stop[s] = sideSearch (pc, boundary, s == 0 ? pb.a : pb.b, false, reach, pb.perimeter, side);
    });
    if (stop[0] || stop[1]) {
      pb.widening = pb.widening_small = kInf;
      return;
    }
  }
  const double radius = pb.perimeter / (2.0 * M_PI);
  pb.curvature_scaled = pb.curvature * pc.ctx.K0 * radius * radius;
  std::size_t used = static_cast<std::size_t> (reach / band) + 1;
  used = std::min (used, pb.bands_a.size ());
  pb.bands_a.resize (used);
  pb.bands_b.resize (used);
  const std::vector<double>& big = pb.area_a >= pb.area_b ? pb.bands_a : pb.bands_b;
  const std::vector<double>& small = pb.area_a >= pb.area_b ? pb.bands_b : pb.bands_a;
  if (pb.perimeter > 0)
    for (std::size_t j = 1; j < used; ++j) {
      pb.widening = std::max (pb.widening, big[j] / pb.perimeter);
      pb.widening_small = std::max (pb.widening_small, small[j] / pb.perimeter);
    }
}

std::vector<PartBoundary>
partBoundariesIn (const GeodesicGraph& g, const BoundaryContext& ctx, const std::vector<double>& curvature,
                  const std::vector<std::int32_t>& labels, double reach_factor, int bands, std::int32_t only, BoundaryScratchPool& pool,
                  const ProtrusionParams* merge = nullptr)
{
  const std::size_t n = g.n;
  std::int32_t parts = 0;
  for (std::int32_t l : labels) parts = std::max (parts, l + 1);
  std::vector<double> part_area (static_cast<std::size_t> (parts), 0.0);
  std::vector<std::size_t> part_points (static_cast<std::size_t> (parts), 0);
  for (std::size_t i = 0; i < n; ++i)
    if (labels[i] >= 0) {
      part_area[static_cast<std::size_t> (labels[i])] += ctx.disk[i];
      ++part_points[static_cast<std::size_t> (labels[i])];
    }
  const auto touch = adjacentPairs (g, labels, only);
  // Each pair's measures on its own (a task a pair; the same values whatever the threads).
  std::vector<const std::pair<const std::pair<std::int32_t, std::int32_t>, std::vector<std::int32_t>>*> pairs;
  for (const auto& kv : touch) pairs.push_back (&kv);
  std::vector<PartBoundary> out (pairs.size ());
  if (pool.size () < static_cast<std::size_t> (omp_get_max_threads ())) pool.resize (static_cast<std::size_t> (omp_get_max_threads ()));
  const PairContext pc {g, ctx, curvature, labels, bands, merge, pool};
  detail::hostParallelFor (pairs.size (), [&] (std::size_t q) {
    const auto& kv = *pairs[q];
    PartBoundary pb;
    pb.a = kv.first.first;
    pb.b = kv.first.second;
    pb.points_a = part_points[static_cast<std::size_t> (pb.a)];
    pb.points_b = part_points[static_cast<std::size_t> (pb.b)];
    pb.area_a = part_area[static_cast<std::size_t> (pb.a)];
    pb.area_b = part_area[static_cast<std::size_t> (pb.b)];
    pb.boundary_points = kv.second.size ();
    double ksum = 0;
    std::size_t kn = 0;
    for (std::int32_t u : kv.second)
      if (std::isfinite (curvature[static_cast<std::size_t> (u)])) {
        ksum += curvature[static_cast<std::size_t> (u)] / ctx.K0;
        ++kn;
      }
    pb.curvature = kn ? ksum / static_cast<double> (kn) : 0.0;
    // For the merge step (merge set), the pairs it can never join are not measured to the end (widening
    // +inf): a concave boundary (curvature at or below merge_curvature), no bands at all; a side widening
    // to merge_widening, the search stopped there (measureBands()).
    if (merge && !(pb.curvature > merge->merge_curvature)) pb.widening = pb.widening_small = kInf;
    else measureBands (pc, kv.second, reach_factor, pb);
    out[q] = std::move (pb);
  });
  return out;
}

} // namespace

std::vector<PartBoundary>
partBoundaries (const GeodesicGraph& g, const std::vector<double>& curvature, const std::vector<std::int32_t>& labels, double reach_factor,
                int bands, std::int32_t only)
{
  BoundaryScratchPool pool;
  return partBoundariesIn (g, boundaryContext (g, curvature), curvature, labels, reach_factor, bands, only, pool);
}

void
mergeFlatBoundaries (const GeodesicGraph& g, const std::vector<double>& curvature, const ProtrusionParams& prm, std::vector<std::int32_t>& labels,
                     std::vector<std::int32_t>& representatives)
{
  // Every pair measured once; after a join only the pairs of the joined part again (the others' points
  // and sides are unchanged: only their labels above the joined one move down).
  const auto t0 = std::chrono::steady_clock::now ();
  auto ms = [] (std::chrono::steady_clock::time_point a) { return std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - a).count (); };
  const BoundaryContext ctx = boundaryContext (g, curvature); // the graph's figures: the same for every call
  BoundaryScratchPool pool; // the searches' arrays, for every call below
  // The pairs the step cannot join are not measured to the end (partBoundariesIn's merge: most of the
  // step's time was their bands).
  std::vector<PartBoundary> pbs = partBoundariesIn (g, ctx, curvature, labels, prm.merge_reach, 200, -1, pool, &prm);
  detail::trace ("segmentation: the merge step's %zu part boundaries measured in %.1f ms", pbs.size (), ms (t0));
  for (;;) {
    const PartBoundary* best = nullptr;
    for (const PartBoundary& pb : pbs) {
      const double w = std::max (pb.widening, pb.widening_small);
      if (w < prm.merge_widening && pb.curvature > prm.merge_curvature && (!best || w < std::max (best->widening, best->widening_small))) best = &pb;
    }
    if (!best) {
      detail::trace ("segmentation: the merge step's boundaries and joins %.1f ms", ms (t0));
      return;
    }
    detail::trace ("segmentation: parts %d (%zu points) and %d (%zu) joined: widening %.3f / %.3f, curvature %.3f, boundary %.4g", best->a,
                   best->points_a, best->b, best->points_b, best->widening, best->widening_small, best->curvature, best->perimeter);
    const std::int32_t a = best->a, b = best->b; // b joins a (a < b: the core stays 0)
    for (std::int32_t& l : labels)
      if (l == b) l = a;
      else if (l > b) --l;
    representatives.erase (representatives.begin () + (b - 1));
    std::vector<PartBoundary> kept;
    for (PartBoundary& pb : pbs) {
      if (pb.a == a || pb.b == a || pb.a == b || pb.b == b) continue;
      if (pb.a > b) --pb.a;
      if (pb.b > b) --pb.b;
      kept.push_back (std::move (pb));
    }
    for (PartBoundary& pb : partBoundariesIn (g, ctx, curvature, labels, prm.merge_reach, 200, a, pool, &prm))
      kept.push_back (std::move (pb));
    std::sort (kept.begin (), kept.end (), [] (const PartBoundary& x, const PartBoundary& y) { return x.a != y.a ? x.a < y.a : x.b < y.b; });
    pbs.swap (kept);
  }
}

std::size_t
minPartPoints (const ProtrusionParams& prm, std::size_t labelled)
{
  if (prm.min_part_points > 0) return prm.min_part_points;
  const double scaled = std::ceil (prm.min_part_fraction * static_cast<double> (labelled));
  return std::max<std::size_t> (kMinPartFloor, static_cast<std::size_t> (std::max (0.0, scaled)));
}

void
finalizeParts (const GeodesicGraph& g, std::size_t min_points, std::vector<std::int32_t>& labels, std::vector<std::int32_t>& representatives)
{
  std::int32_t parts = 0;
  for (std::int32_t l : labels) parts = std::max (parts, l + 1);
  if (parts == 0) return; // nothing labelled
  const std::size_t P = static_cast<std::size_t> (parts);
  std::vector<std::size_t> size (P, 0);
  for (std::int32_t l : labels)
    if (l >= 0) ++size[static_cast<std::size_t> (l)];
  // The boundary between two parts: the graph's edges between them (each undirected edge counted from both
  // ends: the graph is symmetric, so every count is twice the edges, which orders them the same).
  std::vector<std::map<std::int32_t, std::size_t>> adj (P);
  for (std::size_t u = 0; u < g.n && u < labels.size (); ++u) {
    const std::int32_t lu = labels[u];
    if (lu < 0) continue;
    for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e) {
      const std::size_t v = static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]);
      const std::int32_t lv = v < labels.size () ? labels[v] : -1;
      if (lv >= 0 && lv != lu) ++adj[static_cast<std::size_t> (lu)][lv];
    }
  }
  // Each part's label after the joins (parent[l] == l while l is a part).
  std::vector<std::int32_t> into (P);
  for (std::size_t l = 0; l < P; ++l) into[l] = static_cast<std::int32_t> (l);
  for (;;) {
    // The smallest non-empty part below the minimum with a neighbour (ties: the smaller label).
    std::int32_t small = -1;
    for (std::size_t l = 0; l < P; ++l)
      if (size[l] > 0 && size[l] < min_points && !adj[l].empty () &&
          (small < 0 || size[l] < size[static_cast<std::size_t> (small)]))
        small = static_cast<std::int32_t> (l);
    if (small < 0) break;
    // Into the neighbour of the longest boundary (ties: the smaller label; the map is ascending).
    std::int32_t to = -1;
    std::size_t longest = 0;
    for (const auto& kv : adj[static_cast<std::size_t> (small)])
      if (kv.second > longest) {
        longest = kv.second;
        to = kv.first;
      }
    const std::size_t s = static_cast<std::size_t> (small), t = static_cast<std::size_t> (to);
    size[t] += size[s];
    size[s] = 0;
    into[s] = to;
    for (const auto& kv : adj[s]) {
      const std::size_t o = static_cast<std::size_t> (kv.first);
      adj[o].erase (small);
      if (kv.first == to) continue;
      adj[t][kv.first] += kv.second;
      adj[o][to] += kv.second;
    }
    adj[s].clear ();
  }
  auto root = [&into] (std::int32_t l) {
    while (into[static_cast<std::size_t> (l)] != l) l = into[static_cast<std::size_t> (l)];
    return l;
  };
  // Part 0: the core (label 0) if it is still a part, else the largest part (ties: the smaller label);
  // then the others in the order of their labels.
  std::int32_t first = 0;
  if (size[0] == 0)
    for (std::size_t l = 1; l < P; ++l)
      if (size[l] > size[static_cast<std::size_t> (first)]) first = static_cast<std::int32_t> (l);
  std::vector<std::int32_t> number (P, -1);
  std::vector<std::int32_t> reps;
  number[static_cast<std::size_t> (first)] = 0;
  std::int32_t next = 1;
  for (std::size_t l = 0; l < P; ++l) {
    if (size[l] == 0 || static_cast<std::int32_t> (l) == first) continue;
    number[l] = next++;
    // The tip of part p at p - 1: its old label's (l >= 1 here: label 0, when a part, is part 0).
    reps.push_back (l >= 1 && l - 1 < representatives.size () ? representatives[l - 1] : -1);
  }
  for (std::int32_t& l : labels)
    if (l >= 0) l = number[static_cast<std::size_t> (root (l))];
  representatives.swap (reps);
}

} // namespace multigpu
} // namespace pcl
