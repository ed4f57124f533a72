// Steps (ii) and (iii) of the segmentation: the salient points and their grouping into protrusions
// (protrusion.h). The grouping's rule needs the mean pairwise geodesic distance of the salient points;
// groupByBounds() decides it from a few landmarks' rows where it can, else every pair is computed.
#include <algorithm>
#include <cmath>
#include <vector>

#include "pcl_multigpu/runtime/host_parallel.h"
#include "pcl_multigpu/runtime/trace.h"
#include "pcl_multigpu/segmentation/host_search.h"
#include "pcl_multigpu/segmentation/protrusion.h"
#include "pcl_multigpu/segmentation/steps.h"

namespace pcl {
namespace multigpu {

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

namespace segmentation {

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

/** \brief What groupByBounds() knows of the pairwise distances of the salient points (positions in the
 *  grouping's order): the landmarks' exact rows, and for every pair (i, j), i < j, the bounds
 *      max_k |d(k, i) - d(k, j)|  <=  d(i, j)  <=  min_k d(k, i) + d(k, j)
 *  over the landmarks k so far (the triangle inequality). */
class PairBounds
{
public:
  /** \brief No rows yet; lm (emptied here) receives them. */
  PairBounds (const std::vector<std::int32_t>& order, LandmarkRows& lm)
      : s_ (order.size ()), order_ (order), lm_ (lm), lo_ (s_ * (s_ - 1) / 2, 0.0), hi_ (lo_.size (), kInf), slot_ (s_, -1), dm_ (s_, kInf)
  {
    lm_.at.clear ();
    lm_.rows.clear ();
  }

