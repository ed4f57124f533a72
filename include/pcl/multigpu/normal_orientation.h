/** \file normal_orientation.h
 *  \brief NormalOrientation: consistent orientation of a cloud's unoriented normals on the device pool,
 *  standalone (MultiGpuNormalEstimation::setConsistentOrientation does the same after its normals). */
#pragma once

#include <pcl/console/print.h>
#include <pcl/point_cloud.h>

#include <exception>
#include <vector>

#include "pcl_multigpu/orientation/normal_orientation.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {

/** \brief Hoppe's consistent orientation (the paper's Section 4.3): the kNN graph of the points (k
 *  settable apart from the normals' k: 12 by default, as CloudCompare and MeshLab), weights
 *  1 - |n_i . n_j|, a minimum spanning forest by Borůvka on the devices (the same forest on every backend
 *  and device split), every normal flipped where it disagrees with its tree neighbour; one anchor per
 *  connected component: the point nearest the viewpoint, its normal toward it, when one is set, else the
 *  point of largest z, its normal toward +z (as CGAL's mst_orient_normals). Points or normals that are not
 *  finite are left as they are. See pcl::multigpu::orientNormals for the engine. */
template <typename PointT, typename PointNT>
class NormalOrientation
{
public:
  void setDevicePool (DevicePool::Ptr pool) { pool_ = std::move (pool); }
  /** \brief The points the normals belong to (normals[i] is the normal of (*cloud)[i]). */
  void setInputCloud (const typename pcl::PointCloud<PointT>::ConstPtr& cloud) { cloud_ = cloud; }
  /** \brief Neighbours per point in the graph. */
  void setKSearch (int k) { options_.k = k; }
  int getKSearch () const { return options_.k; }
  /** \brief Anchor each component at the point nearest (x, y, z), its normal toward it. */
  void
  setViewPoint (float x, float y, float z)
  {
    options_.use_viewpoint = true;
    options_.viewpoint[0] = x;
    options_.viewpoint[1] = y;
    options_.viewpoint[2] = z;
  }
  /** \brief Back to the largest-z anchor. */
  void clearViewPoint () { options_.use_viewpoint = false; }
  /** \brief The crease-aware relation across sharp edges (OrientationOptions::crease_aware). */
  void setCreaseAware (bool on) { options_.crease_aware = on; }
  /** \brief Called during orient() with each step's progress (OrientationProgress: "index", "graph",
   *  "forest"; must not throw). None by default; the same orientation either way. */
  void setProgressCallback (OrientationProgress callback) { options_.progress = std::move (callback); }

  /** \brief Orient `normals` in place (its normal_x/y/z; curvature and other fields untouched). False
   *  (PCL_ERROR) without input, for a size mismatch, or when the devices fail (normals unchanged). */
  bool
  orient (pcl::PointCloud<PointNT>& normals)
  {
    if (!cloud_) {
      PCL_ERROR ("[pcl::multigpu::NormalOrientation::orient] no input cloud\n");
      return false;
    }
    if (normals.size () != cloud_->size ()) {
      PCL_ERROR ("[pcl::multigpu::NormalOrientation::orient] %zu normals for %zu points\n", normals.size (), cloud_->size ());
      return false;
    }
    const std::size_t n = normals.size ();
    std::vector<float> pts (3 * n), nrm (3 * n);
    for (std::size_t i = 0; i < n; ++i)
      for (int a = 0; a < 3; ++a) {
        pts[3 * i + a] = (*cloud_)[i].data[a];
        nrm[3 * i + a] = normals[i].normal[a];
      }
    try {
      result_ = orientNormals (pool_ ? pool_ : defaultDevicePool (), pts.data (), n, nrm.data (), options_);
    } catch (const std::exception& e) {
      PCL_ERROR ("[pcl::multigpu::NormalOrientation::orient] %s\n", e.what ());
      return false;
    }
    for (std::size_t i = 0; i < n; ++i)
      for (int a = 0; a < 3; ++a) normals[i].normal[a] = nrm[3 * i + a];
    return true;
  }

  /** \brief What the last orient() did: components, flips, the forest, timings. */
  const OrientationResult& getResult () const { return result_; }

private:
  DevicePool::Ptr pool_;
  typename pcl::PointCloud<PointT>::ConstPtr cloud_;
  OrientationOptions options_;
  OrientationResult result_;
};

} // namespace multigpu
} // namespace pcl
