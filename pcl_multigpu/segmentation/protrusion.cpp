// The segmentation's driver (segmentProtrusions() in protrusion.h): the first level's steps, each in its
// own file (protrusion_function.cpp, salient_points.cpp, core_region.cpp, protrusion_cut.cpp,
// boundary_cut.cpp), the deeper levels (deeper_level.cpp) and the merge step (merge_step.cpp); and the
// scores of a segmentation against another.
#include "pcl_multigpu/segmentation/protrusion.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <utility>

#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/trace.h"
#include "pcl_multigpu/segmentation/boundary_cut.h"
#include "pcl_multigpu/segmentation/host_search.h"
#include "pcl_multigpu/segmentation/steps.h"

namespace pcl {
namespace multigpu {
namespace segmentation {

namespace {

/** \brief Graphs below this many points are searched on the host even with CUDA devices: a device field
 *  is latency-bound (about 10 ms at 156k points, against about 18 ms on one host core), and a
 *  part of the deeper level, tens of thousands of points, is done on the host threads sooner (173k points
 *  on 16 cores: the deeper level 280 ms on the host, 500-620 ms on the device). */
constexpr std::size_t kDeviceMinPoints = 100000;

/** \brief Points within this many mean graph edges of one line are a curve (see alongALine). */
constexpr double kLineTolerance = 2.0;

/** \brief Whether every connected point of g lies within kLineTolerance mean edges of one line: collinear
 *  input, to its coordinates' precision, or a line a point or two across (a strip, a noisy line). Such a
 *  cloud is a curve, not a surface: its geodesic bands never widen, every point would fall in the
 *  protrusion of one end or the other, and no core would be left. The line: through the two points found
 *  farthest apart by two sweeps (any point's farthest, then that one's farthest). Three passes, in
 *  double, relative to the first point. */
bool
alongALine (const GeodesicGraph& g, const float* xyz)
{
  std::size_t first = g.n;
  for (std::size_t i = 0; i < g.n && first == g.n; ++i)
    if (g.offsets[i + 1] > g.offsets[i]) first = i;
  if (first == g.n) return false;
  auto at = [&] (std::size_t i, double* p) {
    for (int a = 0; a < 3; ++a) p[a] = double (xyz[3 * i + a]) - double (xyz[3 * first + a]);
  };
  double h = meanEdgeLength (g);
  if (g.length.empty ()) { // no lengths kept: the edges' own
    double sum = 0;
    for (std::size_t i = 0; i < g.n; ++i)
      for (std::int64_t e = g.offsets[i]; e < g.offsets[i + 1]; ++e) {
        double p[3], q[3];
        at (i, p);
        at (static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]), q);
        sum += std::sqrt ((p[0] - q[0]) * (p[0] - q[0]) + (p[1] - q[1]) * (p[1] - q[1]) + (p[2] - q[2]) * (p[2] - q[2]));
      }
    h = g.offsets[g.n] > 0 ? sum / static_cast<double> (g.offsets[g.n]) : 0.0;
  }
  auto farthest = [&] (std::size_t from) {
    double o[3], p[3], best = -1;
    std::size_t arg = from;
    at (from, o);
    for (std::size_t i = 0; i < g.n; ++i) {
      if (g.offsets[i + 1] == g.offsets[i]) continue;
      at (i, p);
      const double d = (p[0] - o[0]) * (p[0] - o[0]) + (p[1] - o[1]) * (p[1] - o[1]) + (p[2] - o[2]) * (p[2] - o[2]);
      if (d > best) {
        best = d;
        arg = i;
      }
    }
    return arg;
  };
  const std::size_t a = farthest (first), b = farthest (a);
  double pa[3], pb[3], d[3];
  at (a, pa);
  at (b, pb);
  for (int k = 0; k < 3; ++k) d[k] = pb[k] - pa[k];
  const double len = std::sqrt (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
  if (!(len > 0) || !(h > 0)) return false;
  for (double& v : d) v /= len;
  const double tol2 = (kLineTolerance * h) * (kLineTolerance * h);
  for (std::size_t i = 0; i < g.n; ++i) {
    if (g.offsets[i + 1] == g.offsets[i]) continue;
    double p[3];
    at (i, p);
    const double v[3] = {p[0] - pa[0], p[1] - pa[1], p[2] - pa[2]};
    const double c[3] = {v[1] * d[2] - v[2] * d[1], v[2] * d[0] - v[0] * d[2], v[0] * d[1] - v[1] * d[0]};
    if (c[0] * c[0] + c[1] * c[1] + c[2] * c[2] > tol2) return false;
  }
  return true;
}

/** \brief A SegmentationProgress's calls one at a time (the steps' threads may report), done never
 *  decreasing within a step (counts told out of order by two threads). */
class ProgressRelay
{
public:
  explicit ProgressRelay (const SegmentationProgress& to) : to_ (to) {}

