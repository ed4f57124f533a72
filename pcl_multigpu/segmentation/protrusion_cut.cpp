// Step (v) of the segmentation, the cut: each protrusion ends where its geodesic bands widen
// (protrusionLabels() in protrusion.h). The boundary's refinement by a minimum cut is boundary_cut.cpp.
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "pcl_multigpu/runtime/host_parallel.h"
#include "pcl_multigpu/segmentation/host_search.h"
#include "pcl_multigpu/segmentation/protrusion.h"
#include "pcl_multigpu/segmentation/steps.h"

namespace pcl {
namespace multigpu {
namespace segmentation {

namespace {

/** \brief The distance below which a representative's cell is its protrusion: its bands (of width `band`,
 *  from `dist`, in h's order when `at` maps g's points to it) summed over the one-ring disks, the
 *  candidate cuts by `rule` among the bands before the core (all without one). */
double
bandLimit (const std::vector<double>& dist, const std::int32_t* at, const std::vector<double>& disk, double band, double jump,
           const std::vector<std::uint8_t>* core, ProtrusionCut rule)
{
  const std::size_t n = disk.size ();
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
  // jump x the median of the bands before it (from the second), each moved back to where its rise began
  // (the first band of it above 1.25 x that median). The rule picks one of them (see ProtrusionCut).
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
  return static_cast<double> (cut) * band;
}

} // namespace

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
        limit[r] = bandLimit (dist, at, disk, band, jump, core, rule);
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

} // namespace segmentation

std::vector<std::int32_t>
protrusionLabels (const GeodesicGraph& g, const std::vector<std::int32_t>& reps, double jump, const std::vector<std::uint8_t>* core,
                  ProtrusionCut rule, const GeodesicSearch* search)
{
  using segmentation::HostGraph;
  if (reps.empty ()) return segmentation::protrusionLabelsOn (g, HostGraph (GeodesicGraph ()), reps, jump, core, rule, search); // no fields
  return segmentation::protrusionLabelsOn (g, HostGraph (g), reps, jump, core, rule, search);
}

} // namespace multigpu
} // namespace pcl
