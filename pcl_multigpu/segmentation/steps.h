/** \file steps.h
 *  \brief Internal to the segmentation: its steps on a shared HostGraph (host_search.h), as
 *  segmentProtrusions() runs them, and the levels. The public forms in protrusion.h build a HostGraph
 *  of their own and call these. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <vector>

#include "pcl_multigpu/segmentation/host_search.h"
#include "pcl_multigpu/segmentation/protrusion.h"

namespace pcl {
namespace multigpu {
namespace segmentation {

/** \brief A step's progress (done, total), from any of its threads: callers serialise (see segmentProtrusions). */
using StepProgress = std::function<void (std::size_t done, std::size_t total)>;

/** \brief protrusionFunction() over h (g's host graph); progress (optional): the whole fields done, of m,
 *  ended by (m, m). */
ProtrusionResult protrusionFunctionOn (const GeodesicGraph& g, const HostGraph& h, std::size_t m, const GeodesicSearch* search,
                                       const StepProgress& progress = {});

/** \brief groupSalientPoints() over h; bounds false: every pair computed, whatever xyz
 *  (ProtrusionParams::salient_bounds). */
std::vector<std::int32_t> groupSalientPointsOn (const HostGraph& h, const std::vector<double>& value, const std::vector<std::int32_t>& salient,
                                                double factor, const GeodesicSearch* search, const float* xyz, bool bounds,
                                                SalientGrouping* stats);

/** \brief protrusionLabels() over h. */
std::vector<std::int32_t> protrusionLabelsOn (const GeodesicGraph& g, const HostGraph& h, const std::vector<std::int32_t>& reps, double jump,
                                              const std::vector<std::uint8_t>* core, ProtrusionCut rule, const GeodesicSearch* search);

/** \brief The first level's steps (i)-(v) on g, then, with prm.levels > 1, segmentDeeperLevels(). `order`:
 *  breadthFirstOrder (g) when the caller has it. progress: SegmentationProgress's steps up to the deeper
 *  level, its calls serialised by the caller (the deeper levels' own steps are not told). */
ProtrusionSegments segmentLevels (const GeodesicGraph& g, const float* xyz, const ProtrusionParams& prm, const DevicePool::Ptr& pool,
                                  const std::vector<std::int32_t>* order = nullptr, const SegmentationProgress& progress = {});

/** \brief The hierarchical extension: every part of out (of at least prm.min_part points) segmented again
 *  on its own graph by segmentLevels() with one level less, its protrusions given new labels after out's;
 *  the parts at once, each a task. */
void segmentDeeperLevels (const GeodesicGraph& g, const float* xyz, const ProtrusionParams& prm, const DevicePool::Ptr& pool,
                          ProtrusionSegments& out, const StepProgress& progress = {});

} // namespace segmentation
} // namespace multigpu
} // namespace pcl
