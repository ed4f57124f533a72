#include "pcl_multigpu/segmentation/protrusion.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <map>
#include <memory>
#include <queue>
#include <string>
#include <utility>

#include <omp.h>

#include "pcl_multigpu/runtime/env.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/host_parallel.h"
#include "pcl_multigpu/runtime/trace.h"
#include "pcl_multigpu/segmentation/boundary_cut.h"
#include "pcl_multigpu/segmentation/host_search.h"

namespace pcl {
namespace multigpu {

namespace {

using namespace segmentation;

/** \brief Graphs below this many points are searched on the host even with CUDA devices: a device field
 *  is latency-bound (about 10 ms at 156k points, against about 18 ms on one host core), and a
 *  part of the deeper level, tens of thousands of points, is done on the host threads sooner (173k points
 *  on 16 cores: the deeper level 280 ms on the host, 500-620 ms on the device). */
constexpr std::size_t kDeviceMinPoints = 100000;

/** \brief The farthest-point sampling's searches go to the device from this many points: its bounded
 *  fields then cost less than the host's pruned searches (the function step 1.5 s against 2.7 s at 1.8M
 *  points on an H200 and 16 cores; 300 ms against 200 ms at 156k). */
constexpr std::size_t kDeviceSamplingPoints = 1000000;

/** \brief The point of largest finite value (the first of equal ones in g's order), -1 when there is
 *  none; d in g's order, or with to_old in that renumbering's (the point returned in g's numbers). With
 *  `lower`, each d[i] first lowered to lower[i] (in the same pass). */
std::int32_t
farthest (std::vector<double>& d, const std::int32_t* to_old = nullptr, const double* lower = nullptr)
{
  std::int32_t best = -1;
  double bd = -1;
  for (std::size_t i = 0; i < d.size (); ++i) {
    if (lower) d[i] = std::min (d[i], lower[i]);
    if (std::isfinite (d[i]) && (d[i] > bd || (to_old && d[i] == bd && to_old[i] < best))) {
      bd = d[i];
      best = to_old ? to_old[i] : static_cast<std::int32_t> (i);
    }
  }
  return best;
}

ProtrusionResult
protrusionFunctionOn (const GeodesicGraph& g, const HostGraph& h, std::size_t m, const GeodesicSearch* search)
{
  if (m < 1) throw InvalidArgument ("pcl_multigpu: the protrusion function needs at least one representative");
  const std::size_t n = g.n;
  ProtrusionResult r;
  r.value.assign (n, std::numeric_limits<double>::quiet_NaN ());
  r.region.assign (n, -1);
  std::int32_t start = -1;
  for (std::size_t i = 0; i < n && start < 0; ++i)
    if (g.offsets[i + 1] > g.offsets[i]) start = static_cast<std::int32_t> (i);
  if (start < 0) return r;
  // Farthest-point sampling: the first representative is the point farthest from the start, each next
  // one the point farthest from those chosen.
  std::vector<double> from_start;
  const bool renumbered = distancesFrom (h, search, start, from_start);
  std::int32_t next = farthest (from_start, renumbered ? h.to_old.data () : nullptr);
  std::size_t reachable = 0;
  for (double d : from_start) reachable += std::isfinite (d) ? 1 : 0;
  m = std::min (m, reachable);
  from_start = std::vector<double> ();
  // The sum below needs every representative's whole field, read rounded to float; as many as fit in 1 GB
  // at a time (all of them up to 4M points at m = 60). The first window's are computed as tasks while the
  // sampling goes on, each as soon as its representative is chosen; the sampling itself needs only the
  // points each representative brings closer (lowerToDistances(): about n / k of them at step k).
  const std::size_t window = std::max<std::size_t> (1, std::min (m, static_cast<std::size_t> (1e9 / (sizeof (float) * static_cast<double> (n)))));
  std::vector<std::vector<float>> fields (window);
  auto whole = [&h, search] (std::int32_t source, std::vector<float>& out) { distancesFromInOrder (h, search, source, out); };
  // dmin in h's order for the host searches, in g's for the device fields.
  const bool device_sampling = search && n >= kDeviceSamplingPoints;
  const std::int32_t* dmin_to_old = device_sampling || !h.renumbered ? nullptr : h.to_old.data ();
  auto at = [&] (std::int32_t p) { return static_cast<std::size_t> (device_sampling ? p : h.to_new[static_cast<std::size_t> (p)]); };
  std::vector<double> dmin (n, kInf);
  GeodesicField f; // the regions: the Voronoi cells of the representatives
  PointHeap heap;         // the sampling's host searches
  GeodesicField bounded;  // ... or its device fields
  detail::HostTaskGroup tasks;
  tasks.run ([&] {
    while (r.representatives.size () < m && next >= 0) {
      const std::size_t k = r.representatives.size ();
      r.representatives.push_back (next);
      if (k < window) tasks.spawn ([&whole, &fields, k, next] { whole (next, fields[k]); });
      if (device_sampling) {
        // A device field bounded by the farthest distance so far: no point farther from `next` can get
        // nearer to it than to the representatives before (those beyond are +inf or an upper bound above).
        search->distances (&next, 1, bounded, -1, k == 0 ? kInf : dmin[at (next)]);
        next = farthest (dmin, nullptr, bounded.distance.data ()); // lowered to it and searched in one pass
      } else {
        lowerToDistances (h, static_cast<std::int32_t> (at (next)), dmin, heap);
        next = farthest (dmin, dmin_to_old);
      }
      if (next >= 0 && dmin[at (next)] == 0.0) break; // every point is a representative
    }
    tasks.spawn ([&] { field (h, search, r.representatives.data (), r.representatives.size (), f); });
  });
  // Regions: the Voronoi cells of the representatives; their areas from the one-ring radii.
  r.region = f.source;
  const std::size_t reps = r.representatives.size ();
  r.area.assign (reps, 0.0);
  const std::vector<double> disk = oneRingDiskAreas (g);
  for (std::size_t i = 0; i < n; ++i)
    if (f.source[i] >= 0) r.area[static_cast<std::size_t> (f.source[i])] += disk[i];
  // f_prot(p) ~ sum_i g(p, p_i) area(R_i), summed in the order of the representatives, a window at a time.
  std::vector<double> sum (n, 0.0);
  for (std::size_t k0 = 0; k0 < reps; k0 += window) {
    const std::size_t k1 = std::min (reps, k0 + window);
    if (k0 > 0) detail::hostParallelFor (k1 - k0, [&] (std::size_t k) { whole (r.representatives[k0 + k], fields[k]); });
    detail::hostParallelChunks (n, 4096, [&] (std::size_t i0, std::size_t i1) {
      for (std::size_t i = i0; i < i1; ++i)
        for (std::size_t k = k0; k < k1; ++k) {
          const float d = fields[k - k0][i];
          if (std::isfinite (d)) sum[i] += static_cast<double> (d) * r.area[k];
        }
    });
  }
  double lo = std::numeric_limits<double>::infinity (), hi = -lo;
  for (std::size_t i = 0; i < n; ++i)
    if (r.region[i] >= 0) {
      lo = std::min (lo, sum[i]);
      hi = std::max (hi, sum[i]);
    }
  for (std::size_t i = 0; i < n; ++i)
    if (r.region[i] >= 0) r.value[i] = hi > lo ? (sum[i] - lo) / (hi - lo) : 0.0;
  r.relief = lo > 0 && hi > lo ? (hi - lo) / lo : 0.0;
  return r;
}

} // namespace

ProtrusionResult
protrusionFunction (const GeodesicGraph& g, std::size_t m, const GeodesicSearch* search)
{
  return protrusionFunctionOn (g, HostGraph (g), m, search);
}

std::vector<std::int32_t>
salientPoints (const GeodesicGraph& g, const std::vector<double>& value, double threshold, int rings)
{
  std::vector<std::int32_t> out;
  const std::size_t n = g.n;
  std::vector<std::int32_t> seen (n, -1), frontier, next;
  for (std::size_t i = 0; i < n; ++i) {
    if (!(value[i] >= threshold)) continue;
    // Is i the maximum (ties: the smaller index) within `rings` edges?
    bool top = true;
    frontier.assign (1, static_cast<std::int32_t> (i));
    seen[i] = static_cast<std::int32_t> (i);
    for (int ring = 0; ring < rings && top && !frontier.empty (); ++ring) {
      next.clear ();
      for (std::int32_t u : frontier)
        for (std::int64_t e = g.offsets[static_cast<std::size_t> (u)]; e < g.offsets[static_cast<std::size_t> (u) + 1] && top; ++e) {
          const std::int32_t v = g.nbr[static_cast<std::size_t> (e)];
          if (seen[static_cast<std::size_t> (v)] == static_cast<std::int32_t> (i)) continue;
          seen[static_cast<std::size_t> (v)] = static_cast<std::int32_t> (i);
          const double w = value[static_cast<std::size_t> (v)];
          if (w > value[i] || (w == value[i] && static_cast<std::size_t> (v) < i)) top = false;
          next.push_back (v);
        }
      frontier.swap (next);
    }
    if (top) out.push_back (static_cast<std::int32_t> (i));
  }
  std::sort (out.begin (), out.end (), [&] (std::int32_t a, std::int32_t b) {
    return value[static_cast<std::size_t> (a)] != value[static_cast<std::size_t> (b)] ? value[static_cast<std::size_t> (a)] > value[static_cast<std::size_t> (b)] : a < b;
  });
  return out;
}

namespace {

/** \brief The distances from each of sources[0, m) to every point of `order`: out[a * s + j] (s =
 *  order.size ()), on the search's devices when given, else by host searches, a source a task, each
 *  stopped once its targets are settled (the same values either way, bit for bit). */
void
rowsTo (const HostGraph& h, const GeodesicSearch* search, const std::int32_t* sources, std::size_t m, const std::vector<std::int32_t>& order,
        std::vector<double>& out)
{
  const std::size_t s = order.size ();
  if (search) {
    search->distancesBetween (sources, m, order.data (), s, out);
    return;
  }
  out.assign (m * s, kInf);
  detail::hostParallelFor (m, [&] (std::size_t a) { distancesTo (h, sources[a], order.data (), s, out.data () + a * s); });
}

/** \brief The grouping's landmarks: the first point's row, then two rounds of kGroupingRound rows, then
 *  rounds of 1.4x the rows so far (33, 80, 192, 461, ...), to a budget of max (1 + 2 kGroupingRound,
 *  0.55 s) rows in all (s salient points; the representatives' own rows that a round asks for count, and
 *  are taken even past it, which then ends the rounds). */
constexpr std::size_t kGroupingRound = 16;
/** \brief Below this many salient points the pairwise distances are computed outright. */
constexpr std::size_t kGroupingBoundsMin = 64;

/** \brief Exact rows of some salient points: at[a] a position in the grouping's order (at[0] = 0, the
 *  first point), rows[a * s + j] its distance to order[j]. */
struct LandmarkRows
{
  std::vector<std::size_t> at;
  std::vector<double> rows;
};

/** \brief The grouping decided from bounds on the pairwise distances, without all of them. The greedy rule
 *  needs the mean pairwise distance only against the distances d(r, i) from the representatives, and on
 *  an articulated shape those lie far from factor x mean (13.6% at the top level of the built-in figure at
 *  2M points; 5% at 173k). With the exact rows of a few landmarks k (farthest-point sampled over the
 *  salient points), every pair is bounded by the triangle inequality,
 *      max_k |d(k, i) - d(k, j)|  <=  d(i, j)  <=  min_k d(k, i) + d(k, j),
 *  hence the mean, and each decision of the greedy rule taken with the threshold anywhere in that range
 *  is the decision of the exact rule (a slack of 1e-8 of the threshold and 1e-9 of the longest
 *  distance covers the sums' rounding and the distances', the triangle inequality holding for the
 *  rounded distances only to a few ulps of their lengths; a representative's own row gives its d(r, i)
 *  to the last bit or two: the exact rule may measure the pair from i's side). Rounds of landmarks until
 *  every decision is made, to the budget (max (33, 0.55 s) rows; five of the six sub-parts of the
 *  built-in figure at 2M points, decisions within 0.01-0.2% of the threshold, were decided by 80-461
 *  rows, and where the budget ran out the grouping took about as long as when it stopped at 33 rows: the
 *  rows are kept). False when the budget ran out or the rows did not reach every point: the caller
 *  computes the other pairs, with `lm` = the rows computed here (the first one first); a pair with a
 *  landmark then comes from the landmark's side, the same value as from the other side wherever the path
 *  sums are exact (float lengths summed in double; the review's instrumented fallbacks: no pair
 *  differed). Landmarks after the first are picked in rounds: the points no row reached first, then by
 *  the geodesic distance from those before (the rows computed), lowered by the Euclidean distance to
 *  those picked in the same round (xyz: only to spread a round's picks; it changes no decision). `used`:
 *  the rows computed. */
bool
groupByBounds (const HostGraph& h, const float* xyz, const std::vector<std::int32_t>& order, double factor, const GeodesicSearch* search,
               LandmarkRows& lm, std::vector<std::size_t>& reps, std::size_t& used)
{
  const std::size_t s = order.size ();
  const std::size_t first_rows = 1 + 2 * kGroupingRound, budget = std::max (first_rows, s * 11 / 20);
  // The bounds of pair (i, j), i < j, packed by rows: at(i, j) = i (2s - i - 1) / 2 + j - i - 1.
  const std::size_t pairs = s * (s - 1) / 2;
  auto at = [s] (std::size_t i, std::size_t j) { return i * (2 * s - i - 1) / 2 + (j - i - 1); };
  std::vector<double> lo (pairs, 0.0), hi (pairs, kInf);
  lm.at.clear ();
  lm.rows.clear ();
  std::vector<std::int32_t> slot (s, -1); // a point's row among the landmarks'
  std::vector<double> dm (s, kInf);       // the distance to the nearest landmark
  std::vector<std::size_t> next (1, 0);   // the next round's landmarks (positions in order)
  double longest = 0;                     // the longest finite distance of the rows
  used = 0;
  for (;;) {
    std::vector<std::int32_t> sources;
    for (std::size_t k : next) sources.push_back (order[k]);
    std::vector<double> got;
    rowsTo (h, search, sources.data (), sources.size (), order, got);
    for (std::size_t a = 0; a < next.size (); ++a) {
      slot[next[a]] = static_cast<std::int32_t> (lm.at.size ());
      lm.at.push_back (next[a]);
    }
    lm.rows.insert (lm.rows.end (), got.begin (), got.end ());
    used += next.size ();
    // The bounds with the new rows (a pair across components: |finite - inf| = inf below, inf + x above; two
    // infinities change neither: the comparisons are false for NaN), 16 of the pairs' rows a task.
    detail::hostParallelFor ((s + 14) / 16, [&] (std::size_t block) {
      for (std::size_t i = 16 * block; i < std::min (s - 1, 16 * block + 16); ++i) {
        double* l = lo.data () + at (i, i + 1);
        double* u = hi.data () + at (i, i + 1);
        for (std::size_t a = 0; a < next.size (); ++a) {
          const double* r = got.data () + a * s;
          const double ri = r[i];
          for (std::size_t j = i + 1; j < s; ++j) {
            const double dl = std::abs (ri - r[j]), du = ri + r[j];
            l[j - i - 1] = dl > l[j - i - 1] ? dl : l[j - i - 1];
            u[j - i - 1] = du < u[j - i - 1] ? du : u[j - i - 1];
          }
        }
      }
    });
    for (std::size_t a = 0; a < next.size (); ++a)
      for (std::size_t j = 0; j < s; ++j) {
        const double v = got[a * s + j];
        dm[j] = std::min (dm[j], v);
        if (std::isfinite (v)) longest = std::max (longest, v);
      }
    next.clear ();
    bool covered = true; // every point reached by a landmark: a pair is finite exactly where its lower bound is
    for (double v : dm) covered = covered && std::isfinite (v);
    if (covered) {
      double sum_lo = 0, sum_hi = 0;
      std::size_t finite = 0;
      for (std::size_t q = 0; q < pairs; ++q)
        if (std::isfinite (lo[q])) {
          sum_lo += lo[q];
          sum_hi += hi[q];
          ++finite;
        }
      if (finite == 0) return false;
      const double t_lo = factor * (sum_lo / static_cast<double> (finite) * (1 - 1e-8) - 1e-9 * longest);
      const double t_hi = factor * (sum_hi / static_cast<double> (finite) * (1 + 1e-8) + 1e-9 * longest);
      auto row = [&] (std::size_t r, std::size_t i) { return lm.rows[static_cast<std::size_t> (slot[r]) * s + i]; };
      // The greedy rule with the threshold in [t_lo, t_hi]: stopped at the first decision that it leaves open.
      reps.clear ();
      bool open = false;
      std::vector<std::size_t> ask; // representatives whose rows would decide the open decision
      for (std::size_t i = 0; i < s && !open; ++i) {
        bool joined = false, maybe = false;
        ask.clear ();
        for (std::size_t r : reps) {
          const double vlo = slot[r] >= 0 ? row (r, i) : lo[at (r, i)];
          const double vhi = slot[r] >= 0 ? vlo : hi[at (r, i)];
          if (vhi < t_lo) {
            joined = true;
            break;
          }
          if (vlo < t_hi) {
            maybe = true;
            if (slot[r] < 0) ask.push_back (r); // its own row decides it, unless the threshold's range does not
          }
        }
        if (joined) continue;
        if (maybe) open = true;
        else reps.push_back (i);
      }
      if (!open) return true;
      if (used >= first_rows)
        detail::trace ("segmentation: %zu salient points, %zu rows: the threshold within %.3g%% (%zu rows at most)", s, used,
                       100 * (t_hi - t_lo) / (t_hi + t_lo), budget);
      next = ask;
    }
    if (used >= budget) return false;
    // The next round: the representatives it asked for (distinct, as the representatives are), then the
    // farthest points from the landmarks, each pick lowering its neighbours' claims by their Euclidean
    // distance to it.
    std::vector<double> claim (dm);
    auto pick = [&] (std::size_t k) {
      const float* p = xyz + 3 * static_cast<std::size_t> (order[k]);
      for (std::size_t j = 0; j < s; ++j) {
        const float* q = xyz + 3 * static_cast<std::size_t> (order[j]);
        const double dx = static_cast<double> (p[0]) - q[0], dy = static_cast<double> (p[1]) - q[1], dz = static_cast<double> (p[2]) - q[2];
        claim[j] = std::min (claim[j], std::sqrt (dx * dx + dy * dy + dz * dz));
      }
      claim[k] = -1;
    };
    for (std::size_t k : next) pick (k);
    // Rounds of kGroupingRound to 33 rows, then of 1.4x the rows so far, to the budget.
    const std::size_t grow = used < first_rows ? std::min (kGroupingRound, first_rows - used)
                                               : static_cast<std::size_t> (std::ceil (1.4 * static_cast<double> (used)));
    const std::size_t round = std::min (budget - used, grow);
    while (next.size () < round) {
      // The points no row reached first (another component), then the largest claims.
      std::size_t best = s;
      auto before = [&] (std::size_t a, std::size_t b) {
        const bool ua = !std::isfinite (dm[a]), ub = !std::isfinite (dm[b]);
        return ua != ub ? ua : claim[a] > claim[b];
      };
      for (std::size_t j = 0; j < s; ++j)
        if (slot[j] < 0 && claim[j] >= 0 && (best == s || before (j, best))) best = j;
      if (best == s) break;
      next.push_back (best);
      pick (best);
    }
    if (next.empty ()) return false;
  }
}

std::vector<std::int32_t>
groupSalientPointsOn (const HostGraph& h, const std::vector<double>& value, const std::vector<std::int32_t>& salient, double factor,
                      const GeodesicSearch* search, const float* xyz, SalientGrouping* stats)
{
  std::vector<std::int32_t> order (salient);
  std::sort (order.begin (), order.end (), [&] (std::int32_t a, std::int32_t b) {
    return value[static_cast<std::size_t> (a)] != value[static_cast<std::size_t> (b)] ? value[static_cast<std::size_t> (a)] > value[static_cast<std::size_t> (b)] : a < b;
  });
  const std::size_t s = order.size ();
  if (stats) *stats = SalientGrouping ();
  if (s < 2) return order;
  LandmarkRows lm; // rows computed outright (the bounds' landmarks, else the first point's)
  // PCL_MULTIGPU_SALIENT_BOUNDS=0: every pair computed (for A/B timings; the same representatives).
  static const bool bounds = detail::envNumber ("PCL_MULTIGPU_SALIENT_BOUNDS", 1) != 0;
  if (bounds && xyz && s >= kGroupingBoundsMin) {
    std::vector<std::size_t> reps;
    std::size_t used = 0;
    const bool decided = groupByBounds (h, xyz, order, factor, search, lm, reps, used);
    if (stats) {
      stats->landmarks = used;
      stats->by_bounds = decided;
    }
    if (decided) {
      std::vector<std::int32_t> out;
      for (std::size_t r : reps) out.push_back (order[r]);
      return out;
    }
  }
  // Pairwise geodesic distances: the rows computed already (the first point's at least; a pair of two
  // such points from the earlier's row), then the other points' rows in an order of their own, by
  // decreasing distance from the first point: each row wants only the points after it in that order,
  // which gather ever closer to the first one, so its search stops sooner (the host's searches of the
  // sub-parts of the built-in figure settled 2-3x fewer points than in value order; the distances are
  // the same to the last bit or two, d(a, b) and d(b, a) rounding apart, and each pair is computed from
  // the same side on the host and the devices). With a search, on its devices from any thread (not only
  // onDevice()'s: one call keeps a device busy with hundreds of searches at once, where the host runs a
  // row a thread), all rows in one call (GeodesicSearch::distancesBetween, upper: a block a source, each
  // stopped once its points are final: a whole field's values, bit for bit); without, on the host, a
  // search a row, stopped once its points are settled.
  if (lm.at.empty ()) {
    lm.at.assign (1, 0);
    rowsTo (h, search, order.data (), 1, order, lm.rows);
  }
  std::vector<double> d (s * s, kInf);
  for (std::size_t i = 0; i < s; ++i) d[i * s + i] = 0.0;
  std::vector<char> done (s, 0); // the points with a row
  for (std::size_t a = lm.at.size (); a-- > 0;) {
    const std::size_t k = lm.at[a];
    done[k] = 1;
    for (std::size_t j = 0; j < s; ++j)
      if (j != k) d[k * s + j] = d[j * s + k] = lm.rows[a * s + j];
  }
  std::vector<std::size_t> rank; // positions in `order` of the other rows (d[j]: the first point's row)
  for (std::size_t j = 0; j < s; ++j)
    if (!done[j]) rank.push_back (j);
  std::sort (rank.begin (), rank.end (), [&] (std::size_t a, std::size_t b) { return d[a] != d[b] ? d[a] > d[b] : a < b; });
  const std::size_t r = rank.size (); // rows (and targets) among the ranked points
  std::vector<std::int32_t> ranked (r);
  for (std::size_t j = 0; j < r; ++j) ranked[j] = order[rank[j]];
  auto keep = [&] (std::size_t a, std::size_t b, double v) { d[rank[a] * s + rank[b]] = d[rank[b] * s + rank[a]] = v; };
  // PCL_MULTIGPU_SALIENT_FULL_ROWS=1: every device row waits for all the points (for A/B timings).
  static const bool full_rows = detail::envNumber ("PCL_MULTIGPU_SALIENT_FULL_ROWS", 0) != 0;
  if (r >= 2) {
    if (search) {
      std::vector<double> all;
      search->distancesBetween (ranked.data (), r - 1, ranked.data (), r, all, !full_rows);
      for (std::size_t a = 0; a + 1 < r; ++a)
        for (std::size_t b = a + 1; b < r; ++b) keep (a, b, all[a * r + b]);
    } else {
      detail::hostParallelFor (r - 1, [&] (std::size_t a) {
        std::vector<double> row (r - a - 1);
        distancesTo (h, ranked[a], ranked.data () + a + 1, r - a - 1, row.data ());
        for (std::size_t b = a + 1; b < r; ++b) keep (a, b, row[b - a - 1]);
      });
    }
  }
  double sum = 0;
  std::size_t pairs = 0;
  for (std::size_t i = 0; i < s; ++i)
    for (std::size_t j = i + 1; j < s; ++j)
      if (std::isfinite (d[i * s + j])) {
        sum += d[i * s + j];
        ++pairs;
      }
  const double mean = pairs ? sum / static_cast<double> (pairs) : 0.0;
  std::vector<std::size_t> reps;
  for (std::size_t i = 0; i < s; ++i) {
    bool joined = false;
    for (std::size_t r : reps)
      if (d[r * s + i] < factor * mean) {
        joined = true;
        break;
      }
    if (!joined) reps.push_back (i);
  }
  std::vector<std::int32_t> out;
  for (std::size_t r : reps) out.push_back (order[r]);
  return out;
}

} // namespace

std::vector<std::int32_t>
groupSalientPoints (const GeodesicGraph& g, const std::vector<double>& value, const std::vector<std::int32_t>& salient, double factor,
                    const GeodesicSearch* search, const float* xyz, SalientGrouping* stats)
{
  return groupSalientPointsOn (HostGraph (g), value, salient, factor, search, xyz, stats);
}

std::vector<std::uint8_t>
coreRegion (const GeodesicGraph& g, const float* xyz, const std::vector<double>& value, const std::vector<std::int32_t>& reps, double fraction)
{
  const std::size_t n = g.n;
  std::vector<std::uint8_t> core (n, 0);
  if (!(fraction > 0.0)) return core;
  // The points on the paths between every pair of representatives (counted once).
  std::vector<std::uint8_t> on_path (n, 0);
  std::size_t path_points = 0;
  for (std::size_t a = 0; a < reps.size (); ++a)
    for (std::size_t b = a + 1; b < reps.size (); ++b) {
      double len = 0;
      for (std::int32_t v : shortestPathAStar (g, xyz, reps[a], reps[b], len))
        if (!on_path[static_cast<std::size_t> (v)]) {
          on_path[static_cast<std::size_t> (v)] = 1;
          ++path_points;
        }
    }
  std::int32_t seed = -1;
  for (std::size_t i = 0; i < n; ++i)
    if (std::isfinite (value[i]) && (seed < 0 || value[i] < value[static_cast<std::size_t> (seed)])) seed = static_cast<std::int32_t> (i);
  if (seed < 0) return core;
  const std::size_t goal = static_cast<std::size_t> (std::ceil (std::min (1.0, fraction) * static_cast<double> (path_points)));
  using Item = std::pair<double, std::int32_t>;
  std::priority_queue<Item, std::vector<Item>, std::greater<Item>> front;
  std::vector<std::uint8_t> queued (n, 0);
  front.emplace (value[static_cast<std::size_t> (seed)], seed);
  queued[static_cast<std::size_t> (seed)] = 1;
  std::size_t covered = 0;
  while (!front.empty () && covered < goal) {
    const std::int32_t u = front.top ().second;
    front.pop ();
    core[static_cast<std::size_t> (u)] = 1;
    covered += on_path[static_cast<std::size_t> (u)];
    for (std::int64_t e = g.offsets[static_cast<std::size_t> (u)]; e < g.offsets[static_cast<std::size_t> (u) + 1]; ++e) {
      const std::size_t v = static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]);
      if (queued[v] || !std::isfinite (value[v])) continue;
      queued[v] = 1;
      front.emplace (value[v], static_cast<std::int32_t> (v));
    }
  }
  return core;
}

