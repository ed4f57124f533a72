#include "pcl_multigpu/segmentation/protrusion.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <map>
#include <memory>
#include <queue>
#include <utility>

#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/segmentation/boundary_cut.h"

namespace pcl {
namespace multigpu {

namespace {

/** \brief A field over g: on the search's devices when there is one, else the host Dijkstra. */
void
field (const GeodesicGraph& g, const GeodesicSearch* search, const std::int32_t* sources, std::size_t n, GeodesicField& out)
{
  if (search) search->distances (sources, n, out);
  else geodesicDistances (g, sources, n, out);
}

} // namespace

ProtrusionResult
protrusionFunction (const GeodesicGraph& g, std::size_t m, const GeodesicSearch* search)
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
  GeodesicField f;
  field (g, search, &start, 1, f);
  std::vector<double> dmin (n, std::numeric_limits<double>::infinity ());
  auto farthest = [&] (const std::vector<double>& d) {
    std::int32_t best = -1;
    double bd = -1;
    for (std::size_t i = 0; i < n; ++i)
      if (std::isfinite (d[i]) && d[i] > bd) {
        bd = d[i];
        best = static_cast<std::int32_t> (i);
      }
    return best;
  };
  const std::vector<double> from_start = f.distance;
  std::int32_t next = farthest (from_start);
  std::size_t reachable = 0;
  for (double d : from_start) reachable += std::isfinite (d) ? 1 : 0;
  m = std::min (m, reachable);
  // The sampling's fields are the representatives' own: kept (as float) for the sum below when they fit in
  // 1 GB, else computed again. The sum always reads them rounded to float, so both ways give the same bits.
  const bool keep = static_cast<double> (m) * static_cast<double> (n) * sizeof (float) <= 1e9;
  std::vector<std::vector<float>> fields;
  while (r.representatives.size () < m && next >= 0) {
    r.representatives.push_back (next);
    field (g, search, &next, 1, f);
    for (std::size_t i = 0; i < n; ++i) dmin[i] = std::min (dmin[i], f.distance[i]);
    if (keep) fields.emplace_back (f.distance.begin (), f.distance.end ());
    next = farthest (dmin);
    if (next >= 0 && dmin[static_cast<std::size_t> (next)] == 0.0) break; // every point is a representative
  }
  // Regions: the Voronoi cells of the representatives; their areas from the one-ring radii.
  field (g, search, r.representatives.data (), r.representatives.size (), f);
  r.region = f.source;
  r.area.assign (r.representatives.size (), 0.0);
  const std::vector<double> disk = oneRingDiskAreas (g);
  for (std::size_t i = 0; i < n; ++i)
    if (f.source[i] >= 0) r.area[static_cast<std::size_t> (f.source[i])] += disk[i];
  // f_prot(p) ~ sum_i g(p, p_i) area(R_i).
  std::vector<double> sum (n, 0.0);
  std::vector<float> again;
  for (std::size_t k = 0; k < r.representatives.size (); ++k) {
    const float* d;
    if (keep) {
      d = fields[k].data ();
    } else {
      field (g, search, &r.representatives[k], 1, f);
      again.assign (f.distance.begin (), f.distance.end ());
      d = again.data ();
    }
    for (std::size_t i = 0; i < n; ++i)
      if (std::isfinite (d[i])) sum[i] += static_cast<double> (d[i]) * r.area[k];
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

std::vector<std::int32_t>
groupSalientPoints (const GeodesicGraph& g, const std::vector<double>& value, const std::vector<std::int32_t>& salient, double factor,
                    const GeodesicSearch* search)
{
  std::vector<std::int32_t> order (salient);
  std::sort (order.begin (), order.end (), [&] (std::int32_t a, std::int32_t b) {
    return value[static_cast<std::size_t> (a)] != value[static_cast<std::size_t> (b)] ? value[static_cast<std::size_t> (a)] > value[static_cast<std::size_t> (b)] : a < b;
  });
  const std::size_t s = order.size ();
  if (s < 2) return order;
  // Pairwise geodesic distances (one field per salient point).
  std::vector<double> d (s * s, std::numeric_limits<double>::infinity ());
  // Row i: from salient point i to those after it (the rest by symmetry), each host search stopped once
  // they are all settled.
  GeodesicField f;
  for (std::size_t i = 0; i < s; ++i) {
    d[i * s + i] = 0.0;
    if (i + 1 == s) break;
    const std::vector<std::int32_t> later (order.begin () + static_cast<std::ptrdiff_t> (i + 1), order.end ());
    if (search) { // a whole field on the devices: the same values there (geodesicDistancesTo's contract)
      search->distances (&order[i], 1, f);
      for (std::size_t j = i + 1; j < s; ++j) d[i * s + j] = d[j * s + i] = f.distance[static_cast<std::size_t> (order[j])];
      continue;
    }
    const std::vector<double> row = geodesicDistancesTo (g, order[i], later);
    for (std::size_t j = i + 1; j < s; ++j) d[i * s + j] = d[j * s + i] = row[j - i - 1];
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

std::vector<std::int32_t>
protrusionLabels (const GeodesicGraph& g, const std::vector<std::int32_t>& reps, double jump, const std::vector<std::uint8_t>* core,
                  ProtrusionCut rule, const GeodesicSearch* search)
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
  GeodesicField all;
  field (g, search, reps.data (), reps.size (), all);
  for (std::size_t i = 0; i < n; ++i)
    if (all.source[i] >= 0) label[i] = 0;
  GeodesicField f;
  for (std::size_t r = 0; r < reps.size (); ++r) {
    field (g, search, &reps[r], 1, f);
    std::vector<double> area;
    double to_core = std::numeric_limits<double>::infinity ();
    for (std::size_t i = 0; i < n; ++i) {
      if (!std::isfinite (f.distance[i])) continue;
      const std::size_t b = static_cast<std::size_t> (f.distance[i] / band);
      if (b >= area.size ()) area.resize (b + 1, 0.0);
      area[b] += disk[i];
      if (core && (*core)[i]) to_core = std::min (to_core, f.distance[i]);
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
    const double limit = static_cast<double> (cut) * band;
    for (std::size_t i = 0; i < n; ++i)
      if (f.distance[i] < limit && all.source[i] == static_cast<std::int32_t> (r) && !(core && (*core)[i]))
        label[i] = 1 + static_cast<std::int32_t> (r);
  }
  return label;
}

GeodesicGraph
inducedSubgraph (const GeodesicGraph& g, const std::vector<std::int32_t>& points)
{
  GeodesicGraph sub;
  sub.n = points.size ();
  std::vector<std::int32_t> local (g.n, -1);
  for (std::size_t i = 0; i < points.size (); ++i) local[static_cast<std::size_t> (points[i])] = static_cast<std::int32_t> (i);
  sub.offsets.assign (sub.n + 1, 0);
  for (std::size_t i = 0; i < sub.n; ++i) {
    const std::size_t u = static_cast<std::size_t> (points[i]);
    for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e) {
      const std::int32_t v = local[static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)])];
      if (v < 0) continue;
      sub.nbr.push_back (v);
      if (!g.length.empty ()) sub.length.push_back (g.length[static_cast<std::size_t> (e)]);
    }
    sub.offsets[i + 1] = static_cast<std::int64_t> (sub.nbr.size ());
  }
  // Keep each row ascending (the graph's contract): the local numbering follows `points`' order.
  for (std::size_t i = 0; i < sub.n; ++i) {
    const auto b = static_cast<std::ptrdiff_t> (sub.offsets[i]), e = static_cast<std::ptrdiff_t> (sub.offsets[i + 1]);
    std::vector<std::pair<std::int32_t, float>> row;
    for (auto j = b; j < e; ++j) row.emplace_back (sub.nbr[static_cast<std::size_t> (j)], sub.length.empty () ? 0.f : sub.length[static_cast<std::size_t> (j)]);
    std::sort (row.begin (), row.end ());
    for (auto j = b; j < e; ++j) {
      sub.nbr[static_cast<std::size_t> (j)] = row[static_cast<std::size_t> (j - b)].first;
      if (!sub.length.empty ()) sub.length[static_cast<std::size_t> (j)] = row[static_cast<std::size_t> (j - b)].second;
    }
  }
  return sub;
}

ProtrusionSegments
segmentProtrusions (const GeodesicGraph& g, const float* xyz, const ProtrusionParams& prm, const DevicePool::Ptr& pool)
{
  ProtrusionSegments out;
  // The fields on the devices when they are GPUs (g is only borrowed: the search does not own it).
  std::unique_ptr<GeodesicSearch> device_search;
  if (pool && pool->allCuda ())
    device_search.reset (new GeodesicSearch (pool, std::shared_ptr<const GeodesicGraph> (std::shared_ptr<const GeodesicGraph> (), &g)));
  const GeodesicSearch* search = device_search.get ();
  using Clock = std::chrono::steady_clock;
  auto since = [] (Clock::time_point t) { return std::chrono::duration<double, std::milli> (Clock::now () - t).count (); };
  auto t = Clock::now ();
  const ProtrusionResult pr = protrusionFunction (g, prm.representatives, search);
  out.value = pr.value;
  out.relief = pr.relief;
  out.ms.function = since (t);
  t = Clock::now ();
  // A shape whose farthest points stand out little (a blob, a sphere) has no protrusions: one part.
  if (pr.relief >= prm.min_relief)
    out.representatives = groupSalientPoints (g, pr.value, salientPoints (g, pr.value, prm.threshold, prm.rings), prm.group, search);
  out.ms.salient = since (t);
  if (prm.core_fraction > 0) {
    t = Clock::now ();
    const std::vector<std::uint8_t> core = coreRegion (g, xyz, pr.value, out.representatives, prm.core_fraction);
    out.ms.core = since (t);
    t = Clock::now ();
    out.labels = protrusionLabels (g, out.representatives, prm.jump, &core, prm.rule, search);
  } else {
    t = Clock::now ();
    out.labels = protrusionLabels (g, out.representatives, prm.jump, nullptr, prm.rule, search);
  }
  if (out.representatives.empty ()) // one part: the main piece (the function's support), the rest unreachable
    for (std::size_t i = 0; i < g.n; ++i) out.labels[i] = pr.region[i] >= 0 ? 0 : -1;
  out.ms.cut = since (t);
  t = Clock::now ();
  if (prm.refine) refineProtrusionBoundaries (g, jetGaussianCurvature (g, xyz), out.labels);
  out.ms.refine = since (t);
  const auto t_deeper = Clock::now ();
  if (prm.levels <= 1) return out;
  // The hierarchical extension: each part segmented again on its own graph.
  ProtrusionParams inner = prm;
  inner.levels = prm.levels - 1;
  const std::int32_t parts = 1 + static_cast<std::int32_t> (out.representatives.size ());
  std::int32_t next = parts;
  for (std::int32_t p = 0; p < parts; ++p) {
    std::vector<std::int32_t> members;
    for (std::size_t i = 0; i < g.n; ++i)
      if (out.labels[i] == p) members.push_back (static_cast<std::int32_t> (i));
    if (members.size () < std::max<std::size_t> (prm.min_part, 8)) continue;
    const GeodesicGraph sub = inducedSubgraph (g, members);
    std::vector<float> sub_xyz (3 * members.size ());
    for (std::size_t i = 0; i < members.size (); ++i)
      for (int a = 0; a < 3; ++a) sub_xyz[3 * i + a] = xyz[3 * static_cast<std::size_t> (members[i]) + a];
    const ProtrusionSegments s = segmentProtrusions (sub, sub_xyz.data (), inner, pool);
    std::int32_t sub_parts = 0;
    for (std::int32_t l : s.labels) sub_parts = std::max (sub_parts, l);
    for (std::int32_t q = 1; q <= sub_parts; ++q) {
      std::size_t count = 0;
      for (std::size_t i = 0; i < members.size (); ++i) count += s.labels[i] == q ? 1 : 0;
      // Too small to be a part of its own (a tip's cap, a bump): under min_part / 4 points or a 25th of the part.
      if (count < std::max<std::size_t> ({prm.min_part / 4, members.size () / 25, 8})) continue;
      for (std::size_t i = 0; i < members.size (); ++i)
        if (s.labels[i] == q) out.labels[static_cast<std::size_t> (members[i])] = next;
      out.representatives.push_back (members[static_cast<std::size_t> (s.representatives[static_cast<std::size_t> (q - 1)])]);
      ++next;
    }
  }
  out.ms.deeper = since (t_deeper);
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
