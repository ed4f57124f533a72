// The hierarchical extension of the segmentation (the deeper levels): every part segmented again on its
// own graph, the subgraph that its points induce (inducedSubgraph() in protrusion.h).
#include <algorithm>
#include <atomic>
#include <chrono>
#include <utility>
#include <vector>

#include "pcl_multigpu/runtime/host_parallel.h"
#include "pcl_multigpu/segmentation/host_search.h"
#include "pcl_multigpu/segmentation/protrusion.h"
#include "pcl_multigpu/segmentation/steps.h"

namespace pcl {
namespace multigpu {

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

namespace segmentation {

namespace {

/** \brief The protrusions of part `mem`'s own segmentation s (labels local to the part) given labels from
 *  next on in out, their representatives appended; those too small to be a part of their own (a tip's
 *  cap, a bump: under min_part / 4 points or a 25th of the part) stay in the part. */
void
adoptSubParts (const std::vector<std::int32_t>& mem, const ProtrusionSegments& s, std::size_t min_part, std::int32_t& next,
               ProtrusionSegments& out)
{
  std::int32_t sub_parts = 0;
  for (std::int32_t l : s.labels) sub_parts = std::max (sub_parts, l);
  for (std::int32_t q = 1; q <= sub_parts; ++q) {
    std::size_t count = 0;
    for (std::size_t i = 0; i < mem.size (); ++i) count += s.labels[i] == q ? 1 : 0;
    if (count < std::max<std::size_t> ({min_part / 4, mem.size () / 25, 8})) continue;
    for (std::size_t i = 0; i < mem.size (); ++i)
      if (s.labels[i] == q) out.labels[static_cast<std::size_t> (mem[i])] = next;
    out.representatives.push_back (mem[static_cast<std::size_t> (s.representatives[static_cast<std::size_t> (q - 1)])]);
    ++next;
  }
}

} // namespace

void
segmentDeeperLevels (const GeodesicGraph& g, const float* xyz, const ProtrusionParams& prm, const DevicePool::Ptr& pool, ProtrusionSegments& out,
                     const StepProgress& progress)
{
  const auto t0 = std::chrono::steady_clock::now ();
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
  // With progress: the parts segmented again, of those large enough.
  std::size_t to_do = 0;
  for (const auto& mem : members) to_do += mem.size () < std::max<std::size_t> (prm.min_part, 8) ? 0 : 1;
  std::atomic<std::size_t> parts_done (0);
  if (progress) progress (0, to_do);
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
        // One breadth-first order for the part's host graph and its jet fits.
        std::vector<std::int32_t> sub_order;
        if (sub.n >= kRenumberMinPoints || inner.refine) sub_order = breadthFirstOrder (sub);
        sub_out[p] = segmentLevels (sub, sub_xyz.data (), inner, pool, sub_order.empty () ? nullptr : &sub_order);
        if (progress) progress (++parts_done, to_do);
      });
    }
  });
  std::int32_t next = parts;
  for (std::size_t p = 0; p < members.size (); ++p)
    if (!sub_out[p].labels.empty ()) adoptSubParts (members[p], sub_out[p], prm.min_part, next, out); // else not segmented again
  out.ms.deeper = std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t0).count ();
  if (progress) progress (to_do, to_do);
}

} // namespace segmentation
} // namespace multigpu
} // namespace pcl
