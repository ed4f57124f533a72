/** \file gabriel_taubin_filter.h
 *  \brief GabrielTaubinFilter: elliptic Gabriel Taubin smoothing of a point cloud (Agathos et al.; the
 *  paper's Section 4.1, Algorithm 5, Equation 1) as a pcl::Filter, on the device pool. */
#pragma once

#include <pcl/filters/filter.h>

#include <functional>
#include <limits>
#include <memory>

#include "pcl_multigpu/knn/partitioned_knn.h"
#include "pcl_multigpu/runtime/comm.h"
#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/smoothing/taubin_smoother.h"

namespace pcl {
namespace multigpu {

/** \brief Smooths the xyz of a cloud; every other field is copied from the input unchanged, organized
 *  clouds stay organized, NaN points pass through untouched (and are nobody's neighbour).
 *
 *  Neighbourhoods: the elliptic Gabriel neighbours (EGN) among the k nearest (setKSearch, default 40):
 *  p_j stays a neighbour of p_i unless another of p_i's k nearest lies strictly inside the ellipsoid whose
 *  axis is the segment p_i p_j and whose other two semi-axes are alpha times its half-length (setAlpha,
 *  in (0, 1]; default 0.65, the authors' recommendation for point clouds: about 11 neighbours at k = 40
 *  on the noisy spheres of bench/NOTES-smoothing.md; the paper's runs use 0.25, which keeps about 30
 *  there). The exact test, its source (isEllipicGabrielNeighbor of agalex1974/MultiGPUEGTSmoothing) and
 *  where it differs are written in pcl_multigpu/smoothing/gabriel_kernel.h. They are computed once per filter() call, on the devices.
 *
 *  Iterations (setIterations, default 100): a pass p_i += lambda * L(p_i), then a pass with mu, where
 *  L(p_i) = sum_j w_ij (p_j - p_i) / sum_j w_ij over EGN(p_i) and w_ij = exp(-|p_i - p_j|^2 / sigma^2).
 *  Defaults lambda = 0.63, mu = -0.64 (the authors' code). The paper writes w_ij = exp(-|p_i - p_j|^2)
 *  on raw coordinates, which depends on the scan's unit; here sigma is explicit (setSigma): 0 (the
 *  default) takes 2 x the mean EGN edge length of the input, measured best of 1x, 1.5x, 2x and 3x on noisy
 *  spheres and tori (bench/NOTES-smoothing.md); +infinity gives uniform weights.
 *
 *  With setIndices(), the graph and the smoothing use the indexed points only and only they move; the
 *  output is still the whole input cloud. Multi-device runs give the same result bit for bit as one
 *  device of the same backend (see TaubinSmoother).
 *
 *  Across ranks (setCommunicator): each rank's input (its indexed points) is its share of one cloud, the
 *  ranks' shares one after another; filter() is then collective (every rank calls it, each with an input
 *  cloud, possibly empty) and each rank gets its share smoothed as one process's filter of the whole cloud
 *  on one CPU device would smooth it, bit for bit (PartitionedSmoother: the neighbourhoods from a
 *  PartitionedKnnIndex, the passes on the host with each pass's halo exchanged between the ranks). A
 *  rank without an input cloud returns from pcl::Filter::filter() before the collective work, which
 *  leaves the others waiting: give every rank a cloud. */
template <typename PointT>
class GabrielTaubinFilter : public pcl::Filter<PointT>
{
public:
  using Ptr = shared_ptr<GabrielTaubinFilter<PointT>>;
  using ConstPtr = shared_ptr<const GabrielTaubinFilter<PointT>>;
  using PointCloud = typename pcl::Filter<PointT>::PointCloud;

  GabrielTaubinFilter () { this->filter_name_ = "GabrielTaubinFilter"; }

  /** \brief Neighbours the elliptic Gabriel test chooses from (1..127). */
  void setKSearch (int k) { k_ = k; }
  int getKSearch () const { return k_; }
  /** \brief Aspect ratio of the Gabriel ellipsoid, in (0, 1]. */
  void setAlpha (float alpha) { alpha_ = alpha; }
  float getAlpha () const { return alpha_; }
  void setLambda (float lambda) { lambda_ = lambda; }
  float getLambda () const { return lambda_; }
  void setMu (float mu) { mu_ = mu; }
  float getMu () const { return mu_; }
  /** \brief Taubin iterations (each a lambda pass and a mu pass). */
  void setIterations (int iterations) { iterations_ = iterations; }
  int getIterations () const { return iterations_; }
  /** \brief Gaussian weight scale in the cloud's unit; 0: 2 x the mean EGN edge length; inf: uniform. */
  void setSigma (double sigma) { sigma_ = sigma; }
  double getSigma () const { return sigma_; }
  /** \brief Called with (iterations done, iterations asked) about every 1% of a run. */
  void setProgressCallback (SmoothProgress callback) { progress_ = std::move (callback); }
  /** \brief Devices to run on (the process-wide default pool when never set or null). */
  void setDevicePool (DevicePool::Ptr pool) { pool_ = std::move (pool); }
  DevicePool::Ptr getDevicePool () const { return pool_; }

  /** \brief Smooth across the ranks of comm (null: this process alone, the default): see the class's
   *  description. */
  void setCommunicator (Communicator::Ptr comm) { comm_ = std::move (comm); }
  Communicator::Ptr getCommunicator () const { return comm_; }
  /** \brief How the ranks' points are partitioned for the neighbourhoods (with a communicator). */
  void setPartitionOptions (const PartitionOptions& options) { partition_options_ = options; }
  const PartitionOptions& getPartitionOptions () const { return partition_options_; }

  /** \brief Times and exchange volume of the last filter() call (across ranks: this rank's passes in
   *  smooth_ms, its exchanges in exchange_ms, its ghosts in halo_points). */
  const SmoothTimings& getTimings () const { return timings_; }
  /** \brief Directed EGN edges (over all ranks) and the sigma used by the last filter() call. */
  std::size_t getEdges () const { return edges_; }
  double getSigmaUsed () const { return sigma_used_; }

protected:
  void applyFilter (PointCloud& output) override;

  int k_ = 40;
  float alpha_ = 0.65f;
  float lambda_ = 0.63f;
  float mu_ = -0.64f;
  int iterations_ = 100;
  double sigma_ = 0.0;
  SmoothProgress progress_;
  DevicePool::Ptr pool_;
  Communicator::Ptr comm_;
  PartitionOptions partition_options_;
  SmoothTimings timings_;
  std::size_t edges_ = 0;
  double sigma_used_ = 0.0;
};

} // namespace multigpu
} // namespace pcl

#ifdef PCL_NO_PRECOMPILE
#include "pcl/multigpu/impl/gabriel_taubin_filter.hpp"
#endif