  void
  operator() (const char* step, std::size_t done, std::size_t total)
  {
    std::lock_guard<std::mutex> lock (mutex_);
    if (step_ == step) done = std::max (done, done_);
    else step_ = step;
    done_ = done;
    to_ (step, done, total);
  }

private:
  const SegmentationProgress& to_;
  std::mutex mutex_;
  std::string step_;
  std::size_t done_ = 0;
};

} // namespace

ProtrusionSegments
segmentLevels (const GeodesicGraph& g, const float* xyz, const ProtrusionParams& prm, const DevicePool::Ptr& pool,
               const std::vector<std::int32_t>* order, const SegmentationProgress& progress)
{
  // A step without a loop of its own: begun and ended.
  auto whole_step = [&progress] (const char* step, std::size_t done) {
    if (progress) progress (step, done, 1);
  };
  ProtrusionSegments out;
  // The fields on the devices when they are GPUs and the graph is large enough to gain by it
  // (kDeviceMinPoints; g is only borrowed: the search does not own it).
  // A curve (points along a line) first: its fields go to the host, whose Dijkstra walks a path graph
  // in one pass where the devices' near-far searches take a round a few edges (seconds at 200k points);
  // the same distances either way.
  const bool line = alongALine (g, xyz);
  std::unique_ptr<GeodesicSearch> device_search;
  if (pool && pool->allCuda () && g.n >= kDeviceMinPoints && !line)
    device_search.reset (new GeodesicSearch (pool, std::shared_ptr<const GeodesicGraph> (std::shared_ptr<const GeodesicGraph> (), &g)));
  const GeodesicSearch* search = device_search.get ();
  using Clock = std::chrono::steady_clock;
  auto since = [] (Clock::time_point t) { return std::chrono::duration<double, std::milli> (Clock::now () - t).count (); };
  auto t = Clock::now ();
  // The host searches' graph, shared by every step's fields (counted in the function's time).
  const HostGraph h (g, order);
  out.ms.renumber = since (t);
  StepProgress function_progress;
  if (progress) function_progress = [&progress] (std::size_t done, std::size_t total) { progress ("protrusion function", done, total); };
  const ProtrusionResult pr = protrusionFunctionOn (g, h, prm.representatives, search, function_progress);
  out.value = pr.value;
  out.relief = pr.relief;
  out.ms.function = since (t);
  t = Clock::now ();
  // A shape whose farthest points stand out little (a blob, a sphere) has no protrusions: one part. Nor
  // has a curve (points along a line): its ends stand out, but there is no body for them to protrude from.
  std::size_t salient_count = 0;
  SalientGrouping grouping;
  out.along_a_line = pr.relief >= prm.min_relief && line;
  whole_step ("salient points", 0);
  if (pr.relief >= prm.min_relief && !out.along_a_line) {
    const std::vector<std::int32_t> salient = salientPoints (g, pr.value, prm.threshold, prm.rings);
    salient_count = salient.size ();
    out.representatives = groupSalientPointsOn (h, pr.value, salient, prm.group, search, xyz, prm.salient_bounds, &grouping);
  }
  whole_step ("salient points", 1);
  out.ms.salient = since (t);
  if (prm.core_fraction > 0) {
    t = Clock::now ();
    whole_step ("core", 0);
    const std::vector<std::uint8_t> core = coreRegion (g, xyz, pr.value, out.representatives, prm.core_fraction);
    whole_step ("core", 1);
    out.ms.core = since (t);
    t = Clock::now ();
    whole_step ("cuts", 0);
    out.labels = protrusionLabelsOn (g, h, out.representatives, prm.jump, &core, prm.rule, search);
  } else {
    t = Clock::now ();
    whole_step ("cuts", 0);
    out.labels = protrusionLabelsOn (g, h, out.representatives, prm.jump, nullptr, prm.rule, search);
  }
  if (out.representatives.empty ()) // one part: the main piece (the function's support), the rest unreachable
    for (std::size_t i = 0; i < g.n; ++i) out.labels[i] = pr.region[i] >= 0 ? 0 : -1;
  whole_step ("cuts", 1);
  out.ms.cut = since (t);
  t = Clock::now ();
  if (prm.refine) {
    whole_step ("boundaries", 0);
    refineProtrusionBoundaries (g, jetGaussianCurvature (g, xyz, 30, order), out.labels);
    whole_step ("boundaries", 1);
  }
  out.ms.refine = since (t);
  detail::trace ("segmentation: %zu points (%d level(s) from here): relief %.3f%s, %zu salient points (%zu landmarks, %s), %zu protrusions; "
                 "function %.1f, salient %.1f, core %.1f, cut %.1f, refine %.1f ms%s",
                 g.n, prm.levels, pr.relief, out.along_a_line ? " (along a line)" : "", salient_count, grouping.landmarks, grouping.by_bounds ? "bounds" : "every pair",
                 out.representatives.size (), out.ms.function, out.ms.salient, out.ms.core, out.ms.cut, out.ms.refine,
                 search ? " (device fields)" : "");
  if (prm.levels > 1 && !out.along_a_line) { // a line's part is that line again
    StepProgress deeper_progress;
    if (progress) deeper_progress = [&progress] (std::size_t done, std::size_t total) { progress ("deeper level", done, total); };
    segmentDeeperLevels (g, xyz, prm, pool, out, deeper_progress);
  }
  return out;
}

} // namespace segmentation

ProtrusionSegments
segmentProtrusions (const GeodesicGraph& g, const float* xyz, const ProtrusionParams& prm, const DevicePool::Ptr& pool,
                    const SegmentationProgress& progress_in)
{
  segmentation::ProgressRelay relay (progress_in);
  SegmentationProgress progress;
  if (progress_in) {
    progress = std::ref (relay);
    progress ("protrusion function", 0, prm.representatives); // the order below is counted in its time
  }
  // One breadth-first order for the whole graph's steps: the host searches' renumbering, the cut's and the
  // merge step's jet fits (a serial pass over the graph, 0.2-0.25 s at 1.8M points, once instead of three
  // times).
  const auto t_order = std::chrono::steady_clock::now ();
  std::vector<std::int32_t> order;
  if (g.n >= segmentation::kRenumberMinPoints || prm.refine || prm.merge_widening > 0) order = breadthFirstOrder (g);
  const double order_ms = std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t_order).count ();
  detail::trace ("segmentation: the breadth-first order %.1f ms (in the first level's function and renumbering times)", order_ms);
  ProtrusionSegments out = segmentation::segmentLevels (g, xyz, prm, pool, order.empty () ? nullptr : &order, progress);
  out.ms.renumber += order_ms; // counted where the renumbering's was (in the function's time)
  out.ms.function += order_ms;
  if (prm.merge_widening > 0 && out.representatives.size () > 0) {
    const auto t = std::chrono::steady_clock::now ();
    if (progress) progress ("merge", 0, 1);
    const std::vector<double> K = jetGaussianCurvature (g, xyz, prm.merge_jet, &order);
    detail::trace ("segmentation: the merge step's curvature %.1f ms", std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t).count ());
    mergeFlatBoundaries (g, K, prm, out.labels, out.representatives);
    if (progress) progress ("merge", 1, 1);
    out.ms.merge = std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t).count ();
  }
  { // the last pass: no part below the minimum, the labels 0..P each used, the core (or the largest) 0
    std::size_t labelled = 0;
    for (std::int32_t l : out.labels) labelled += l >= 0 ? 1 : 0;
    const std::size_t min_points = minPartPoints (prm, labelled);
    finalizeParts (g, min_points, out.labels, out.representatives);
    detail::trace ("segmentation: %zu parts of at least %zu points", out.representatives.size () + (labelled > 0 ? 1 : 0), min_points);
  }
  if (detail::traceOn ()) { // FNV-1a over the labels: the same figure on two backends, or two builds, compared in one line
    std::uint64_t h = 1469598103934665603ull;
    for (std::int32_t l : out.labels) h = (h ^ static_cast<std::uint32_t> (l)) * 1099511628211ull;
    detail::trace ("segmentation: %zu labels, digest %016llx", out.labels.size (), static_cast<unsigned long long> (h));
  }
  return out;
}

