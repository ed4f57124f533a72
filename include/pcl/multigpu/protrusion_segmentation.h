/** \file protrusion_segmentation.h
 *  \brief ProtrusionSegmentation: unsupervised part segmentation of a raw point cloud by its protrusions
 *  (the paper's Section 6.2), shaped like PCL's segmenters. No normals, no training, no triangulation. */
#pragma once

#include <pcl/PointIndices.h>
#include <pcl/pcl_base.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <vector>

#include "pcl_multigpu/geodesic/geodesic_distance.h"
#include "pcl_multigpu/segmentation/boundary_cut.h"
#include "pcl_multigpu/smoothing/taubin_smoother.h"
#include "pcl_multigpu/segmentation/protrusion.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {

/** \brief The five steps over the elliptic Gabriel graph (built on the devices; the shortest-path fields
 *  on the GPUs when the pool has them, the rest on the host, see pcl_multigpu/segmentation/protrusion.h):
 *  the protrusion function from `representatives` geodesic
 *  regions (setRepresentatives, default 60: more follow finer protrusions, cost grows linearly); salient
 *  points above `threshold` of its range (setSalientThreshold, default 0.1: lower finds smaller
 *  protrusions) within `rings` graph rings (setSalientRings, default 1); grouped by the mean pairwise
 *  geodesic distance; each protrusion cut where its geodesic bands widen most, if by more than `jump` x
 *  their plateau (setJump, default 2: higher keeps only sharp junctions; setCutRule picks the first, the
 *  largest (default) or the last such widening); the boundaries then moved by a minimum cut
 *  (setBoundaryRefinement, default on). setLevels(2) segments every part again (the hierarchical
 *  extension: limbs into their segments; on the PSB set with setJump(1.5), 1 - RI 0.172 against 0.255 flat; 0.146 with the
 *  merge step and the deeper levels' jump 2.4, see setDeeperJump). setCoreFraction(f > 0) first grows the core
 *  of step (iv) over that share of the paths between the protrusions and stops every protrusion at it
 *  (default 0, off: on the PSB set it cut the limbs short, bench/RESULTS.md). Last, adjacent parts whose
 *  boundary is no neck are joined (setMergeWidening, default on). The defaults are those that scored best
 *  on the PSB set. Last, no part is smaller than setMinPartPoints() (default max (20, 0.5% of the points)):
 *  a smaller one joins the neighbour it shares the longest boundary with.
 *
 *  The parts are numbered 0..P, none empty: part 0 is the core (the body: the points no protrusion took)
 *  or, on a shape without one (every point in some protrusion, or a core below the minimum size, joined
 *  to its neighbour), the largest part; parts 1..P the others, in the order the steps made them (the
 *  protrusions by decreasing protrusion value, then the deeper levels'), the tip of part p at
 *  getRepresentatives()[p - 1]. segment() and getClusters() give one PointIndices per part in that order
 *  (part 0 first; input-cloud indices, ascending), getLabels() the part of every input point (-1: NaN, not
 *  indexed, or unreachable); the two agree point for point. The same labels on every backend. */
template <typename PointT>
class ProtrusionSegmentation : public pcl::PCLBase<PointT>
{
public:
  using Ptr = shared_ptr<ProtrusionSegmentation<PointT>>;