  /** \brief The rows of the landmarks `next` (positions) computed and taken into the bounds. */
  void
  add (const HostGraph& h, const GeodesicSearch* search, const std::vector<std::size_t>& next)
  {
    std::vector<std::int32_t> sources;
    for (std::size_t k : next) sources.push_back (order_[k]);
    std::vector<double> got;
    rowsTo (h, search, sources.data (), sources.size (), order_, got);
    for (std::size_t a = 0; a < next.size (); ++a) {
      slot_[next[a]] = static_cast<std::int32_t> (lm_.at.size ());
      lm_.at.push_back (next[a]);
    }
    lm_.rows.insert (lm_.rows.end (), got.begin (), got.end ());
    // A pair across components: |finite - inf| = inf below, inf + x above; two infinities change neither
    // (the comparisons are false for NaN). 16 of the pairs' rows a task.
    const std::size_t s = s_;
    detail::hostParallelFor ((s + 14) / 16, [&] (std::size_t block) {
      for (std::size_t i = 16 * block; i < std::min (s - 1, 16 * block + 16); ++i) {
        double* l = lo_.data () + at (i, i + 1);
        double* u = hi_.data () + at (i, i + 1);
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
        dm_[j] = std::min (dm_[j], v);
        if (std::isfinite (v)) longest_ = std::max (longest_, v);
      }
  }

  /** \brief Whether every point is reached by a landmark: a pair is then finite exactly where its lower
   *  bound is. */
  bool
  covered () const
  {
    bool all = true;
    for (double v : dm_) all = all && std::isfinite (v);
    return all;
  }

  enum class Outcome
  {
    kDecided, ///< reps holds the exact rule's representatives
    kOpen,    ///< a decision is left open: `ask` holds the representatives whose rows would decide it
    kNoPairs  ///< no finite pair
  };

  /** \brief The greedy rule with the threshold anywhere in the range the bounds allow, stopped at the
   *  first decision that the range leaves open (covered() only). spread: the range's width over its
   *  midpoint's double. */
  Outcome
  decide (double factor, std::vector<std::size_t>& reps, std::vector<std::size_t>& ask, double& spread) const
  {
    double sum_lo = 0, sum_hi = 0;
    std::size_t finite = 0;
    for (std::size_t q = 0; q < lo_.size (); ++q)
      if (std::isfinite (lo_[q])) {
        sum_lo += lo_[q];
        sum_hi += hi_[q];
        ++finite;
      }
    if (finite == 0) return Outcome::kNoPairs;
    const double t_lo = factor * (sum_lo / static_cast<double> (finite) * (1 - 1e-8) - 1e-9 * longest_);
    const double t_hi = factor * (sum_hi / static_cast<double> (finite) * (1 + 1e-8) + 1e-9 * longest_);
    spread = (t_hi - t_lo) / (t_hi + t_lo);
    auto row = [&] (std::size_t r, std::size_t i) { return lm_.rows[static_cast<std::size_t> (slot_[r]) * s_ + i]; };
    reps.clear ();
    for (std::size_t i = 0; i < s_; ++i) {
      bool joined = false, maybe = false;
      ask.clear ();
      for (std::size_t r : reps) {
        const double vlo = slot_[r] >= 0 ? row (r, i) : lo_[at (r, i)];
        const double vhi = slot_[r] >= 0 ? vlo : hi_[at (r, i)];
        if (vhi < t_lo) {
          joined = true;
          break;
        }
        if (vlo < t_hi) {
          maybe = true;
          if (slot_[r] < 0) ask.push_back (r); // its own row decides it, unless the threshold's range does not
        }
      }
      if (joined) continue;
      if (maybe) return Outcome::kOpen;
      reps.push_back (i);
    }
    return Outcome::kDecided;
  }

  /** \brief The next round's landmarks, to `round` of them: those in next already (the representatives a
   *  decision asked for, distinct), then the points no row reached first (another component), then the
   *  farthest from the landmarks, each pick lowering the others' claims by their Euclidean distance to it
   *  (xyz: only to spread a round's picks). */
  void
  pickRound (const float* xyz, std::size_t round, std::vector<std::size_t>& next) const
  {
    std::vector<double> claim (dm_);
    auto pick = [&] (std::size_t k) {
      const float* p = xyz + 3 * static_cast<std::size_t> (order_[k]);
      for (std::size_t j = 0; j < s_; ++j) {
        const float* q = xyz + 3 * static_cast<std::size_t> (order_[j]);
        const double dx = static_cast<double> (p[0]) - q[0], dy = static_cast<double> (p[1]) - q[1], dz = static_cast<double> (p[2]) - q[2];
        claim[j] = std::min (claim[j], std::sqrt (dx * dx + dy * dy + dz * dz));
      }
      claim[k] = -1;
    };
    for (std::size_t k : next) pick (k);
    while (next.size () < round) {
      std::size_t best = s_;
      auto before = [&] (std::size_t a, std::size_t b) {
        const bool ua = !std::isfinite (dm_[a]), ub = !std::isfinite (dm_[b]);
        return ua != ub ? ua : claim[a] > claim[b];
      };
      for (std::size_t j = 0; j < s_; ++j)
        if (slot_[j] < 0 && claim[j] >= 0 && (best == s_ || before (j, best))) best = j;
      if (best == s_) break;
      next.push_back (best);
      pick (best);
    }
  }

private:
  /** \brief Pair (i, j), i < j, packed by rows. */
  std::size_t at (std::size_t i, std::size_t j) const { return i * (2 * s_ - i - 1) / 2 + (j - i - 1); }

  std::size_t s_;
  const std::vector<std::int32_t>& order_;
  LandmarkRows& lm_;
  std::vector<double> lo_, hi_;
  std::vector<std::int32_t> slot_; ///< a point's row among the landmarks', -1: none
  std::vector<double> dm_;         ///< the distance to the nearest landmark
  double longest_ = 0;             ///< the longest finite distance of the rows
};

/** \brief The grouping decided from bounds on the pairwise distances, without all of them. The greedy rule
 *  needs the mean pairwise distance only against the distances d(r, i) from the representatives, and on
 *  an articulated shape those lie far from factor x mean (13.6% at the top level of the built-in figure at
 *  2M points; 5% at 173k). With the exact rows of a few landmarks k (farthest-point sampled over the
 *  salient points), every pair is bounded by the triangle inequality (PairBounds), hence the mean, and
 *  each decision of the greedy rule taken with the threshold anywhere in that range is the decision of
 *  the exact rule (a slack of 1e-8 of the threshold and 1e-9 of the longest distance covers the sums'
 *  rounding and the distances', the triangle inequality holding for the rounded distances only to a few
 *  ulps of their lengths; a representative's own row gives its d(r, i) to the last bit or two: the exact
 *  rule may measure the pair from i's side). Rounds of landmarks until every decision is made, to the
 *  budget (max (33, 0.55 s) rows; five of the six sub-parts of the built-in figure at 2M points,
 *  decisions within 0.01-0.2% of the threshold, were decided by 80-461 rows, and where the budget ran out
 *  the grouping took about as long as when it stopped at 33 rows: the rows are kept). False when the
 *  budget ran out or the rows did not reach every point: the caller computes the other pairs, with `lm`
 *  = the rows computed here (the first one first); a pair with a landmark then comes from the landmark's
 *  side, the same value as from the other side wherever the path sums are exact (float lengths summed in
 *  double; instrumented fallbacks found no pair that differed). `used`: the rows computed. */
bool
groupByBounds (const HostGraph& h, const float* xyz, const std::vector<std::int32_t>& order, double factor, const GeodesicSearch* search,
               LandmarkRows& lm, std::vector<std::size_t>& reps, std::size_t& used)
{
  const std::size_t s = order.size ();
  const std::size_t first_rows = 1 + 2 * kGroupingRound, budget = std::max (first_rows, s * 11 / 20);
  PairBounds bounds (order, lm);
  std::vector<std::size_t> next (1, 0); // the next round's landmarks (positions in order)
  used = 0;
  for (;;) {
    bounds.add (h, search, next);
    used += next.size ();
    next.clear ();
    if (bounds.covered ()) {
      std::vector<std::size_t> ask;
      double spread = 0;
      const PairBounds::Outcome outcome = bounds.decide (factor, reps, ask, spread);
      if (outcome == PairBounds::Outcome::kNoPairs) return false;
      if (outcome == PairBounds::Outcome::kDecided) return true;
      if (used >= first_rows)
        detail::trace ("segmentation: %zu salient points, %zu rows: the threshold within %.3g%% (%zu rows at most)", s, used, 100 * spread, budget);
      next = ask;
    }
    if (used >= budget) return false;
    // Rounds of kGroupingRound to 33 rows, then of 1.4x the rows so far, to the budget.
    const std::size_t grow = used < first_rows ? std::min (kGroupingRound, first_rows - used)
                                               : static_cast<std::size_t> (std::ceil (1.4 * static_cast<double> (used)));
    bounds.pickRound (xyz, std::min (budget - used, grow), next);
    if (next.empty ()) return false;
  }
}

/** \brief The pairwise geodesic distances d[i * s + j] of the salient points in `order`: the rows of lm
 *  (computed already: the first point's at least; a pair of two such points from the earlier's row),
 *  then the other points' rows in an order of their own, by decreasing distance from the first point:
 *  each row wants only the points after it in that order, which gather ever closer to the first one, so
 *  its search stops sooner (the host's searches of the sub-parts of the built-in figure settled 2-3x
 *  fewer points than in value order; the distances are the same to the last bit or two, d(a, b) and
 *  d(b, a) rounding apart, and each pair is computed from the same side on the host and the devices).
 *  With a search, on its devices from any thread (not only onDevice()'s: one call keeps a device busy
 *  with hundreds of searches at once, where the host runs a row a thread), all rows in one call
 *  (distancesBetween, upper: a block a source, each stopped once its points are final); without, on the
 *  host, a search a row, stopped once its points are settled. */
std::vector<double>
pairwiseDistances (const HostGraph& h, const GeodesicSearch* search, const std::vector<std::int32_t>& order, const LandmarkRows& lm)
{
  const std::size_t s = order.size ();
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
  if (r < 2) return d;
  if (search) {
    std::vector<double> all;
    search->distancesBetween (ranked.data (), r - 1, ranked.data (), r, all, true);
    for (std::size_t a = 0; a + 1 < r; ++a)
      for (std::size_t b = a + 1; b < r; ++b) keep (a, b, all[a * r + b]);
  } else {
    detail::hostParallelFor (r - 1, [&] (std::size_t a) {
      std::vector<double> row (r - a - 1);
      distancesTo (h, ranked[a], ranked.data () + a + 1, r - a - 1, row.data ());
      for (std::size_t b = a + 1; b < r; ++b) keep (a, b, row[b - a - 1]);
    });
  }
  return d;
}

/** \brief The greedy rule on the pairwise distances d (s x s): a point joins the first representative
 *  within factor x the mean finite pairwise distance, else it becomes one. Positions in the order. */
std::vector<std::size_t>
greedyGroups (const std::vector<double>& d, std::size_t s, double factor)
{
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
  return reps;
}

} // namespace

std::vector<std::int32_t>
groupSalientPointsOn (const HostGraph& h, const std::vector<double>& value, const std::vector<std::int32_t>& salient, double factor,
                      const GeodesicSearch* search, const float* xyz, bool bounds, SalientGrouping* stats)
{
  std::vector<std::int32_t> order (salient);
  std::sort (order.begin (), order.end (), [&] (std::int32_t a, std::int32_t b) {
    return value[static_cast<std::size_t> (a)] != value[static_cast<std::size_t> (b)] ? value[static_cast<std::size_t> (a)] > value[static_cast<std::size_t> (b)] : a < b;
  });
  const std::size_t s = order.size ();
  if (stats) *stats = SalientGrouping ();
  if (s < 2) return order;
  LandmarkRows lm; // rows computed outright (the bounds' landmarks, else the first point's)
  std::vector<std::size_t> reps;
  bool decided = false;
  if (bounds && xyz && s >= kGroupingBoundsMin) {
    std::size_t used = 0;
    decided = groupByBounds (h, xyz, order, factor, search, lm, reps, used);
    if (stats) {
      stats->landmarks = used;
      stats->by_bounds = decided;
    }
  }
  if (!decided) {
    if (lm.at.empty ()) {
      lm.at.assign (1, 0);
      rowsTo (h, search, order.data (), 1, order, lm.rows);
    }
    reps = greedyGroups (pairwiseDistances (h, search, order, lm), s, factor);
  }
  std::vector<std::int32_t> out;
  for (std::size_t r : reps) out.push_back (order[r]);
  return out;
}

} // namespace segmentation

std::vector<std::int32_t>
groupSalientPoints (const GeodesicGraph& g, const std::vector<double>& value, const std::vector<std::int32_t>& salient, double factor,
                    const GeodesicSearch* search, const float* xyz, SalientGrouping* stats)
{
  return segmentation::groupSalientPointsOn (segmentation::HostGraph (g), value, salient, factor, search, xyz, true, stats);
}

} // namespace multigpu
} // namespace pcl