namespace {

/** \brief The contingency table of two labellings (points with a negative label in either left out):
 *  the points of each pair of labels, of each label of a and of b, and their count. The three metrics
 *  below are read off it. */
struct Contingency
{
  std::map<std::pair<std::int32_t, std::int32_t>, double> nij;
  std::map<std::int32_t, double> ai, bj;
  double n = 0;

  Contingency (const std::vector<std::int32_t>& a, const std::vector<std::int32_t>& b)
  {
    for (std::size_t i = 0; i < std::min (a.size (), b.size ()); ++i) {
      if (a[i] < 0 || b[i] < 0) continue;
      nij[{a[i], b[i]}] += 1;
      ai[a[i]] += 1;
      bj[b[i]] += 1;
      n += 1;
    }
  }
};

} // namespace

double
randIndex (const std::vector<std::int32_t>& a, const std::vector<std::int32_t>& b)
{
  // Agreeing pairs = C(n,2) + 2 sum_ij C(n_ij,2) - sum_i C(a_i,2) - sum_j C(b_j,2).
  const Contingency t (a, b);
  if (t.n < 2) return 1.0;
  auto c2 = [] (double x) { return 0.5 * x * (x - 1); };
  double s_ij = 0, s_a = 0, s_b = 0;
  for (const auto& kv : t.nij) s_ij += c2 (kv.second);
  for (const auto& kv : t.ai) s_a += c2 (kv.second);
  for (const auto& kv : t.bj) s_b += c2 (kv.second);
  return (c2 (t.n) + 2 * s_ij - s_a - s_b) / c2 (t.n);
}

