/** \file steps.h
 *  \brief Internal to the segmentation: its steps on a shared HostGraph (host_search.h), as
 *  segmentProtrusions() runs them, and the levels. The public forms in protrusion.h build a HostGraph
 *  of their own and call these. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

#include "pcl_multigpu/segmentation/host_search.h"
#include "pcl_multigpu/segmentation/protrusion.h"

namespace pcl {
namespace multigpu {
namespace segmentation {

/** \brief protrusionFunction() over h (g's host graph). */
ProtrusionResult protrusionFunctionOn (const GeodesicGraph& g, const HostGraph& h, std::size_t m, const GeodesicSearch* search);

/** \brief groupSalientPoints() over h; bounds false: every pair computed, whatever xyz
 *  (ProtrusionParams::salient_bounds). */
std::vector<std::int32_t> groupSalientPointsOn (const HostGraph& h, const std::vector<double>& value, const std::vector<std::int32_t>& salient,
                                                double factor, const GeodesicSearch* search, const float* xyz, bool bounds,
                                                SalientGrouping* stats);

/** \brief protrusionLabels() over h. */
std::vector<std::int32_t> protrusionLabelsOn (const GeodesicGraph& g, const HostGraph& h, const std::vector<std::int32_t>& reps, double jump,
                                              const std::vector<std::uint8_t>* core, ProtrusionCut rule, const GeodesicSearch* search);

/** \brief The first level's steps (i)-(v) on g, then, with prm.levels > 1, segmentDeeperLevels(). `order`:
 *  breadthFirstOrder (g) when the caller has it. */
ProtrusionSegments segmentLevels (const GeodesicGraph& g, const float* xyz, const ProtrusionParams& prm, const DevicePool::Ptr& pool,
                                  const std::vector<std::int32_t>* order = nullptr);

/** \brief The hierarchical extension: every part of out (of at least prm.min_part points) segmented again
 *  on its own graph by segmentLevels() with one level less, its protrusions given new labels after out's;
 *  the parts at once, each a task. */
void segmentDeeperLevels (const GeodesicGraph& g, const float* xyz, const ProtrusionParams& prm, const DevicePool::Ptr& pool,
                          ProtrusionSegments& out);

} // namespace segmentation
} // namespace multigpu
} // namespace pcl