namespace {

std::vector<std::int32_t>
protrusionLabelsOn (const GeodesicGraph& g, const HostGraph& h, const std::vector<std::int32_t>& reps, double jump,
                    const std::vector<std::uint8_t>* core, ProtrusionCut rule, const GeodesicSearch* search)
{
  const std::size_t n = g.n;
  std::vector<std::int32_t> label (n, -1);
  if (reps.empty ()) { // no protrusions: every connected point is the core
    for (std::size_t i = 0; i < n; ++i)
      if (g.offsets[i + 1] > g.offsets[i]) label[i] = 0;
    return label;
  }
  const double band = g.length.empty () ? 1.0 : 2.0 * meanEdgeLength (g);
  const std::vector<double> disk = oneRingDiskAreas (g);
  // Every representative's whole field (its bands) and the cells, as concurrent tasks; each gives the
  // distance below which its cell is the protrusion.
  GeodesicField all;
  std::vector<double> limit (reps.size (), 0.0);
  detail::HostTaskGroup tasks;
  tasks.run ([&] {
    tasks.spawn ([&] { field (h, search, reps.data (), reps.size (), all); });
    for (std::size_t r = 0; r < reps.size (); ++r)
      tasks.spawn ([&, r] {
        std::vector<double> dist;
        const std::int32_t* at = distancesFrom (h, search, reps[r], dist) ? h.to_new.data () : nullptr;
        std::vector<double> area;
        double to_core = std::numeric_limits<double>::infinity ();
        for (std::size_t i = 0; i < n; ++i) { // in g's order (the bands' sums)
          const double di = dist[at ? static_cast<std::size_t> (at[i]) : i];
          if (!std::isfinite (di)) continue;
          const std::size_t b = static_cast<std::size_t> (di / band);
          if (b >= area.size ()) area.resize (b + 1, 0.0);
          area[b] += disk[i];
          if (core && (*core)[i]) to_core = std::min (to_core, di);
        }
        // Bands up to the core (all of them without one).
        const std::size_t last = std::isfinite (to_core) ? std::min (area.size (), static_cast<std::size_t> (to_core / band) + 1) : area.size ();
        // Candidate cuts: bands (from the third: the first ones grow over the tip's cap) whose area exceeds
        // jump x the median of the bands before it, each moved back to where its rise began (the first band
        // of it above 1.25 x that median). The rule picks one of them (see ProtrusionCut).
        std::size_t cut = last;
        double best = 0.0;
        for (std::size_t b = 3; b < last; ++b) {
          std::vector<double> prev (area.begin () + 1, area.begin () + static_cast<std::ptrdiff_t> (b));
          std::nth_element (prev.begin (), prev.begin () + static_cast<std::ptrdiff_t> (prev.size () / 2), prev.end ());
          const double plateau = prev[prev.size () / 2];
          const double ratio = area[b] / plateau;
          if (!(ratio > jump) || (rule == ProtrusionCut::kLargestJump && ratio <= best)) continue;
          best = ratio;
          cut = b;
          while (cut > 3 && area[cut - 1] > 1.25 * plateau) --cut;
          if (rule == ProtrusionCut::kFirstJump) break;
        }
        limit[r] = static_cast<double> (cut) * band;
      });
  });
  // Protrusion r: the points of its cell nearer to it than its limit. On its cell a representative's own
  // distance is the cells' field's: that field's distance at a point is the fold along its predecessors
  // back to its source, so at least the source's own distance, and at most it, being the minimum over all
  // sources.
  for (std::size_t i = 0; i < n; ++i) {
    const std::int32_t r = all.source[i];
    if (r < 0) continue;
    label[i] = all.distance[i] < limit[static_cast<std::size_t> (r)] && !(core && (*core)[i]) ? 1 + r : 0;
  }
  return label;
}

} // namespace