ConsistencyError
consistencyError (const std::vector<std::int32_t>& a, const std::vector<std::int32_t>& b)
{
  const Contingency t (a, b);
  ConsistencyError out;
  if (t.n == 0) return out;
  // Every point of cell (i, j) of the contingency table has the same two errors.
  double e12 = 0, e21 = 0, local = 0;
  for (const auto& kv : t.nij) {
    const double c = kv.second, ai = t.ai.at (kv.first.first), bj = t.bj.at (kv.first.second);
    const double ea = (ai - c) / ai, eb = (bj - c) / bj;
    e12 += c * ea;
    e21 += c * eb;
    local += c * std::min (ea, eb);
  }
  out.gce = std::min (e12, e21) / t.n;
  out.lce = local / t.n;
  return out;
}

HammingDistance
hammingDistance (const std::vector<std::int32_t>& computed, const std::vector<std::int32_t>& truth)
{
  const Contingency t (computed, truth);
  HammingDistance out;
  if (t.n == 0) return out;
  // D(S1 => S2) = sum over S2's parts of (its size - its largest overlap with a part of S1); d_ct:
  // D(computed => truth), d_tc: D(truth => computed).
  std::map<std::int32_t, double> best_t, best_c; // per truth part / per computed part: the largest cell
  for (const auto& kv : t.nij) {
    double& bt = best_t[kv.first.second];
    double& bc = best_c[kv.first.first];
    bt = std::max (bt, kv.second);
    bc = std::max (bc, kv.second);
  }
  double d_ct = 0, d_tc = 0;
  for (const auto& kv : t.bj) d_ct += kv.second - best_t[kv.first];
  for (const auto& kv : t.ai) d_tc += kv.second - best_c[kv.first];
  out.missing = d_tc / t.n;     // computed parts spanning several truth parts: boundaries missed
  out.false_alarm = d_ct / t.n; // truth parts split by the computed ones: boundaries added
  out.distance = 0.5 * (out.missing + out.false_alarm);
  return out;
}

