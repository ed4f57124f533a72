/** \file icp.h
 *  \brief MultiGpuIcp: pcl::IterativeClosestPoint with its correspondences on the device pool and its
 *  rigid update in double precision. */
#pragma once

#include <pcl/common/transforms.h>
#include <pcl/registration/icp.h>
#include <pcl/registration/transformation_estimation.h>

#include <Eigen/SVD>
#include <functional>
#include <limits>

#include "pcl/multigpu/correspondence_estimation.h"

namespace pcl {
namespace multigpu {

/** \brief The closed-form rigid update (the paper's Equation 2) in double precision and in a fixed order:
 *  centroids, the 3x3 cross-covariance H = sum (s - cs)(t - ct)^T, its SVD, R = V diag(1, 1, det(V U^T)) U^T,
 *  t = ct - R cs. Deterministic: the same input gives the same matrix on every run and device split. */
template <typename PointSource, typename PointTarget, typename Scalar = float>
class TransformationEstimationDouble : public pcl::registration::TransformationEstimation<PointSource, PointTarget, Scalar>
{
public:
  using Matrix4 = typename pcl::registration::TransformationEstimation<PointSource, PointTarget, Scalar>::Matrix4;
  using Ptr = shared_ptr<TransformationEstimationDouble>;

  void
  estimateRigidTransformation (const pcl::PointCloud<PointSource>& src, const pcl::PointCloud<PointTarget>& tgt,
                               Matrix4& m) const override
  {
    const std::size_t n = std::min (src.size (), tgt.size ());
    estimate (n, [&] (std::size_t i) { return src[i].getVector3fMap ().template cast<double> (); },
              [&] (std::size_t i) { return tgt[i].getVector3fMap ().template cast<double> (); }, m);
  }
  void
  estimateRigidTransformation (const pcl::PointCloud<PointSource>& src, const pcl::Indices& is, const pcl::PointCloud<PointTarget>& tgt,
                               Matrix4& m) const override
  {
    estimate (is.size (), [&] (std::size_t i) { return src[is[i]].getVector3fMap ().template cast<double> (); },
              [&] (std::size_t i) { return tgt[i].getVector3fMap ().template cast<double> (); }, m);
  }
  void
  estimateRigidTransformation (const pcl::PointCloud<PointSource>& src, const pcl::Indices& is, const pcl::PointCloud<PointTarget>& tgt,
                               const pcl::Indices& it, Matrix4& m) const override
  {
    estimate (std::min (is.size (), it.size ()), [&] (std::size_t i) { return src[is[i]].getVector3fMap ().template cast<double> (); },
              [&] (std::size_t i) { return tgt[it[i]].getVector3fMap ().template cast<double> (); }, m);
  }
  void
  estimateRigidTransformation (const pcl::PointCloud<PointSource>& src, const pcl::PointCloud<PointTarget>& tgt,
                               const pcl::Correspondences& c, Matrix4& m) const override
  {
    estimate (c.size (), [&] (std::size_t i) { return src[c[i].index_query].getVector3fMap ().template cast<double> (); },
              [&] (std::size_t i) { return tgt[c[i].index_match].getVector3fMap ().template cast<double> (); }, m);
  }

private:
  void
  estimate (std::size_t n, const std::function<Eigen::Vector3d (std::size_t)>& s, const std::function<Eigen::Vector3d (std::size_t)>& t,
            Matrix4& m) const
  {
    m.setIdentity ();
    if (n < 3) return;
    Eigen::Vector3d cs = Eigen::Vector3d::Zero (), ct = Eigen::Vector3d::Zero ();
    for (std::size_t i = 0; i < n; ++i) {
      cs += s (i);
      ct += t (i);
    }
    cs /= static_cast<double> (n);
    ct /= static_cast<double> (n);
    Eigen::Matrix3d h = Eigen::Matrix3d::Zero ();
    for (std::size_t i = 0; i < n; ++i) h += (s (i) - cs) * (t (i) - ct).transpose ();
    const Eigen::JacobiSVD<Eigen::Matrix3d> svd (h, Eigen::ComputeFullU | Eigen::ComputeFullV);
    Eigen::Matrix3d d = Eigen::Matrix3d::Identity ();
    d (2, 2) = (svd.matrixV () * svd.matrixU ().transpose ()).determinant () < 0 ? -1.0 : 1.0;
    const Eigen::Matrix3d r = svd.matrixV () * d * svd.matrixU ().transpose ();
    m.template topLeftCorner<3, 3> () = r.cast<Scalar> ();
    m.template block<3, 1> (0, 3) = (ct - r * cs).cast<Scalar> ();
  }
};

/** \brief pcl::IterativeClosestPoint with every setter, getter and convergence criterion inherited
 *  unchanged, whose correspondences come from one batched, distance-capped device query per iteration
 *  (MultiGpuCorrespondenceEstimation: the target's grid is built once per target, not per align() or
 *  per iteration) and whose rigid update is computed in double (TransformationEstimationDouble).
 *
 *  getFitnessScore() of pcl::Registration is not virtual: getFitnessScoreFast() gives the same number
 *  (mean squared distance of the source, under the final transformation, to its nearest target point,
 *  over the pairs within max_range) from one batched query.
 *
 *  Still to come (see the ICP issue): the whole loop on the devices, point to plane, and recentring in
 *  double for scans far from the origin. */
template <typename PointSource, typename PointTarget, typename Scalar = float>
class MultiGpuIcp : public pcl::IterativeClosestPoint<PointSource, PointTarget, Scalar>
{
public:
  using Ptr = shared_ptr<MultiGpuIcp>;
  using ConstPtr = shared_ptr<const MultiGpuIcp>;

