// Step (i) of the segmentation: the protrusion function (protrusion.h), over the host searches of
// host_search.h or the fields of a GeodesicSearch.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <functional>
#include <limits>
#include <vector>

#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/host_parallel.h"
#include "pcl_multigpu/segmentation/host_search.h"
#include "pcl_multigpu/segmentation/protrusion.h"
#include "pcl_multigpu/segmentation/steps.h"

namespace pcl {
namespace multigpu {
namespace segmentation {

namespace {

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

/** \brief Farthest-point sampling of up to m representatives from `next` (the point farthest from a
 *  start), each next one the point farthest from those chosen, into reps; meanwhile, as tasks, the whole
 *  fields of the first fields.size () of them (each as soon as its representative is chosen) and, once
 *  all are chosen, their cells (the multi-source field). The sampling itself needs only the points each
 *  representative brings closer (lowerToDistances(): about n / k of them at step k). */
void
sampleRepresentatives (const HostGraph& h, const GeodesicSearch* search, std::int32_t next, std::size_t m,
                       std::vector<std::vector<float>>& fields, std::vector<std::int32_t>& reps, GeodesicField& cells,
                       const std::function<void ()>& field_done)
{
  const std::size_t n = h.n, window = fields.size ();
  auto whole = [&h, search] (std::int32_t source, std::vector<float>& out) { distancesFromInOrder (h, search, source, out); };
  // dmin in h's order for the host searches, in g's for the device fields.
  const bool device_sampling = search && n >= kDeviceSamplingPoints;
  const std::int32_t* dmin_to_old = device_sampling || !h.renumbered ? nullptr : h.to_old.data ();
  auto at = [&] (std::int32_t p) { return static_cast<std::size_t> (device_sampling ? p : h.to_new[static_cast<std::size_t> (p)]); };
  std::vector<double> dmin (n, kInf);
  PointHeap heap;         // the sampling's host searches
  GeodesicField bounded;  // ... or its device fields
  detail::HostTaskGroup tasks;
  tasks.run ([&] {
    while (reps.size () < m && next >= 0) {
      const std::size_t k = reps.size ();
      reps.push_back (next);
      if (k < window) tasks.spawn ([&whole, &fields, &field_done, k, next] {
        whole (next, fields[k]);
        if (field_done) field_done ();
      });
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
    tasks.spawn ([&] { field (h, search, reps.data (), reps.size (), cells); });
  });
}

/** \brief sum[i] = sum_k g(i, p_k) area(R_k) over the representatives, in their order (the first
 *  window's fields given, the later windows' computed here into the same storage), read rounded to float. */
void
sumFields (const HostGraph& h, const GeodesicSearch* search, const std::vector<std::int32_t>& reps, const std::vector<double>& area,
           std::vector<std::vector<float>>& fields, std::vector<double>& sum, const std::function<void ()>& field_done)
{
  const std::size_t n = h.n, reps_n = reps.size (), window = fields.size ();
  sum.assign (n, 0.0);
  for (std::size_t k0 = 0; k0 < reps_n; k0 += window) {
    const std::size_t k1 = std::min (reps_n, k0 + window);
    if (k0 > 0)
      detail::hostParallelFor (k1 - k0, [&] (std::size_t k) {
        distancesFromInOrder (h, search, reps[k0 + k], fields[k]);
        if (field_done) field_done ();
      });
    detail::hostParallelChunks (n, 4096, [&] (std::size_t i0, std::size_t i1) {
      for (std::size_t i = i0; i < i1; ++i)
        for (std::size_t k = k0; k < k1; ++k) {
          const float d = fields[k - k0][i];
          if (std::isfinite (d)) sum[i] += static_cast<double> (d) * area[k];
        }
    });
  }
}

} // namespace

ProtrusionResult
protrusionFunctionOn (const GeodesicGraph& g, const HostGraph& h, std::size_t m, const GeodesicSearch* search, const StepProgress& progress)
{
  if (m < 1) throw InvalidArgument ("pcl_multigpu: the protrusion function needs at least one representative");
  const std::size_t n = g.n;
  ProtrusionResult r;
  r.value.assign (n, std::numeric_limits<double>::quiet_NaN ());
  r.region.assign (n, -1);
  std::int32_t start = -1;
  for (std::size_t i = 0; i < n && start < 0; ++i)
    if (g.offsets[i + 1] > g.offsets[i]) start = static_cast<std::int32_t> (i);
  if (progress) progress (0, m);
  if (start < 0) {
    if (progress) progress (m, m);
    return r;
  }
  const std::size_t m_asked = m;
  std::atomic<std::size_t> fields_done (0);
  std::function<void ()> field_done; // with progress: one whole field more
  if (progress) field_done = [&] { progress (++fields_done, m_asked); };
  // Farthest-point sampling: the first representative is the point farthest from the start.
  std::vector<double> from_start;
  const bool renumbered = distancesFrom (h, search, start, from_start);
  const std::int32_t first = farthest (from_start, renumbered ? h.to_old.data () : nullptr);
  std::size_t reachable = 0;
  for (double d : from_start) reachable += std::isfinite (d) ? 1 : 0;
  m = std::min (m, reachable);
  from_start = std::vector<double> ();
  // The sum below needs every representative's whole field, read rounded to float; as many as fit in 1 GB
  // at a time (all of them up to 4M points at m = 60), the first window's computed during the sampling.
  const std::size_t window = std::max<std::size_t> (1, std::min (m, static_cast<std::size_t> (1e9 / (sizeof (float) * static_cast<double> (n)))));
  std::vector<std::vector<float>> fields (window);
  GeodesicField f; // the regions: the Voronoi cells of the representatives
  sampleRepresentatives (h, search, first, m, fields, r.representatives, f, field_done);
  // Regions: the Voronoi cells of the representatives; their areas from the one-ring radii.
  r.region = f.source;
  const std::size_t reps = r.representatives.size ();
  r.area.assign (reps, 0.0);
  const std::vector<double> disk = oneRingDiskAreas (g);
  for (std::size_t i = 0; i < n; ++i)
    if (f.source[i] >= 0) r.area[static_cast<std::size_t> (f.source[i])] += disk[i];
  // f_prot(p) ~ sum_i g(p, p_i) area(R_i), normalised by its range over the covered points.
  std::vector<double> sum;
  sumFields (h, search, r.representatives, r.area, fields, sum, field_done);
  double lo = std::numeric_limits<double>::infinity (), hi = -lo;
  for (std::size_t i = 0; i < n; ++i)
    if (r.region[i] >= 0) {
      lo = std::min (lo, sum[i]);
      hi = std::max (hi, sum[i]);
    }
  for (std::size_t i = 0; i < n; ++i)
    if (r.region[i] >= 0) r.value[i] = hi > lo ? (sum[i] - lo) / (hi - lo) : 0.0;
  r.relief = lo > 0 && hi > lo ? (hi - lo) / lo : 0.0;
  if (progress) progress (m_asked, m_asked);
  return r;
}

} // namespace segmentation

ProtrusionResult
protrusionFunction (const GeodesicGraph& g, std::size_t m, const GeodesicSearch* search)
{
  return segmentation::protrusionFunctionOn (g, segmentation::HostGraph (g), m, search);
}

} // namespace multigpu
} // namespace pcl
