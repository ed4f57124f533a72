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
#include <memory>

#include "pcl/multigpu/correspondence_estimation.h"
#include "pcl_multigpu/icp/icp_engine.h"
#include "pcl_multigpu/icp/partitioned_icp.h"
#include "pcl_multigpu/runtime/comm.h"
#include "pcl_multigpu/runtime/error.h"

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
 *  unchanged, whose loop runs on the device pool (IcpEngine): the target's grid is built once per
 *  setInputTarget() and the source's once per align(); each iteration is one device pass that finds the
 *  correspondences (1-NN with the maximum correspondence distance as the search cap, one-way, reciprocal
 *  or bidirectional) and reduces the sums of the closed-form update in double, in a fixed order, so the
 *  transform is the same bit for bit for every split of devices. Convergence is decided by the inherited
 *  DefaultConvergenceCriteria with PCL's settings (max iterations, transformation epsilon, rotation
 *  epsilon, euclidean fitness epsilon); its MSE is the device-side mean squared correspondence distance
 *  (it reaches the criteria as a single summary correspondence: the per-pair list never leaves the
 *  devices). Both clouds are recentred in double before they become float, so scans far from the origin
 *  register as well as at the origin. setUsePointToPlane(true) minimises point-to-plane distances, with
 *  the target's normals when PointTarget has them, else estimated once on the devices (setNormalK).
 *
 *  Where the device loop cannot express the configuration (correspondence rejectors, a user-set
 *  correspondence or transformation estimation), align() runs PCL's own loop, with the batched device
 *  correspondences where they are ours.
 *
 *  Where it may stop elsewhere than PCL: the transformation test (cos of the update's rotation >= 1 -
 *  epsilon, from the Scalar matrix's trace) sits at float resolution: it passes only once the update's
 *  rotation rounds to none, about 0.014 degrees. PCL's update is float Umeyama, whose trace carries ~1e-7
 *  of rounding (its cos - 1 reads 0 or even +1.2e-7 for a true -2.4e-7); ours is solved in double and then
 *  rounded, so it passes later. Where ICP converges this makes no difference (0.00000 degrees on the bunny
 *  and Velodyne pairs). Where point to point still slides, ~0.04 degrees an iteration (two overlapping views
 *  of a smooth blob, 60k points, distance 0.2, epsilon 1e-8), PCL stops on rounding at iteration 46 and
 *  ours runs to 60: 0.45 degrees apart. Feeding the test PCL's float rotation only draws another sample of
 *  that rounding (0.0004 degrees on that pair, 0.11 and 0.13 on two others, and 1.8e-4 off on bun0/bun4),
 *  so it is not done: for a pose that does not depend on rounding, give a rotation epsilon
 *  (setTransformationRotationEpsilon) above float resolution, e.g. 1 - 1e-6, or more iterations.
 *
 *  getFitnessScore() of pcl::Registration is not virtual: getFitnessScoreFast() gives the same number
 *  (mean squared distance of the source, under the final transformation, to its nearest target point,
 *  over the pairs within max_range) from one batched query.
 *
 *  Across ranks (issue 29), opt in with setCommunicator(): each rank then gives its share of the source
 *  and of the target, align() is collective, and the loop runs on a PartitionedIcpEngine (icp/partitioned_icp.h):
 *  the same pairs as one process, sums exact in 128-bit fixed point, so every rank gets the same final
 *  transformation, bit for bit whatever the number of ranks (and within about 1e-9 of this class's own
 *  in one process). The device loop's configuration only (no rejectors, no user-set estimation). */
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
   *  reference, the union of both directions. Takes precedence over reciprocal correspondences.
   *
   *  Which rule for which clouds (bench/icp_modes, bench/RESULTS.md): where the two clouds overlap only in
   *  part, as two views of a turntable scan do, the points of each cloud beyond the other's edge still
   *  find a partner within the maximum distance, on that edge, and pull the pose toward it. One-way takes
   *  these pairs from the source's side; bidirectional adds the target's: twice the pull. Reciprocal keeps
   *  mutual nearest pairs only, and an edge point is rarely the mutual nearest of a point beyond it. On the
   *  Stanford bunny's scans (7 pairs 34-59 degrees apart, 6-25% of the pairs at the true pose longer than
   *  2 mm; maximum distance 10 mm), a run started at the true pose walks off it by a median 1.44 degrees
   *  bidirectional, 1.08 one-way and 0.06 reciprocal; from 5 degrees and 5 mm off, the medians are 1.46,
   *  1.10 and 0.27 degrees (PCL's own one-way and reciprocal: 1.10 and 0.26). With a maximum distance of
   *  3 mm, near the scans' spacing, the pull is smaller and the order the same (0.27 / 0.18 / 0.05 from the
   *  truth). So: reciprocal for partial overlaps; bidirectional where each cloud lies within the other's
   *  coverage (a scan against a model, two scans of one surface: every pair then lies in the overlap and
   *  the union weighs both clouds' samplings alike). */
  void
  setUseBidirectionalCorrespondences (bool on)
  {
    ce_->setBidirectional (on);
    if (on) this->setUseReciprocalCorrespondences (false);
  }
  bool getUseBidirectionalCorrespondences () const { return ce_->getBidirectional (); }

  /** \brief As pcl::IterativeClosestPoint::setInputTarget. The target's grids (the search method's, here,
   *  and the device loop's, on the first align()) are built once per target: later align() calls and
   *  their iterations reuse them. Call it again after changing the target's points. */
  void
  setInputTarget (const typename pcl::Registration<PointSource, PointTarget, Scalar>::PointCloudTargetConstPtr& cloud) override
  {
    pcl::IterativeClosestPoint<PointSource, PointTarget, Scalar>::setInputTarget (cloud);
    engine_has_target_ = false;
    if (!this->target_) return;
    auto tree = std::dynamic_pointer_cast<MultiGpuKdSearch<PointTarget>> (this->tree_);
    if (!tree) return; // a user-set search method: PCL's own rebuild rules apply
    // For PCL's loop and getFitnessScore(), which read tree_ directly.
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

  /** \brief Run align() across the ranks of comm (see the class comment; null: this process alone, the
   *  default). Every rank gives its share of the source and of the target and calls align(). */
  void
  setCommunicator (Communicator::Ptr comm)
  {
    comm_ = std::move (comm);
    partitioned_.reset ();
  }
  Communicator::Ptr getCommunicator () const { return comm_; }

  /** \brief Minimise point-to-plane instead of point-to-point distances (device loop only). */
  void setUsePointToPlane (bool on) { point_to_plane_ = on; }
  bool getUsePointToPlane () const { return point_to_plane_; }
  /** \brief Neighbours for the target normals when PointTarget has none (default 16). */
  void
  setNormalK (int k)
  {
    normal_k_ = k;
    engine_.setNormalK (k);
    if (partitioned_) partitioned_->setNormalK (k);
  }
  /** \brief Called after each iteration of the device loop with (iterations done, the maximum), on the
   *  calling thread (a tool's progress bar; none by default). It may stop before the maximum: converged. */
  void setIterationCallback (std::function<void (int, int)> callback) { iteration_callback_ = std::move (callback); }
  /** \brief Iterations of the last align(). */
  int iterations () const { return this->nr_iterations_; }
  /** \brief Whether the last align() ran the device loop (false: PCL's loop, see the class comment). */
  bool usedDeviceLoop () const { return used_device_loop_; }
  /** \brief Milliseconds of each iteration of the last align() (device loop). */
  const std::vector<double>& iterationTimes () const { return iteration_ms_; }
  /** \brief Of each, the correspondences and their sums on the devices (the rest is the host's solve). */
  const std::vector<double>& iterationSearchTimes () const { return iteration_search_ms_; }
  /** \brief Correspondences of the last iteration of the last align() (device loop). */
  std::size_t lastCorrespondenceCount () const { return last_pairs_; }

  /** \brief The correspondence estimation in use (for its batches() count). */
  const typename MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>::Ptr& correspondenceEstimation () const { return ce_; }

protected:
  using Matrix4 = typename pcl::Registration<PointSource, PointTarget, Scalar>::Matrix4;
  using PointCloudSource = typename pcl::Registration<PointSource, PointTarget, Scalar>::PointCloudSource;

  void
  computeTransformation (PointCloudSource& output, const Matrix4& guess) override
  {
    used_device_loop_ = false;
    iteration_ms_.clear ();
    iteration_search_ms_.clear ();
    const bool ours = this->correspondence_estimation_ == ce_ && this->correspondence_rejectors_.empty () &&
                      std::dynamic_pointer_cast<TransformationEstimationDouble<PointSource, PointTarget, Scalar>> (this->transformation_estimation_);
    if (!ours && comm_) {
      PCL_ERROR ("[pcl::%s::computeTransformation] across ranks, correspondence rejectors and user-set estimations are not offered.\n",
                 this->getClassName ().c_str ());
      throw InvalidArgument ("pcl_multigpu: MultiGpuIcp across ranks runs the device loop only (no rejectors, no user-set estimation)");
    }
    if (!ours) {
      auto tree = std::dynamic_pointer_cast<MultiGpuKdSearch<PointTarget>> (this->tree_);
      if (tree && tree->getInputCloud () != this->target_) {
        tree->setInputCloud (this->target_);
        this->correspondence_estimation_->setSearchMethodTarget (tree, true);
      }
      pcl::IterativeClosestPoint<PointSource, PointTarget, Scalar>::computeTransformation (output, guess);
      return;
    }
    used_device_loop_ = true;
    if (comm_) {
      if (!partitioned_) {
        partitioned_ = std::make_unique<PartitionedIcpEngine> (pool_, comm_);
        partitioned_->setNormalK (normal_k_);
      }
      engine_has_target_ = false; // every align() gives the partitioned engine its target, on every rank alike
    }
    if (engine_.getDevicePool () != (pool_ ? pool_ : defaultDevicePool ())) {
      engine_.setDevicePool (pool_);
      engine_has_target_ = false;
    }
    if (engine_target_ != this->target_.get () || engine_target_size_ != this->target_->size () || !engine_has_target_) {
      std::vector<float> normals;
      if constexpr (pcl::traits::has_normal_v<PointTarget>) {
        normals.resize (3 * this->target_->size ());
        for (std::size_t i = 0; i < this->target_->size (); ++i)
          for (int a = 0; a < 3; ++a) normals[3 * i + a] = (*this->target_)[i].normal[a];
      }
      if (comm_)
        partitioned_->setTarget (reinterpret_cast<const float*> (this->target_->data ()), this->target_->size (), sizeof (PointTarget),
                                 normals.empty () ? nullptr : normals.data (), 3 * sizeof (float));
      else
        engine_.setTarget (reinterpret_cast<const float*> (this->target_->data ()), this->target_->size (), sizeof (PointTarget),
                           normals.empty () ? nullptr : normals.data (), 3 * sizeof (float));
      engine_target_ = this->target_.get ();
      engine_target_size_ = this->target_->size ();
      engine_has_target_ = true;
    }
    // The source points at the indices.
    const pcl::Indices& idx = *this->indices_;
    std::vector<float> src (3 * idx.size ());
    for (std::size_t t = 0; t < idx.size (); ++t)
      for (int a = 0; a < 3; ++a) src[3 * t + a] = (*this->input_)[static_cast<std::size_t> (idx[t])].data[a];
    if (comm_) partitioned_->setSource (src.data (), idx.size (), 3 * sizeof (float));
    else engine_.setSource (src.data (), idx.size (), 3 * sizeof (float));

    this->nr_iterations_ = 0;
    this->converged_ = false;
    this->final_transformation_ = guess;
    this->transformation_ = Matrix4::Identity ();
    auto& cc = this->convergence_criteria_;
    cc->setMaximumIterations (this->max_iterations_);
    cc->setRelativeMSE (this->euclidean_fitness_epsilon_);
    cc->setTranslationThreshold (this->transformation_epsilon_);
    if (this->transformation_rotation_epsilon_ > 0) cc->setRotationThreshold (this->transformation_rotation_epsilon_);
    else cc->setRotationThreshold (1.0 - this->transformation_epsilon_);
    const IcpMode mode = ce_->getBidirectional () ? kIcpBidirectional : (this->use_reciprocal_correspondence_ ? kIcpReciprocal : kIcpOneWay);
    double T[16];
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) T[4 * i + j] = static_cast<double> (guess (i, j));
    do {
      this->previous_transformation_ = this->transformation_;
      const IcpStep st = comm_ ? partitioned_->step (T, this->corr_dist_threshold_, mode, point_to_plane_)
                               : engine_.step (T, this->corr_dist_threshold_, mode, point_to_plane_);
      iteration_ms_.push_back (st.ms);
      iteration_search_ms_.push_back (st.search_ms);
      last_pairs_ = st.pairs;
      if (st.pairs < this->min_number_correspondences_ || !st.solved) {
        PCL_ERROR ("[pcl::%s::computeTransformation] Not enough correspondences found. Relax your threshold parameters.\n",
                   this->getClassName ().c_str ());
        cc->setConvergenceState (pcl::registration::DefaultConvergenceCriteria<Scalar>::CONVERGENCE_CRITERIA_NO_CORRESPONDENCES);
        this->converged_ = false;
        break;
      }
      icpCompose (st.delta, T, T);
      for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j) {
          this->transformation_ (i, j) = static_cast<Scalar> (st.delta[4 * i + j]);
          this->final_transformation_ (i, j) = static_cast<Scalar> (T[4 * i + j]);
        }
      // The criteria read the MSE from the correspondences: one summary entry carries it.
      this->correspondences_->assign (1, pcl::Correspondence (0, 0, static_cast<float> (st.mse)));
      ++this->nr_iterations_;
      this->converged_ = static_cast<bool> (*cc);
      if (iteration_callback_) iteration_callback_ (this->nr_iterations_, this->max_iterations_);
    } while (cc->getConvergenceState () == pcl::registration::DefaultConvergenceCriteria<Scalar>::CONVERGENCE_CRITERIA_NOT_CONVERGED);
    output = *this->input_;
    this->transformCloud (*this->input_, output, this->final_transformation_);
  }

  typename MultiGpuCorrespondenceEstimation<PointSource, PointTarget, Scalar>::Ptr ce_;
  DevicePool::Ptr pool_;
  IcpEngine engine_;
  Communicator::Ptr comm_;                          ///< set: align() across its ranks
  std::unique_ptr<PartitionedIcpEngine> partitioned_; ///< the loop's engine across ranks
  int normal_k_ = 16;
  const void* engine_target_ = nullptr;
  std::size_t engine_target_size_ = 0;
  bool engine_has_target_ = false;
  bool point_to_plane_ = false;
  bool used_device_loop_ = false;
  std::vector<double> iteration_ms_;
  std::vector<double> iteration_search_ms_;
  std::size_t last_pairs_ = 0;
  std::function<void (int, int)> iteration_callback_;
};

} // namespace multigpu
} // namespace pcl
