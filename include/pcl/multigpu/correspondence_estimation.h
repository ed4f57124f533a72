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
 *  index. The nearest-neighbour query is capped at the maximum distance (hybrid kNN), so far points cost
 *  little.
 *
 *  Search structures: when the search method set on this object (or installed by pcl::Registration,
 *  which installs its own tree in every align()) is a MultiGpuKdSearch, it is used; otherwise this class
 *  keeps its own MultiGpuKdSearch over the target, rebuilt when the target cloud, its indices or its size
 *  change (call setInputTarget again after editing a target in place), and over the source for
 *  reciprocal correspondences, rebuilt on every call (ICP moves the source every iteration). */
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

  /** \brief Bidirectional mode (Scanalyze's; the paper's Section 5.3): determineCorrespondences() returns
   *  the union of source-to-target pairs and target-to-source pairs (each target point with its nearest
   *  source point within the distance), sorted by (source, target) index. Off by default (PCL's one-way). */
  void setBidirectional (bool on) { bidirectional_ = on; }
  bool getBidirectional () const { return bidirectional_; }

  /** \brief Batched device queries made so far (a check that no per-point search ran). */
  std::size_t batches () const { return batches_; }

protected:
  /** \brief Nearest target of every source query (at indices_), within the cap. */
  void nearestTargets (double max_distance, KnnResult& out);
  /** \brief The MultiGpuKdSearch over the target (the installed one, or this object's own). */
  std::shared_ptr<const MultiGpuKdSearch<PointTarget>> targetTree ();
  /** \brief The MultiGpuKdSearch over the source points at indices_. */
  std::shared_ptr<const MultiGpuKdSearch<PointSource>> sourceTree ();

  DevicePool::Ptr pool_;
  std::shared_ptr<MultiGpuKdSearch<PointTarget>> own_target_;
  const void* own_target_cloud_ = nullptr;
  const void* own_target_indices_ = nullptr;
  std::size_t own_target_size_ = 0;
  std::size_t batches_ = 0;
  bool bidirectional_ = false;
};

} // namespace multigpu
} // namespace pcl

#include "pcl/multigpu/impl/correspondence_estimation.hpp"
