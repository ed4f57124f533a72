/** \file protrusion_segmentation.h
 *  \brief ProtrusionSegmentation: unsupervised part segmentation of a raw point cloud by its protrusions
 *  (the paper's Section 6.2), shaped like PCL's segmenters. No normals, no training, no triangulation. */
#pragma once

#include <pcl/PointIndices.h>
#include <pcl/pcl_base.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <cstdint>
#include <limits>
#include <memory>
#include <vector>

#include "pcl_multigpu/geodesic/geodesic_distance.h"
#include "pcl_multigpu/segmentation/boundary_cut.h"
#include "pcl_multigpu/segmentation/protrusion.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {

/** \brief The five steps over the elliptic Gabriel graph (built on the devices; the rest on the host for
 *  now, see pcl_multigpu/segmentation/protrusion.h): the protrusion function from `representatives` geodesic
 *  regions (setRepresentatives, default 60: more follow finer protrusions, cost grows linearly); salient
 *  points above `threshold` of its range (setSalientThreshold, default 0.1: lower finds smaller
 *  protrusions) within `rings` graph rings (setSalientRings, default 1); grouped by the mean pairwise
 *  geodesic distance; each protrusion cut where its geodesic bands widen most, if by more than `jump` x
 *  their plateau (setJump, default 2: higher keeps only sharp junctions; setCutRule picks the first, the
 *  largest (default) or the last such widening). setCoreFraction(f > 0) first grows the core
 *  of step (iv) over that share of the paths between the protrusions and stops every protrusion at it
 *  (default 0, off: on the PSB set it cut the limbs short, bench/RESULTS.md). The defaults are those that
 *  scored best on the PSB set. segment() gives one PointIndices per part, the core first (input-cloud
 *  indices); getLabels() the part of every input point (-1: NaN, not indexed, or unreachable). */
template <typename PointT>
class ProtrusionSegmentation : public pcl::PCLBase<PointT>
{
public:
  using Ptr = shared_ptr<ProtrusionSegmentation<PointT>>;

  void setKSearch (int k) { k_ = k; }
  void setAlpha (float alpha) { alpha_ = alpha; }
  void setRepresentatives (std::size_t m) { m_ = m; }
  void setSalientThreshold (double t) { threshold_ = t; }
  void setSalientRings (int r) { rings_ = r; }
  void setJump (double j) { jump_ = j; }
  void setCoreFraction (double f) { core_fraction_ = f; }
  void setCutRule (ProtrusionCut rule) { rule_ = rule; }
  /** \brief Move each protrusion's boundary by a minimum cut with jet-fitted curvature capacities
   *  (refineProtrusionBoundaries(), boundary_cut.h; default on: on the PSB set GCE 0.168 -> 0.131, on the
   *  synthetic figure the Rand index 0.918 -> 0.944). */
  void setBoundaryRefinement (bool on) { refine_ = on; }
  void setDevicePool (DevicePool::Ptr pool) { pool_ = std::move (pool); }

  /** \brief The parts, the core first. */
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
    try {
      const GeodesicGraph g = gabrielGraph (pool_ ? pool_ : defaultDevicePool (), xyz.data (), n, 3 * sizeof (float), k_, alpha_);
      const ProtrusionResult pr = protrusionFunction (g, m_);
      value_ = pr.value;
      representatives_ = groupSalientPoints (g, pr.value, salientPoints (g, pr.value, threshold_, rings_));
      if (core_fraction_ > 0) {
        const std::vector<std::uint8_t> core = coreRegion (g, xyz.data (), pr.value, representatives_, core_fraction_);
        labels_ = protrusionLabels (g, representatives_, jump_, &core, rule_);
      } else {
        labels_ = protrusionLabels (g, representatives_, jump_, nullptr, rule_);
      }
      if (refine_) refineProtrusionBoundaries (g, jetGaussianCurvature (g, xyz.data ()), labels_);
    } catch (const std::exception& e) {
      PCL_ERROR ("[pcl::multigpu::ProtrusionSegmentation::segment] %s\n", e.what ());
      labels_.assign (n, -1);
      this->deinitCompute ();
      return;
    }
    parts.resize (1 + representatives_.size ());
    for (std::size_t i = 0; i < n; ++i)
      if (labels_[i] >= 0) parts[static_cast<std::size_t> (labels_[i])].indices.push_back (static_cast<pcl::index_t> (i));
    this->deinitCompute ();
  }

  const std::vector<std::int32_t>& getLabels () const { return labels_; }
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
  std::size_t m_ = 60;
  double threshold_ = 0.1;
  int rings_ = 1;
  double jump_ = 2.0;
  double core_fraction_ = 0.0;
  ProtrusionCut rule_ = ProtrusionCut::kLargestJump;
  bool refine_ = true;
  DevicePool::Ptr pool_;
  std::vector<std::int32_t> labels_, representatives_;
  std::vector<double> value_;
};

} // namespace multigpu
} // namespace pcl