std::vector<std::int32_t>
protrusionLabels (const GeodesicGraph& g, const std::vector<std::int32_t>& reps, double jump, const std::vector<std::uint8_t>* core,
                  ProtrusionCut rule, const GeodesicSearch* search)
{
  if (reps.empty ()) return protrusionLabelsOn (g, HostGraph (GeodesicGraph ()), reps, jump, core, rule, search); // no fields
  return protrusionLabelsOn (g, HostGraph (g), reps, jump, core, rule, search);
}

GeodesicGraph
inducedSubgraph (const GeodesicGraph& g, const std::vector<std::int32_t>& points)
{
  // The rows counted, then filled, in parallel (hostParallelChunks: the deeper level builds its parts'
  // graphs inside tasks; serial, with a buffer allocated a row for the sort, this was ~0.1-0.2 s of the
  // 712k-point part's critical path at 2M points). With `points` ascending (the segmenter's parts) the
  // local numbering is monotone and every row stays ascending as it is copied; otherwise each row is sorted.
  GeodesicGraph sub;
  sub.n = points.size ();
  std::vector<std::int32_t> local (g.n, -1);
  bool ascending = true;
  for (std::size_t i = 0; i < points.size (); ++i) {
    local[static_cast<std::size_t> (points[i])] = static_cast<std::int32_t> (i);
    ascending = ascending && (i == 0 || points[i - 1] < points[i]);
  }
  const bool lengths = !g.length.empty ();
  sub.offsets.assign (sub.n + 1, 0);
  detail::hostParallelChunks (sub.n, 4096, [&] (std::size_t i0, std::size_t i1) {
    for (std::size_t i = i0; i < i1; ++i) {
      const std::size_t u = static_cast<std::size_t> (points[i]);
      std::int64_t c = 0;
      for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e) c += local[static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)])] >= 0 ? 1 : 0;
      sub.offsets[i + 1] = c;
    }
  });
  for (std::size_t i = 0; i < sub.n; ++i) sub.offsets[i + 1] += sub.offsets[i];
  sub.nbr.resize (static_cast<std::size_t> (sub.offsets[sub.n]));
  if (lengths) sub.length.resize (sub.nbr.size ());
  detail::hostParallelChunks (sub.n, 4096, [&] (std::size_t i0, std::size_t i1) {
    thread_local std::vector<std::pair<std::int32_t, float>> row;
    for (std::size_t i = i0; i < i1; ++i) {
      const std::size_t u = static_cast<std::size_t> (points[i]);
      std::size_t o = static_cast<std::size_t> (sub.offsets[i]);
      const std::size_t b = o;
      bool in_order = ascending; // a row of g out of order (against GeodesicGraph's contract) is sorted too
      for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e) {
        const std::int32_t v = local[static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)])];
        if (v < 0) continue;
        in_order = in_order && (o == b || sub.nbr[o - 1] < v);
        sub.nbr[o] = v;
        if (lengths) sub.length[o] = g.length[static_cast<std::size_t> (e)];
        ++o;
      }
      if (in_order) continue;
      // Keep each row ascending (the graph's contract): the local numbering follows `points`' order.
      row.clear ();
      for (std::size_t j = b; j < o; ++j) row.emplace_back (sub.nbr[j], lengths ? sub.length[j] : 0.f);
      std::sort (row.begin (), row.end ());
      for (std::size_t j = b; j < o; ++j) {
        sub.nbr[j] = row[j - b].first;
        if (lengths) sub.length[j] = row[j - b].second;
      }
    }
  });
  return sub;
}

