/** \file partitioned_icp.h
 *  \brief PartitionedIcpEngine: IcpEngine's iteration (icp_engine.h) over clouds split across the ranks
 *  of a Communicator (issue 29). Each rank holds its share of the source and of the target; both are
 *  PartitionedKnnIndex-es (global indices: the ranks' shares one after another).
 *
 *  The correspondences are IcpEngine's, pair for pair: the same recentring (the target's bounding-box
 *  centre over all ranks), the same float transforms, the nearest target point by (squared distance,
 *  global index) under the same cap, the same reciprocal check and bidirectional rule; a pair's far end
 *  (its point, its normal) is asked of the rank that holds it.
 *
 *  The sums are exact: every term (a double, icpTerms) is rounded once to a fixed-point integer on a grid
 *  of 2^-s, s chosen per sum from bounds every rank computes alike (the clouds' extents and the
 *  transform), and the integers are added in 128 bits, within a rank and across the ranks. Integer
 *  addition does not depend on its order, so the sums, and the pose solved from them, are the same bits
 *  for every number of ranks, devices and threads. They differ from IcpEngine's double sums by rounding
 *  (within 2^-62 of each sum's bound a term): the pairs are the same, the pose the same to about 1e-12. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <vector>

#include "pcl_multigpu/icp/icp_engine.h"
#include "pcl_multigpu/knn/partitioned_knn.h"
#include "pcl_multigpu/runtime/comm.h"

namespace pcl {
namespace multigpu {

class PartitionedIcpEngine
{
public:
  /** \brief On this rank's pool (the default pool when null) and a communicator (this process alone
   *  when null). */
  explicit PartitionedIcpEngine (DevicePool::Ptr pool = nullptr, Communicator::Ptr comm = nullptr);

  /** \brief How the two indexes are partitioned and kept (from the next setTarget() / setSource()). */
  void setPartitionOptions (const PartitionOptions& options) { options_ = options; }
  /** \brief Neighbours for the target normals that point to plane estimates when none are given (16). */
  void setNormalK (int k) { normal_k_ = k; }

  /** \brief Collective: this rank's share of the reference cloud (normals optional, as IcpEngine's). */
  void setTarget (const float* xyz, std::size_t n, std::size_t stride, const float* normals = nullptr, std::size_t normal_stride = 0);
  /** \brief Collective: this rank's share of the moving cloud (after setTarget()). */
  void setSource (const float* xyz, std::size_t n, std::size_t stride);

  /** \brief Collective: IcpEngine::step over all ranks' points; the same IcpStep on every rank. */
  IcpStep step (const double T[16], double max_distance, IcpMode mode, bool plane);

  /** \brief The recentring centre (the same on every rank). */
  const double* centre () const { return centre_; }

private:
  void ensureNormals ();

  DevicePool::Ptr pool_;
  Communicator::Ptr comm_;
  PartitionOptions options_;
  std::unique_ptr<PartitionedKnnIndex> target_, source_;
  std::vector<float> target_xyz_, source_xyz_; ///< this rank's shares, recentred, packed
  std::vector<float> target_normals_;          ///< this rank's target normals (3 a point), once known
  bool given_normals_ = false, have_normals_ = false;
  int normal_k_ = 16;
  double centre_[3] = {0, 0, 0};
  float target_bound_ = 0.f, source_bound_ = 0.f, normal_bound_ = 0.f; ///< largest |coordinate| over all ranks
};

} // namespace multigpu
} // namespace pcl
