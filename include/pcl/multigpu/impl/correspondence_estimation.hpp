#pragma once

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "pcl/multigpu/correspondence_estimation.h"

namespace pcl {
namespace multigpu {

namespace detail {
/** \brief A search radius a little above max_distance (so that the host test d2 <= max^2 decides) or +inf. */
inline float
capRadius (double max_distance)
{
  if (!(max_distance < 1e18)) return std::numeric_limits<float>::infinity ();
  return static_cast<float> (max_distance * (1.0 + 1e-6)) + std::numeric_limits<float>::min ();
}

/** \brief xyz of the points at indices (all when null), packed. */
template <typename PointT>
std::vector<float>
packXyz (const pcl::PointCloud<PointT>& cloud, const pcl::Indices& indices)
{
  std::vector<float> v (3 * indices.size ());
  for (std::size_t i = 0; i < indices.size (); ++i) {
    const PointT& p = cloud[indices[i]];
    v[3 * i] = p.x;
    v[3 * i + 1] = p.y;
    v[3 * i + 2] = p.z;
  }
  return v;
}
} // namespace detail

template <typename PointSource, typename PointTarget, typename Scalar>
MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>::MultiGpuCorrespondenceEstimation ()
{
  this->corr_name_ = "MultiGpuCorrespondenceEstimation";
}

template <typename PointSource, typename PointTarget, typename Scalar>
void
MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>::setDevicePool (DevicePool::Ptr pool)
{
  pool_ = pool;
  own_target_.reset ();
}

template <typename PointSource, typename PointTarget, typename Scalar>
std::shared_ptr<const MultiGpuKdSearch<PointTarget>>
MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>::targetTree ()
{
  if (auto t = std::dynamic_pointer_cast<MultiGpuKdSearch<PointTarget>> (this->tree_)) return t;
  if (!own_target_ || own_target_cloud_ != this->target_.get () || own_target_indices_ != this->target_indices_.get () ||
      own_target_size_ != this->target_->size ()) {
    own_target_.reset (new MultiGpuKdSearch<PointTarget>);
    own_target_->setDevicePool (pool_);
    own_target_->setInputCloud (this->target_, this->target_indices_);
    own_target_cloud_ = this->target_.get ();
    own_target_indices_ = this->target_indices_.get ();
    own_target_size_ = this->target_->size ();
  }
  return own_target_;
}

template <typename PointSource, typename PointTarget, typename Scalar>
std::shared_ptr<const MultiGpuKdSearch<PointSource>>
MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>::sourceTree ()
{
  if (auto t = std::dynamic_pointer_cast<MultiGpuKdSearch<PointSource>> (this->tree_reciprocal_)) return t;
  auto own = std::make_shared<MultiGpuKdSearch<PointSource>> ();
  own->setDevicePool (pool_);
  own->setInputCloud (this->input_, this->indices_);
  return own;
}

template <typename PointSource, typename PointTarget, typename Scalar>
void
MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>::nearestTargets (double max_distance, KnnResult& out)
{
  const std::vector<float> q = detail::packXyz (*this->input_, *this->indices_);
  targetTree ()->nearestKSearchRaw (q.data (), q.size () / 3, 3 * sizeof (float), 1, out, detail::capRadius (max_distance));
  ++batches_;
}

template <typename PointSource, typename PointTarget, typename Scalar>
void
MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>::determineCorrespondences (pcl::Correspondences& correspondences,
                                                                                            double max_distance)
{
  if (!this->initCompute ()) return;
  KnnResult nn;
  nearestTargets (max_distance, nn);
  const double max_dist_sqr = max_distance * max_distance;
  const pcl::Indices& idx = *this->indices_;
  correspondences.resize (idx.size ());
  std::size_t valid = 0;
  for (std::size_t i = 0; i < idx.size (); ++i) {
    if (nn.n_queries == 0 || nn.counts[i] == 0) continue;
    const float d = nn.distRow (i)[0];
    if (d > max_dist_sqr) continue;
    correspondences[valid++] = pcl::Correspondence (idx[i], nn.row (i)[0], d);
  }
  correspondences.resize (valid);
  if (bidirectional_ && this->initComputeReciprocal ()) { // the source's search, current
    // The other direction: every target point (at the target indices) to its nearest source point.
    pcl::Indices all_targets;
    if (this->target_indices_) all_targets = *this->target_indices_;
    else {
      all_targets.resize (this->target_->size ());
      for (std::size_t j = 0; j < all_targets.size (); ++j) all_targets[j] = static_cast<pcl::index_t> (j);
    }
    const std::vector<float> tq = detail::packXyz (*this->target_, all_targets);
    KnnResult rn;
    sourceTree ()->nearestKSearchRaw (tq.data (), all_targets.size (), 3 * sizeof (float), 1, rn, detail::capRadius (max_distance));
    ++batches_;
    for (std::size_t j = 0; j < all_targets.size (); ++j)
      if (rn.n_queries && rn.counts[j] > 0 && rn.distRow (j)[0] <= max_dist_sqr)
        correspondences.emplace_back (rn.row (j)[0], all_targets[j], rn.distRow (j)[0]);
    std::sort (correspondences.begin (), correspondences.end (), [] (const pcl::Correspondence& a, const pcl::Correspondence& b) {
      return a.index_query != b.index_query ? a.index_query < b.index_query : a.index_match < b.index_match;
    });
    correspondences.erase (std::unique (correspondences.begin (), correspondences.end (),
                                        [] (const pcl::Correspondence& a, const pcl::Correspondence& b) {
                                          return a.index_query == b.index_query && a.index_match == b.index_match;
                                        }),
                           correspondences.end ());
  }
  this->deinitCompute ();
}

template <typename PointSource, typename PointTarget, typename Scalar>
void
MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>::determineReciprocalCorrespondences (
    pcl::Correspondences& correspondences, double max_distance)
{
  if (!this->initCompute ()) return;
  if (!this->initComputeReciprocal ()) return;
  KnnResult nn;
  nearestTargets (max_distance, nn);
  const double max_dist_sqr = max_distance * max_distance;
  const pcl::Indices& idx = *this->indices_;
  auto accepted = [&] (std::size_t i) { return nn.n_queries && nn.counts[i] > 0 && nn.distRow (i)[0] <= max_dist_sqr; };
  // The matched target points, back to the source: one batch.
  pcl::Indices targets;
  targets.reserve (idx.size ());
  for (std::size_t i = 0; i < idx.size (); ++i)
    if (accepted (i)) targets.push_back (nn.row (i)[0]);
  const std::vector<float> tq = detail::packXyz (*this->target_, targets);
  KnnResult rn;
  sourceTree ()->nearestKSearchRaw (tq.data (), targets.size (), 3 * sizeof (float), 1, rn, detail::capRadius (max_distance));
  ++batches_;
  correspondences.resize (idx.size ());
  std::size_t valid = 0, t = 0;
  for (std::size_t i = 0; i < idx.size (); ++i) {
    if (!accepted (i)) continue;
    const std::size_t row = t++;
    if (rn.counts[row] == 0 || rn.row (row)[0] != idx[i]) continue;
    correspondences[valid++] = pcl::Correspondence (idx[i], nn.row (i)[0], nn.distRow (i)[0]);
  }
  correspondences.resize (valid);
  this->deinitCompute ();
}

} // namespace multigpu
} // namespace pcl