double
cutDiscrepancy (const GeodesicGraph& g, const float* xyz, const std::vector<std::int32_t>& a, const std::vector<std::int32_t>& b)
{
  const std::size_t n = g.n;
  if (a.size () != n || b.size () != n || (n > 0 && !xyz))
    throw InvalidArgument ("pcl_multigpu: cutDiscrepancy needs a label of each labelling and a position for every point of the graph");
  auto cuts = [&] (const std::vector<std::int32_t>& l) {
    std::vector<std::int32_t> c;
    for (std::size_t i = 0; i < n; ++i) {
      if (l[i] < 0 || a[i] < 0 || b[i] < 0) continue;
      for (std::int64_t e = g.offsets[i]; e < g.offsets[i + 1]; ++e) {
        const std::int32_t j = g.nbr[static_cast<std::size_t> (e)];
        if (l[static_cast<std::size_t> (j)] >= 0 && a[static_cast<std::size_t> (j)] >= 0 && b[static_cast<std::size_t> (j)] >= 0 &&
            l[static_cast<std::size_t> (j)] != l[i]) {
          c.push_back (static_cast<std::int32_t> (i));
          break;
        }
      }
    }
    return c;
  };
  const std::vector<std::int32_t> ca = cuts (a), cb = cuts (b);
  if (ca.empty () || cb.empty ()) return 0.0;
  // The mean distance of the labelled points to their centroid.
  double c[3] = {0, 0, 0}, m = 0;
  for (std::size_t i = 0; i < n; ++i)
    if (a[i] >= 0 && b[i] >= 0) {
      for (int k = 0; k < 3; ++k) c[k] += xyz[3 * i + static_cast<std::size_t> (k)];
      ++m;
    }
  for (double& v : c) v /= m;
  double radius = 0;
  for (std::size_t i = 0; i < n; ++i)
    if (a[i] >= 0 && b[i] >= 0) {
      const double dx = xyz[3 * i] - c[0], dy = xyz[3 * i + 1] - c[1], dz = xyz[3 * i + 2] - c[2];
      radius += std::sqrt (dx * dx + dy * dy + dz * dz);
    }
  radius /= m;
  if (!(radius > 0)) return 0.0;
  double sum = 0;
  std::size_t count = 0;
  for (int dir = 0; dir < 2; ++dir) {
    const std::vector<std::int32_t>& from = dir ? cb : ca;
    const std::vector<std::int32_t>& to = dir ? ca : cb;
    GeodesicField field;
    geodesicDistances (g, to.data (), to.size (), field);
    for (const std::int32_t p : from) {
      const double d = field.distance[static_cast<std::size_t> (p)];
      if (!std::isfinite (d)) continue;
      sum += d;
      ++count;
    }
  }
  return count ? sum / static_cast<double> (count) / radius : 0.0;
}

} // namespace multigpu
} // namespace pcl