namespace {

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

std::vector<PartBoundary>
partBoundariesIn (const GeodesicGraph& g, const BoundaryContext& ctx, const std::vector<double>& curvature,
                  const std::vector<std::int32_t>& labels, double reach_factor, int bands, std::int32_t only, BoundaryScratchPool& pool,
                  const ProtrusionParams* merge = nullptr)
{
  const std::size_t n = g.n;
  std::int32_t parts = 0;
  for (std::int32_t l : labels) parts = std::max (parts, l + 1);
  const std::vector<double>& disk = ctx.disk;
  const double band = ctx.band;
  const double K0 = ctx.K0;
  std::vector<double> part_area (static_cast<std::size_t> (parts), 0.0);
  std::vector<std::size_t> part_points (static_cast<std::size_t> (parts), 0);
  for (std::size_t i = 0; i < n; ++i)
    if (labels[i] >= 0) {
      part_area[static_cast<std::size_t> (labels[i])] += disk[i];
      ++part_points[static_cast<std::size_t> (labels[i])];
    }
  // The adjacent pairs, in ascending order (a < b), each with its boundary points (ascending): every
  // point of either side with a neighbour on the other (the graph is symmetric). With `only`, from that
  // part's points alone: each of its edges into another part gives both ends.
  std::map<std::pair<std::int32_t, std::int32_t>, std::vector<std::int32_t>> touch;
  for (std::size_t u = 0; u < n; ++u) {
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
  // Each pair's measures on its own (a task a pair; the same values whatever the threads).
  std::vector<const std::pair<const std::pair<std::int32_t, std::int32_t>, std::vector<std::int32_t>>*> pairs;
  for (const auto& kv : touch) pairs.push_back (&kv);
  std::vector<PartBoundary> out (pairs.size ());
  if (pool.size () < static_cast<std::size_t> (omp_get_max_threads ())) pool.resize (static_cast<std::size_t> (omp_get_max_threads ()));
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
        ksum += curvature[static_cast<std::size_t> (u)] / K0;
        ++kn;
      }
    pb.curvature = kn ? ksum / static_cast<double> (kn) : 0.0;
    // For the merge step (merge set), the pairs it can never join are not measured to the end (widening
    // +inf): a concave boundary (curvature at or below merge_curvature), no bands at all; a side widening
    // to merge_widening, the search stopped there.
    if (merge && !(pb.curvature > merge->merge_curvature)) {
      pb.widening = pb.widening_small = kInf;
      out[q] = std::move (pb);
      return;
    }
    // Bands of width `band` from the boundary into each side (distances within the side). The sides are
    // searched apart: an edge is followed only within a side, so each side's distances, and the order of
    // its pops (ascending distance, ties by point), are those of one search over both sides, and so are its
    // band sums. First each side's first band (d < band), which fixes the perimeter and from it the reach;
    // then each side to the reach, a task a side (the largest pairs have two large sides: 100k-280k points
    // each at 2M points). The merge step's stop (a band beyond the first at merge_widening x the
    // perimeter: the pair's widening, the largest such ratio, is at least that) ends either side's search
    // and makes the pair's widening +inf, as it did the search over both.
    pb.bands_a.assign (static_cast<std::size_t> (bands), 0.0);
    pb.bands_b.assign (static_cast<std::size_t> (bands), 0.0);
    auto scratch = [&] (std::unique_ptr<BoundaryScratch>& own) -> BoundaryScratch& {
      const std::size_t thread = static_cast<std::size_t> (omp_get_thread_num ());
      std::unique_ptr<BoundaryScratch>& mine = thread < pool.size () ? pool[thread] : own;
      if (!mine) mine = std::make_unique<BoundaryScratch> ();
      if (mine->dist.size () != n) mine->dist.assign (n, kInf);
      return *mine;
    };
    // One side's search (label `side`) from its boundary points: the first band only (first: returns
    // whether any point lies beyond it), or to `reach` (returns whether the merge step's stop came).
    auto sideSearch = [&] (std::int32_t side, bool first, double reach, std::vector<double>& out_bands) {
      std::unique_ptr<BoundaryScratch> own;
      BoundaryScratch& sc = scratch (own);
      std::vector<double>& dist = sc.dist;
      std::vector<std::int32_t>& touched = sc.touched;
      PointHeapT<true>& heap = sc.heap;
      heap.reset (dist.data (), n); // ties by point: the order of a heap of (distance, point) pairs
      auto release = [&] { // the scratch as it was found: the heap empty, +inf everywhere
        heap.clear ();
        for (std::int32_t v : touched) dist[static_cast<std::size_t> (v)] = kInf;
        touched.clear ();
      };
      for (std::int32_t u : kv.second)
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
        if (!first && merge && j >= 1 && pb.perimeter > 0 && out_bands[j] / pb.perimeter >= merge->merge_widening) {
          result = true;
          break;
        }
        for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e) {
          const std::size_t v = static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]);
          if (labels[v] != side) continue;
          const double d = du + (g.length.empty () ? 1.0 : g.length[static_cast<std::size_t> (e)]);
          if (d >= band * bands || !(d < dist[v])) continue;
          if (dist[v] == kInf) touched.push_back (static_cast<std::int32_t> (v));
          dist[v] = d;
          heap.update (static_cast<std::int32_t> (v));
        }
      }
      release ();
      return result;
    };
    // The first bands (d < band < 2 band, the reach before the perimeter is known).
    const bool beyond_a = sideSearch (pb.a, true, 2.0 * band, pb.bands_a);
    const bool beyond_b = sideSearch (pb.b, true, 2.0 * band, pb.bands_b);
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
        stop[s] = sideSearch (s == 0 ? pb.a : pb.b, false, reach, side);
      });
      if (stop[0] || stop[1]) {
        pb.widening = pb.widening_small = kInf;
        out[q] = std::move (pb);
        return;
      }
    }
    const double radius = pb.perimeter / (2.0 * M_PI);
    pb.curvature_scaled = pb.curvature * K0 * radius * radius;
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

