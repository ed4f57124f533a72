/** \file normal_estimation.h
 *  \brief MultiGpuNormalEstimation: a drop-in pcl::NormalEstimation computed on the device pool. */
#pragma once

#include <pcl/features/normal_3d.h>

#include <memory>

#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/normals/normal_estimation.h"
#include "pcl_multigpu/orientation/normal_orientation.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {

/** \brief pcl::NormalEstimation with computeFeature() on the devices: every setter of the base class works
 *  as before (setKSearch or setRadiusSearch, setIndices, setSearchSurface, setViewPoint or the sensor
 *  origin), and the output is PCL's: per query, the unit eigenvector of the smallest eigenvalue of its
 *  neighbourhood's covariance, flipped toward the viewpoint, and the curvature lambda0 / (lambda0 + lambda1
 *  + lambda2); NaN where PCL gives NaN (a non-finite query, fewer than 3 neighbours).
 *
 *  Differences, all in the direction of exactness: the neighbourhoods are exact (ties at the k-th distance
 *  go to the smaller index), the covariance is accumulated in double and the eigensolver is Eberly's
 *  robust closed form (pcl_multigpu/normals/normal_kernel.h), so on well-conditioned neighbourhoods the
 *  normals agree with PCL's to float rounding. One visible consequence: where the neighbours nearly
 *  coincide, PCL's float covariance cancels to exactly zero and its eigen33 returns NaN (with curvature
 *  0), while this class returns the unit normal of the true, tiny covariance. The search method set with setSearchMethod() is not used:
 *  the neighbourhoods come from the engine's own grid over the search surface.
 *
 *  Beyond PCL: setConsistentOrientation() orients the normals consistently afterwards (Hoppe's minimum
 *  spanning tree on the devices, see pcl::multigpu::orientNormals and NormalOrientation), one anchor per
 *  connected component, instead of flipping each toward the viewpoint alone. */
template <typename PointInT, typename PointOutT>
class MultiGpuNormalEstimation : public pcl::NormalEstimation<PointInT, PointOutT>
{
public:
  using Ptr = shared_ptr<MultiGpuNormalEstimation<PointInT, PointOutT>>;
  using ConstPtr = shared_ptr<const MultiGpuNormalEstimation<PointInT, PointOutT>>;
  using PointCloudOut = typename pcl::NormalEstimation<PointInT, PointOutT>::PointCloudOut;

  MultiGpuNormalEstimation () { this->feature_name_ = "MultiGpuNormalEstimation"; }

  /** \brief Devices to run on (the process-wide default pool when never set or null). */
  void setDevicePool (DevicePool::Ptr pool) { pool_ = std::move (pool); }
  DevicePool::Ptr getDevicePool () const { return pool_; }

  /** \brief After the normals, orient them consistently over the query points' kNN graph (options.k
   *  neighbours, 12 by default; the anchor: options' viewpoint when use_viewpoint, else the largest z
   *  toward +z; crease_aware for scans with sharp edges). Off by default: PCL's per-point viewpoint flip. */
  void
  setConsistentOrientation (bool enable, const OrientationOptions& options = OrientationOptions ())
  {
    orient_ = enable;
    orient_options_ = options;
  }
  bool getConsistentOrientation () const { return orient_; }
  /** \brief Called during compute() with (queries done, queries in all) as the normals go (NormalsProgress:
   *  on the pool's threads, one call at a time; must not throw). None by default. The orientation's own
   *  steps report to the options' OrientationOptions::progress. The same normals either way. */
  void setProgressCallback (NormalsProgress callback) { progress_ = std::move (callback); }

  /** \brief What the orientation of the last compute() did (empty when it was off). */
  const OrientationResult& getOrientationResult () const { return orient_result_; }

protected:
  void computeFeature (PointCloudOut& output) override;

  /** \brief No search object is needed: the engine's grid replaces it. */
  bool initCompute () override;

  DevicePool::Ptr pool_;
  bool orient_ = false;
  OrientationOptions orient_options_;
  OrientationResult orient_result_;
  NormalsProgress progress_;
};

} // namespace multigpu
} // namespace pcl

#ifdef PCL_NO_PRECOMPILE
#include "pcl/multigpu/impl/normal_estimation.hpp"
#endif