  void setKSearch (int k) { k_ = k; }
  void setAlpha (float alpha) { alpha_ = alpha; }
  void setRepresentatives (std::size_t m) { params_.representatives = m; }
  void setSalientThreshold (double t) { params_.threshold = t; }
  void setSalientRings (int r) { params_.rings = r; }
  void setJump (double j) { params_.jump = j; }
  void setCoreFraction (double f) { params_.core_fraction = f; }
  void setCutRule (ProtrusionCut rule) { params_.rule = rule; }
  /** \brief Move each protrusion's boundary by a minimum cut with jet-fitted curvature capacities
   *  (refineProtrusionBoundaries(), boundary_cut.h; default on: on the PSB set GCE 0.168 -> 0.131, on the
   *  synthetic figure the Rand index 0.918 -> 0.944). */
  void setBoundaryRefinement (bool on) { params_.refine = on; }
  /** \brief 1 (default): flat; 2: every part of at least setMinPartSize() points is segmented again
   *  (the paper's hierarchical extension), its protrusions becoming parts of their own. */
  void setLevels (int levels) { params_.levels = levels; }
  /** \brief The levels below the first cut a part again only where its bands widen by `jump` (default 2.4;
   *  0: setJump's) and group its salient points within `group` x their mean distance (default 0.8; 0: the
   *  first level's): a part is already a limb or a body, whose own gentle widenings the human segmentations
   *  keep whole (ProtrusionParams::deeper_jump). */
  void setDeeperJump (double jump, double group = 0.8)
  {
    params_.deeper_jump = jump;
    params_.deeper_group = group;
  }
  /** \brief The smallest part the deeper levels segment again (setLevels(2); default 300). Not the
   *  smallest part of the result: setMinPartPoints(). */
  void setMinPartSize (std::size_t n) { params_.min_part = n; }
  /** \brief No part of the result has fewer points: a smaller one joins the neighbour it shares the most
   *  graph edges with (ProtrusionParams::min_part_points; finalizeParts(), protrusion.h). 0 (default):
   *  max (20, ceil (0.5% of the labelled points)); 1: no minimum. A part with no neighbour (the whole
   *  cloud one part) stays. */
  void setMinPartPoints (std::size_t n) { params_.min_part_points = n; }
  /** \brief The merge step after the five steps (mergeFlatBoundaries(), protrusion.h): adjacent parts are
   *  joined while neither side of their boundary widens to `widening` x its length (no neck) and the
   *  boundary is not concave. Default 1; 0: off. The steps cut where a protrusion's bands widen, which on a
   *  big body without a neck (a fish's head end, a limb cut again by the second level) splits what a human
   *  keeps whole: on the PSB set (two levels) 1 - RI 0.170 -> 0.154, displaced by 1% 0.206 -> 0.190
   *  (bench/NOTES-segmentation.md). */
  void setMergeWidening (double widening) { params_.merge_widening = widening; }
  /** \brief Taubin iterations (the GabrielTaubinFilter's, lambda 0.63, mu -0.64) on a copy of the points
   *  before the graph (default 0: none); for noisy scans. The labels are the input points'. */
  void setPreSmoothing (int iterations) { params_.presmooth = iterations; }
  /** \brief All the step parameters at once (pcl_multigpu/segmentation/protrusion.h). */
  void setParameters (const ProtrusionParams& p) { params_ = p; }
  const ProtrusionParams& getParameters () const { return params_; }
  void setDevicePool (DevicePool::Ptr pool) { pool_ = std::move (pool); }
  /** \brief Called during segment() with each step's progress: "presmoothing" (with setPreSmoothing: the
   *  iterations done of all), "graph" ((0, 1), (1, 1)), then segmentProtrusions()' steps
   *  (SegmentationProgress, pcl_multigpu/segmentation/protrusion.h: "protrusion function", "salient
   *  points", "core", "cuts", "boundaries", "deeper level", "merge"). Must not throw. None by default; the
   *  same parts either way. */
  void setProgressCallback (SegmentationProgress callback) { progress_ = std::move (callback); }