namespace {

ProtrusionSegments
segmentLevels (const GeodesicGraph& g, const float* xyz, const ProtrusionParams& prm, const DevicePool::Ptr& pool,
               const std::vector<std::int32_t>* order = nullptr)
{
  ProtrusionSegments out;
  // The fields on the devices when they are GPUs and the graph is large enough to gain by it
  // (kDeviceMinPoints; g is only borrowed: the search does not own it).
  std::unique_ptr<GeodesicSearch> device_search;
  if (pool && pool->allCuda () && g.n >= kDeviceMinPoints)
    device_search.reset (new GeodesicSearch (pool, std::shared_ptr<const GeodesicGraph> (std::shared_ptr<const GeodesicGraph> (), &g)));
  const GeodesicSearch* search = device_search.get ();
  using Clock = std::chrono::steady_clock;
  auto since = [] (Clock::time_point t) { return std::chrono::duration<double, std::milli> (Clock::now () - t).count (); };
  auto t = Clock::now ();
  // The host searches' graph, shared by every step's fields (counted in the function's time).
  const HostGraph h (g, order);
  out.ms.renumber = since (t);
  const ProtrusionResult pr = protrusionFunctionOn (g, h, prm.representatives, search);
  out.value = pr.value;
  out.relief = pr.relief;
  out.ms.function = since (t);
  t = Clock::now ();
  // A shape whose farthest points stand out little (a blob, a sphere) has no protrusions: one part.
  std::size_t salient_count = 0;
  SalientGrouping grouping;
  if (pr.relief >= prm.min_relief) {
    const std::vector<std::int32_t> salient = salientPoints (g, pr.value, prm.threshold, prm.rings);
    salient_count = salient.size ();
    out.representatives = groupSalientPointsOn (h, pr.value, salient, prm.group, search, xyz, &grouping);
  }
  out.ms.salient = since (t);
  if (prm.core_fraction > 0) {
    t = Clock::now ();
    const std::vector<std::uint8_t> core = coreRegion (g, xyz, pr.value, out.representatives, prm.core_fraction);
    out.ms.core = since (t);
    t = Clock::now ();
    out.labels = protrusionLabelsOn (g, h, out.representatives, prm.jump, &core, prm.rule, search);
  } else {
    t = Clock::now ();
    out.labels = protrusionLabelsOn (g, h, out.representatives, prm.jump, nullptr, prm.rule, search);
  }
  if (out.representatives.empty ()) // one part: the main piece (the function's support), the rest unreachable
    for (std::size_t i = 0; i < g.n; ++i) out.labels[i] = pr.region[i] >= 0 ? 0 : -1;
  out.ms.cut = since (t);
  t = Clock::now ();
  if (prm.refine) refineProtrusionBoundaries (g, jetGaussianCurvature (g, xyz, 30, order), out.labels);
  out.ms.refine = since (t);
  const auto t_deeper = Clock::now ();
  detail::trace ("segmentation: %zu points (%d level(s) from here): relief %.3f, %zu salient points (%zu landmarks, %s), %zu protrusions; "
                 "function %.1f, salient %.1f, core %.1f, cut %.1f, refine %.1f ms%s",
                 g.n, prm.levels, pr.relief, salient_count, grouping.landmarks, grouping.by_bounds ? "bounds" : "every pair",
                 out.representatives.size (), out.ms.function, out.ms.salient, out.ms.core, out.ms.cut, out.ms.refine,
                 search ? " (device fields)" : "");
  if (prm.levels <= 1) return out;
  // The hierarchical extension: each part segmented again on its own graph.
  ProtrusionParams inner = prm;
  inner.levels = prm.levels - 1;
  // A part is cut again only at a clear neck (see ProtrusionParams::deeper_jump).
  if (prm.deeper_jump > 0) inner.jump = prm.deeper_jump;
  if (prm.deeper_group > 0) inner.group = prm.deeper_group;
  const std::int32_t parts = 1 + static_cast<std::int32_t> (out.representatives.size ());
  // The parts at once, each a task (their own steps' tasks share the threads); then numbered in order.
  std::vector<std::vector<std::int32_t>> members (static_cast<std::size_t> (parts));
  for (std::size_t i = 0; i < g.n; ++i)
    if (out.labels[i] >= 0) members[static_cast<std::size_t> (out.labels[i])].push_back (static_cast<std::int32_t> (i));
  std::vector<ProtrusionSegments> sub_out (static_cast<std::size_t> (parts));
  detail::HostTaskGroup tasks;
  tasks.run ([&] {
    for (std::size_t p = 0; p < members.size (); ++p) {
      if (members[p].size () < std::max<std::size_t> (prm.min_part, 8)) continue;
      tasks.spawn ([&, p] {
        const std::vector<std::int32_t>& mem = members[p];
        const GeodesicGraph sub = inducedSubgraph (g, mem);
        std::vector<float> sub_xyz (3 * mem.size ());
        for (std::size_t i = 0; i < mem.size (); ++i)
          for (int a = 0; a < 3; ++a) sub_xyz[3 * i + a] = xyz[3 * static_cast<std::size_t> (mem[i]) + a];
        // One breadth-first order for the part's host graph and its jet fits (each made its own before).
        std::vector<std::int32_t> sub_order;
        if (sub.n >= kRenumberMinPoints || inner.refine) sub_order = breadthFirstOrder (sub);
        sub_out[p] = segmentLevels (sub, sub_xyz.data (), inner, pool, sub_order.empty () ? nullptr : &sub_order);
      });
    }
  });
  std::int32_t next = parts;
  for (std::size_t p = 0; p < members.size (); ++p) {
    const std::vector<std::int32_t>& mem = members[p];
    const ProtrusionSegments& s = sub_out[p];
    if (s.labels.empty ()) continue; // not segmented again
    std::int32_t sub_parts = 0;
    for (std::int32_t l : s.labels) sub_parts = std::max (sub_parts, l);
    for (std::int32_t q = 1; q <= sub_parts; ++q) {
      std::size_t count = 0;
      for (std::size_t i = 0; i < mem.size (); ++i) count += s.labels[i] == q ? 1 : 0;
      // Too small to be a part of its own (a tip's cap, a bump): under min_part / 4 points or a 25th of the part.
      if (count < std::max<std::size_t> ({prm.min_part / 4, mem.size () / 25, 8})) continue;
      for (std::size_t i = 0; i < mem.size (); ++i)
        if (s.labels[i] == q) out.labels[static_cast<std::size_t> (mem[i])] = next;
      out.representatives.push_back (mem[static_cast<std::size_t> (s.representatives[static_cast<std::size_t> (q - 1)])]);
      ++next;
    }
  }
  out.ms.deeper = since (t_deeper);
  return out;
}

} // namespace

