/** \file correspondence_estimation.h
 *  \brief MultiGpuCorrespondenceEstimation: pcl::registration::CorrespondenceEstimation with one batched
 *  device query per call. */
#pragma once

#include <pcl/registration/correspondence_estimation.h>

#include "pcl/multigpu/kd_search.h"

namespace pcl {
namespace multigpu {

/** \brief A pcl::registration::CorrespondenceEstimation whose determineCorrespondences() and
 *  determineReciprocalCorrespondences() make one batched query on the device pool per call (no search per
 *  point), so a stock pcl::IterativeClosestPoint speeds up through setCorrespondenceEstimation() alone.
 *
 *  Same correspondences as the base class: each source point (at the source indices) with its nearest
 *  target point (at the target indices) when their squared distance is <= max_distance^2; reciprocal
 *  ones when the target point's nearest source point is that source point. Exact, ties to the smaller
 *  index. The search trees are MultiGpuKdSearch objects made here (setSearchMethodTarget/Source accept
 *  others, which are then used per point as in the base class). The nearest-neighbour query is capped at
 *  the maximum distance (hybrid kNN), so far points cost little. */
template <typename PointSource, typename PointTarget, typename Scalar = float>
class MultiGpuCorrespondenceEstimation : public pcl::registration::CorrespondenceEstimation<PointSource, PointTarget, Scalar>
{
public:
  using Ptr = shared_ptr<MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>>;
  using ConstPtr = shared_ptr<const MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>>;
  using Base = pcl::registration::CorrespondenceEstimation<PointSource, PointTarget, Scalar>;

  MultiGpuCorrespondenceEstimation ();

  /** \brief Devices to run on (the process-wide default pool when never set or null). */
  void setDevicePool (DevicePool::Ptr pool);

  void determineCorrespondences (pcl::Correspondences& correspondences,
                                 double max_distance = std::numeric_limits<double>::max ()) override;
  void determineReciprocalCorrespondences (pcl::Correspondences& correspondences,
                                           double max_distance = std::numeric_limits<double>::max ()) override;

  typename pcl::registration::CorrespondenceEstimationBase<PointSource, PointTarget, Scalar>::Ptr
  clone () const override
  {
    return Ptr (new MultiGpuCorrespondenceEstimation (*this));
  }

protected:
  /** \brief Nearest target of every source query (at indices_), within the cap. */
  bool nearestTargets (double max_distance, KnnResult& out);

  DevicePool::Ptr pool_;
};

} // namespace multigpu
} // namespace pcl

#include "pcl/multigpu/impl/correspondence_estimation.hpp"