  MultiGpuIcp ()
  {
    this->reg_name_ = "MultiGpuIcp";
    // Registration::initCompute indexes the target with tree_ and hands it to the correspondence
    // estimation: make both device searches, so the target is indexed once, on the devices.
    this->tree_.reset (new MultiGpuKdSearch<PointTarget>);
    this->tree_reciprocal_.reset (new MultiGpuKdSearch<PointSource>);
    ce_.reset (new MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>);
    this->correspondence_estimation_ = ce_;
    this->transformation_estimation_.reset (new TransformationEstimationDouble<PointSource, PointTarget, Scalar>);
  }

  /** \brief Devices to run on (the process-wide default pool when never set or null). */
  void
  setDevicePool (DevicePool::Ptr pool)
  {
    ce_->setDevicePool (pool);
    if (auto t = std::dynamic_pointer_cast<MultiGpuKdSearch<PointTarget>> (this->tree_)) t->setDevicePool (pool);
    if (auto t = std::dynamic_pointer_cast<MultiGpuKdSearch<PointSource>> (this->tree_reciprocal_)) t->setDevicePool (pool);
    pool_ = std::move (pool);
  }

  /** \brief Bidirectional correspondences (Scanalyze's, the paper's 5.3): each cloud in turn query and
   *  reference, the union of both directions. Takes precedence over reciprocal correspondences. */
  void
  setUseBidirectionalCorrespondences (bool on)
  {
    ce_->setBidirectional (on);
    if (on) this->setUseReciprocalCorrespondences (false);
  }
  bool getUseBidirectionalCorrespondences () const { return ce_->getBidirectional (); }

  /** \brief As pcl::IterativeClosestPoint::setInputTarget, and the target's grid is built here, once:
   *  later align() calls (and their iterations) reuse it. Call it again after changing the target. */
  void
  setInputTarget (const typename pcl::Registration<PointSource, PointTarget, Scalar>::PointCloudTargetConstPtr& cloud) override
  {
    pcl::IterativeClosestPoint<PointSource, PointTarget, Scalar>::setInputTarget (cloud);
    if (!this->target_) return;
    auto tree = std::dynamic_pointer_cast<MultiGpuKdSearch<PointTarget>> (this->tree_);
    if (!tree) return; // a user-set search method: PCL's own rebuild rules apply
    tree->setInputCloud (this->target_);
    this->setSearchMethodTarget (tree, true);
  }

  /** \brief pcl::Registration::getFitnessScore (max_range), from one batched query. */
  double
  getFitnessScoreFast (double max_range = std::numeric_limits<double>::max ())
  {
    pcl::PointCloud<PointSource> moved;
    pcl::transformPointCloud (*this->input_, moved, this->final_transformation_);
    auto tree = std::dynamic_pointer_cast<MultiGpuKdSearch<PointTarget>> (this->tree_);
    if (!tree || tree->getInputCloud () != this->target_) {
      tree.reset (new MultiGpuKdSearch<PointTarget>);
      tree->setDevicePool (pool_);
      tree->setInputCloud (this->target_);
    }
    std::vector<float> xyz (3 * moved.size ());
    for (std::size_t i = 0; i < moved.size (); ++i)
      for (int a = 0; a < 3; ++a) xyz[3 * i + a] = moved[i].data[a];
    KnnResult nn;
    tree->nearestKSearchRaw (xyz.data (), moved.size (), 3 * sizeof (float), 1, nn);
    double sum = 0.0;
    std::size_t count = 0;
    for (std::size_t i = 0; i < moved.size (); ++i)
      if (nn.n_queries && nn.counts[i] > 0 && nn.distRow (i)[0] <= max_range) {
        sum += nn.distRow (i)[0];
        ++count;
      }
    return count ? sum / static_cast<double> (count) : std::numeric_limits<double>::max ();
  }

  /** \brief The correspondence estimation in use (for its batches() count). */
  const typename MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>::Ptr& correspondenceEstimation () const { return ce_; }

protected:
  typename MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>::Ptr ce_;
  DevicePool::Ptr pool_;
};

} // namespace multigpu
} // namespace pcl