ProtrusionSegments
segmentProtrusions (const GeodesicGraph& g, const float* xyz, const ProtrusionParams& prm, const DevicePool::Ptr& pool)
{
  // One breadth-first order for the whole graph's steps: the host searches' renumbering, the cut's and the
  // merge step's jet fits (a serial pass over the graph, 0.2-0.25 s at 1.8M points, once instead of three
  // times).
  const auto t_order = std::chrono::steady_clock::now ();
  std::vector<std::int32_t> order;
  if (g.n >= kRenumberMinPoints || prm.refine || prm.merge_widening > 0) order = breadthFirstOrder (g);
  const double order_ms = std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t_order).count ();
  detail::trace ("segmentation: the breadth-first order %.1f ms (in the first level's function and renumbering times)", order_ms);
  ProtrusionSegments out = segmentLevels (g, xyz, prm, pool, order.empty () ? nullptr : &order);
  out.ms.renumber += order_ms; // counted where the renumbering's was (in the function's time)
  out.ms.function += order_ms;
  if (prm.merge_widening > 0 && out.representatives.size () > 0) {
    const auto t = std::chrono::steady_clock::now ();
    const std::vector<double> K = jetGaussianCurvature (g, xyz, prm.merge_jet, &order);
    detail::trace ("segmentation: the merge step's curvature %.1f ms", std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t).count ());
    mergeFlatBoundaries (g, K, prm, out.labels, out.representatives);
    out.ms.merge = std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t).count ();
  }
  if (detail::traceOn ()) { // FNV-1a over the labels: the same figure on two backends, or two builds, compared in one line
    std::uint64_t h = 1469598103934665603ull;
    for (std::int32_t l : out.labels) h = (h ^ static_cast<std::uint32_t> (l)) * 1099511628211ull;
    detail::trace ("segmentation: %zu labels, digest %016llx", out.labels.size (), static_cast<unsigned long long> (h));
  }
  return out;
}

