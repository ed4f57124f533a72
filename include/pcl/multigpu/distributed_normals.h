/** \file distributed_normals.h
 *  \brief DistributedNormalEstimation: normals, and optionally their consistent orientation, of a cloud
 *  split across the ranks of a Communicator (MPI processes through runtime/comm_mpi.h, or in-process
 *  ranks): each rank gives its share of the points and gets the normals of its share.
 *
 *  Why not pcl::Feature: compute() is collective (every rank must call it, in the same order), and its
 *  input is a share, not a cloud with indices and a search surface. The neighbourhoods are those of the
 *  whole cloud (every rank's share one after another), so the normals are MultiGpuNormalEstimation's on
 *  the whole cloud with setKSearch, and the orientation its setConsistentOrientation()'s, bit for bit on
 *  the CPU backend, for any number of ranks (normals/partitioned_normals.h,
 *  orientation/partitioned_orientation.h). setRadiusSearch here caps the k neighbours (the engine's
 *  selfNormals with k and a radius); a neighbourhood of every point within a radius alone (PCL's
 *  setRadiusSearch without a k) is not offered: its sums run in the grid's order, which partitions do not
 *  keep. */
#pragma once

#include <pcl/point_cloud.h>

#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "pcl_multigpu/knn/partitioned_knn.h"
#include "pcl_multigpu/normals/partitioned_normals.h"
#include "pcl_multigpu/orientation/partitioned_orientation.h"
#include "pcl_multigpu/runtime/comm.h"
#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {

/** \brief Normals of the ranks' shares of one cloud; see the file's description. compute() is
 *  collective over the communicator and throws on every rank when one rank's input is bad. */
template <typename PointInT, typename PointOutT>
class DistributedNormalEstimation
{
public:
  using Ptr = shared_ptr<DistributedNormalEstimation<PointInT, PointOutT>>;
  using PointCloudIn = pcl::PointCloud<PointInT>;
  using PointCloudOut = pcl::PointCloud<PointOutT>;

  /** \brief Over a communicator (this process alone when null) and this rank's device pool (the default
   *  pool when null). */
  explicit DistributedNormalEstimation (Communicator::Ptr comm = nullptr, DevicePool::Ptr pool = nullptr)
    : comm_ (comm ? std::move (comm) : selfCommunicator ()), pool_ (pool ? std::move (pool) : defaultDevicePool ())
  {}

  void setCommunicator (Communicator::Ptr comm) { comm_ = comm ? std::move (comm) : selfCommunicator (); }
  Communicator::Ptr getCommunicator () const { return comm_; }
  void setDevicePool (DevicePool::Ptr pool) { pool_ = pool ? std::move (pool) : defaultDevicePool (); }
  DevicePool::Ptr getDevicePool () const { return pool_; }
  /** \brief How the points are partitioned and kept (out of core under a device memory budget, ...). */
  void setPartitionOptions (const PartitionOptions& options) { options_ = options; }
  const PartitionOptions& getPartitionOptions () const { return options_; }

  /** \brief This rank's share of the cloud (kept by pointer, as PCL's setInputCloud does). */
  void setInputCloud (const typename PointCloudIn::ConstPtr& cloud) { input_ = cloud; }
  typename PointCloudIn::ConstPtr getInputCloud () const { return input_; }
  /** \brief Neighbours per normal (k >= 1; 16 unless set). */
  void setKSearch (int k) { k_ = k; }
  int getKSearch () const { return k_; }
  /** \brief A cap on the neighbours' distance (0 or infinity: none): at most k within it. */
  void setRadiusSearch (double radius) { radius_ = radius; }
  double getRadiusSearch () const { return radius_; }
  /** \brief The viewpoint the normals are flipped toward, as PCL's (the origin unless set). */
  void
  setViewPoint (float vpx, float vpy, float vpz)
  {
    vp_[0] = vpx;
    vp_[1] = vpy;
    vp_[2] = vpz;
  }
  /** \brief After the normals, orient them consistently over the whole cloud's kNN graph (as
   *  MultiGpuNormalEstimation::setConsistentOrientation). */
  void
  setConsistentOrientation (bool enable, const OrientationOptions& options = OrientationOptions ())
  {
    orient_ = enable;
    orient_options_ = options;
  }
  bool getConsistentOrientation () const { return orient_; }
  /** \brief What the orientation of the last compute() did (its counts over all ranks; empty when off). */
  const OrientationResult& getOrientationResult () const { return orient_result_; }

  /** \brief Collective: the normals of this rank's share, one a point in its order (NaN where fewer than
   *  3 neighbours, or for a NaN point): normal_x..z and curvature set, other fields as PCL leaves them
   *  (the output's header and size follow the input). */
  void
  compute (PointCloudOut& output)
  {
    const bool no_input = !input_;
    if (comm_->anyRank (no_input)) throw InvalidArgument ("pcl_multigpu: DistributedNormalEstimation::compute: a rank has no input cloud");
    if (comm_->anyRank (k_ < 1))
      throw InvalidArgument ("pcl_multigpu: DistributedNormalEstimation needs setKSearch (k >= 1) on every rank; a radius alone is not "
                             "offered across ranks (setRadiusSearch caps the k neighbours)");
    if (comm_->anyRank (orient_ && orient_options_.k < 1))
      throw InvalidArgument ("pcl_multigpu: DistributedNormalEstimation: the orientation needs k >= 1");
    const float radius = radius_ > 0.0 && std::isfinite (radius_) ? static_cast<float> (radius_) : std::numeric_limits<float>::infinity ();
    index_ = std::make_unique<PartitionedKnnIndex> (pool_, comm_);
    index_->setOptions (options_);
    const float* xyz = input_->empty () ? nullptr : &(*input_)[0].x;
    index_->build (xyz, input_->size (), sizeof (PointInT), std::max (k_, orient_ ? orient_options_.k + 1 : 0));
    std::vector<float> rows;
    orient_result_ = OrientationResult ();
    if (orient_)
      orient_result_ = partitionedOrientedNormals (*index_, xyz, sizeof (PointInT), k_, radius, vp_, rows, orient_options_);
    else
      partitionedSelfNormals (*index_, xyz, sizeof (PointInT), k_, radius, vp_, rows);
    output.header = input_->header;
    output.resize (input_->size ());
    output.width = static_cast<std::uint32_t> (input_->size ());
    output.height = 1;
    bool dense = true;
    for (std::size_t i = 0; i < input_->size (); ++i) {
      PointOutT& p = output[i];
      p.normal_x = rows[4 * i];
      p.normal_y = rows[4 * i + 1];
      p.normal_z = rows[4 * i + 2];
      p.curvature = rows[4 * i + 3];
      dense = dense && std::isfinite (rows[4 * i]);
    }
    output.is_dense = dense;
  }

  /** \brief Global index of this rank's first point (after compute()). */
  std::uint64_t localOffset () const { return index_ ? index_->localOffset () : 0; }
  /** \brief The engine's index of the last compute() (its partition and costs). */
  const PartitionedKnnIndex* engine () const { return index_.get (); }

private:
  Communicator::Ptr comm_;
  DevicePool::Ptr pool_;
  PartitionOptions options_;
  typename PointCloudIn::ConstPtr input_;
  int k_ = 16;
  double radius_ = 0.0;
  float vp_[3] = {0.f, 0.f, 0.f};
  bool orient_ = false;
  OrientationOptions orient_options_;
  OrientationResult orient_result_;
  std::unique_ptr<PartitionedKnnIndex> index_;
};

} // namespace multigpu
} // namespace pcl