  /** \brief The parts, part 0 (the core, or the largest part) first, none empty (getClusters()). */
  void
  segment (std::vector<pcl::PointIndices>& parts)
  {
    parts.clear ();
    labels_.clear ();
    if (!this->initCompute ()) return;
    const std::size_t n = this->input_->size ();
    std::vector<float> xyz (3 * n, std::numeric_limits<float>::quiet_NaN ());
    for (const auto i : *this->indices_)
      for (int a = 0; a < 3; ++a) xyz[3 * static_cast<std::size_t> (i) + a] = (*this->input_)[static_cast<std::size_t> (i)].data[a];
    if (allCoincident (xyz)) { // no two distinct points: no edge, no parts (the kNN would scan them all, n^2)
      labels_.assign (n, -1);
      parts.clear ();
      if (n > 0) PCL_WARN ("[pcl::multigpu::ProtrusionSegmentation::segment] no two points are neighbours: no parts\n");
      this->deinitCompute ();
      return;
    }
    try {
      const auto t0 = std::chrono::steady_clock::now ();
      if (params_.presmooth > 0) { // elliptic Gabriel Taubin smoothing of a copy: the parts of a noisy scan
        TaubinSmoother sm (pool_ ? pool_ : defaultDevicePool ());
        const std::size_t iterations = static_cast<std::size_t> (params_.presmooth);
        if (progress_) progress_ ("presmoothing", 0, iterations);
        sm.build (xyz.data (), n, 3 * sizeof (float), k_, alpha_);
        SmoothProgress smooth_progress;
        if (progress_)
          smooth_progress = [this, iterations] (int done, int) { progress_ ("presmoothing", std::min (static_cast<std::size_t> (done), iterations), iterations); };
        sm.smooth (params_.presmooth, 0.63f, -0.64f, 0.0, smooth_progress);
        sm.result (xyz.data (), 3 * sizeof (float));
        if (progress_) progress_ ("presmoothing", iterations, iterations);
      }
      if (progress_) progress_ ("graph", 0, 1);
      const GeodesicGraph g = gabrielGraph (pool_ ? pool_ : defaultDevicePool (), xyz.data (), n, 3 * sizeof (float), k_, alpha_);
      graph_ms_ = std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t0).count ();
      if (progress_) progress_ ("graph", 1, 1);
      ProtrusionSegments s = segmentProtrusions (g, xyz.data (), params_, pool_ ? pool_ : defaultDevicePool (), progress_);
      labels_ = std::move (s.labels);
      value_ = std::move (s.value);
      representatives_ = std::move (s.representatives);
      timings_ = s.ms;
      relief_ = s.relief;
    } catch (const std::exception& e) {
      PCL_ERROR ("[pcl::multigpu::ProtrusionSegmentation::segment] %s\n", e.what ());
      labels_.assign (n, -1);
      this->deinitCompute ();
      return;
    }
    getClusters (parts);
    if (parts.empty () && n > 0) // nothing segmentable (no edges at all: e.g. every point the same)
      PCL_WARN ("[pcl::multigpu::ProtrusionSegmentation::segment] no two points are neighbours: no parts\n");
    this->deinitCompute ();
  }

  /** \brief The last segment()'s parts, as segment() gave them: one PointIndices per part 0..P (part 0
   *  first): clusters[l] the input indices of the points of label l in getLabels(), ascending; none
   *  empty (segmentProtrusions()' last pass, finalizeParts(), uses every label).
   *  Empty before any segment(), or when nothing was segmentable. */
  void
  getClusters (std::vector<pcl::PointIndices>& clusters) const
  {
    clusters.clear ();
    std::int32_t parts = 0;
    for (std::int32_t l : labels_) parts = std::max (parts, l + 1);
    clusters.resize (static_cast<std::size_t> (parts));
    for (std::size_t i = 0; i < labels_.size (); ++i)
      if (labels_[i] >= 0) clusters[static_cast<std::size_t> (labels_[i])].indices.push_back (static_cast<pcl::index_t> (i));
  }

  /** \brief Whether the finite points of xyz (3 floats a point) are all one point (or none): the graph would
   *  have no edge (a coincident candidate is no elliptic Gabriel neighbour). */
  static bool
  allCoincident (const std::vector<float>& xyz)
  {
    const float* first = nullptr;
    for (std::size_t i = 0; i + 2 < xyz.size (); i += 3) {
      const float* p = &xyz[i];
      if (!std::isfinite (p[0]) || !std::isfinite (p[1]) || !std::isfinite (p[2])) continue;
      if (!first) first = p;
      else if (p[0] != first[0] || p[1] != first[1] || p[2] != first[2]) return false;
    }
    return true;
  }

  const std::vector<std::int32_t>& getLabels () const { return labels_; }
  /** \brief Milliseconds of the last segment()'s steps, and of the graph before them. */
  const ProtrusionSegments::Timings& getTimings () const { return timings_; }
  double getGraphTime () const { return graph_ms_; }
  /** \brief (max - min) / min of the raw protrusion function: how far the tips stand out (~0 on a sphere). */
  double getRelief () const { return relief_; }
  /** \brief The normalised protrusion function of the last segment(). */
  const std::vector<double>& getProtrusionFunction () const { return value_; }
  /** \brief One representative (input index) per protrusion. */
  const std::vector<std::int32_t>& getRepresentatives () const { return representatives_; }

  /** \brief The input coloured by part (the core grey, NaN-labelled points black). */
  pcl::PointCloud<pcl::PointXYZRGB>::Ptr
  getColoredCloud () const
  {
    pcl::PointCloud<pcl::PointXYZRGB>::Ptr out (new pcl::PointCloud<pcl::PointXYZRGB>);
    if (!this->input_) return out;
    out->resize (this->input_->size ());
    out->width = this->input_->width;
    out->height = this->input_->height;
    for (std::size_t i = 0; i < this->input_->size (); ++i) {
      pcl::PointXYZRGB& p = (*out)[i];
      p.x = (*this->input_)[i].x;
      p.y = (*this->input_)[i].y;
      p.z = (*this->input_)[i].z;
      const std::int32_t l = i < labels_.size () ? labels_[i] : -1;
      if (l < 0) p.r = p.g = p.b = 0;
      else if (l == 0) p.r = p.g = p.b = 160;
      else {
        const std::uint32_t h = static_cast<std::uint32_t> (l) * 2654435761u;
        p.r = static_cast<std::uint8_t> (64 + (h >> 24) % 192);
        p.g = static_cast<std::uint8_t> (64 + (h >> 16) % 192);
        p.b = static_cast<std::uint8_t> (64 + (h >> 8) % 192);
      }
    }
    return out;
  }

private:
  int k_ = 20;
  float alpha_ = 0.65f;
  ProtrusionParams params_;
  DevicePool::Ptr pool_;
  SegmentationProgress progress_;
  std::vector<std::int32_t> labels_, representatives_;
  std::vector<double> value_;
  ProtrusionSegments::Timings timings_;
  double graph_ms_ = 0;
  double relief_ = 0;
};

} // namespace multigpu
} // namespace pcl