double
randIndex (const std::vector<std::int32_t>& a, const std::vector<std::int32_t>& b)
{
  // From the contingency table: agreeing pairs = C(n,2) + 2 sum_ij C(n_ij,2) - sum_i C(a_i,2) - sum_j C(b_j,2).
  std::map<std::pair<std::int32_t, std::int32_t>, double> nij;
  std::map<std::int32_t, double> ai, bj;
  double n = 0;
  for (std::size_t i = 0; i < std::min (a.size (), b.size ()); ++i) {
    if (a[i] < 0 || b[i] < 0) continue;
    nij[{a[i], b[i]}] += 1;
    ai[a[i]] += 1;
    bj[b[i]] += 1;
    n += 1;
  }
  if (n < 2) return 1.0;
  auto c2 = [] (double x) { return 0.5 * x * (x - 1); };
  double s_ij = 0, s_a = 0, s_b = 0;
  for (const auto& kv : nij) s_ij += c2 (kv.second);
  for (const auto& kv : ai) s_a += c2 (kv.second);
  for (const auto& kv : bj) s_b += c2 (kv.second);
  return (c2 (n) + 2 * s_ij - s_a - s_b) / c2 (n);
}

ConsistencyError
consistencyError (const std::vector<std::int32_t>& a, const std::vector<std::int32_t>& b)
{
  std::map<std::pair<std::int32_t, std::int32_t>, double> nij;
  std::map<std::int32_t, double> ai, bj;
  double n = 0;
  const std::size_t m = std::min (a.size (), b.size ());
  for (std::size_t i = 0; i < m; ++i) {
    if (a[i] < 0 || b[i] < 0) continue;
    nij[{a[i], b[i]}] += 1;
    ai[a[i]] += 1;
    bj[b[i]] += 1;
    n += 1;
  }
  ConsistencyError out;
  if (n == 0) return out;
  // Every point of cell (i, j) of the contingency table has the same two errors.
  double e12 = 0, e21 = 0, local = 0;
  for (const auto& kv : nij) {
    const double c = kv.second, ea = (ai[kv.first.first] - c) / ai[kv.first.first], eb = (bj[kv.first.second] - c) / bj[kv.first.second];
    e12 += c * ea;
    e21 += c * eb;
    local += c * std::min (ea, eb);
  }
  out.gce = std::min (e12, e21) / n;
  out.lce = local / n;
  return out;
}

} // namespace multigpu
} // namespace pcl
