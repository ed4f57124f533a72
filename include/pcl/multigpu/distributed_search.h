/** \file distributed_search.h
 *  \brief DistributedKdSearch: PCL's batch kNN and radius search over a cloud split across the ranks of
 *  a Communicator (MPI processes through runtime/comm_mpi.h, or in-process ranks), each rank giving its
 *  share of the points and of the queries and getting the rows of its queries.
 *
 *  Why a type of its own and not a setter on MultiGpuKdSearch: every call here is collective (each rank
 *  must make it, in the same order), and PCL's classes call a search per point, from their own loops, on
 *  one process. A MultiGpuKdSearch handed a communicator would deadlock the first NormalEstimation that
 *  used it. So the distributed search offers PCL's batch signatures only, and says in its name that it is
 *  not a pcl::search::Search.
 *
 *  The answers are the single-process ones bit for bit: the rows of MultiGpuKdSearch on the whole cloud
 *  (the ranks' shares one after another: rank r's point i is global index offset(r) + i), for any number
 *  of ranks, partitions and devices (knn/partitioned_knn.h says why). NaN points keep their index and are
 *  never found; a NaN query finds nothing; k is clipped to the valid points of all ranks; radius results
 *  are those with squared distance < r^2, sorted by (distance, index), at most max_nn (the closest) when
 *  max_nn > 0. The global indices are pcl::index_t (32 bits in PCL's default build: at most 2^31 - 1
 *  points over all ranks, which the engine also requires for now). */
#pragma once

#include <pcl/point_cloud.h>
#include <pcl/types.h>

#include <cstdint>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "pcl_multigpu/knn/partitioned_knn.h"
#include "pcl_multigpu/runtime/comm.h"
#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {

/** \brief Exact kNN and radius search over the ranks' shares of one cloud; see the file's description.
 *  Every method but the getters is collective over the communicator and throws on every rank when one
 *  rank's input is bad. */
template <typename PointT>
class DistributedKdSearch
{
public:
  using Ptr = shared_ptr<DistributedKdSearch<PointT>>;
  using PointCloud = pcl::PointCloud<PointT>;
  using PointCloudConstPtr = typename PointCloud::ConstPtr;

  /** \brief Over a communicator (this process alone when null) and this rank's device pool (the default
   *  pool when null). */
  explicit DistributedKdSearch (Communicator::Ptr comm = nullptr, DevicePool::Ptr pool = nullptr)
    : comm_ (comm ? std::move (comm) : selfCommunicator ()), pool_ (pool ? std::move (pool) : defaultDevicePool ())
  {}

  /** \brief The communicator for the next setInputCloud(). */
  void setCommunicator (Communicator::Ptr comm) { comm_ = comm ? std::move (comm) : selfCommunicator (); index_.reset (); }
  Communicator::Ptr getCommunicator () const { return comm_; }
  /** \brief Devices of this rank for the next setInputCloud(). */
  void setDevicePool (DevicePool::Ptr pool) { pool_ = pool ? std::move (pool) : defaultDevicePool (); index_.reset (); }
  DevicePool::Ptr getDevicePool () const { return pool_; }
  /** \brief How the points are partitioned and kept (out of core under a device memory budget, ...). */
  void setPartitionOptions (const PartitionOptions& options) { options_ = options; }
  const PartitionOptions& getPartitionOptions () const { return options_; }

  /** \brief Collective: index this rank's share of the cloud (k_hint: the k the searches will mostly
   *  ask, which sets the cell sizes). The cloud is copied; the pointer is kept for self queries. */
  void
  setInputCloud (const PointCloudConstPtr& cloud, int k_hint = 16)
  {
    const bool bad = !cloud;
    if (comm_->anyRank (bad)) throw InvalidArgument ("pcl_multigpu: DistributedKdSearch::setInputCloud: a rank gave a null cloud");
    input_ = cloud;
    index_ = std::make_unique<PartitionedKnnIndex> (pool_, comm_);
    index_->setOptions (options_);
    index_->build (cloud->empty () ? nullptr : &(*cloud)[0].x, cloud->size (), sizeof (PointT), k_hint);
  }
  PointCloudConstPtr getInputCloud () const { return input_; }

  /** \brief Global index of this rank's first point. */
  pcl::index_t localOffset () const { return index_ ? static_cast<pcl::index_t> (index_->localOffset ()) : 0; }
  /** \brief Points over all ranks (NaN points included). */
  std::uint64_t globalSize () const { return index_ ? index_->globalSize () : 0; }
  /** \brief The engine's index (its partition and the costs of the last call). */
  const PartitionedKnnIndex* engine () const { return index_.get (); }

  /** \brief Collective: kNN of the queries cloud[indices[i]] (all of cloud when indices is empty), global
   *  indices. When cloud is the input cloud and indices is empty, the self search (a point is its own
   *  first neighbour) runs without moving the queries. */
  void
  nearestKSearch (const PointCloud& cloud, const Indices& indices, int k, std::vector<Indices>& k_indices,
                  std::vector<std::vector<float>>& k_sqr_distances) const
  {
    PartitionedKnnResult r;
    nearestKSearchFlat (cloud, indices, k, r);
    k_indices.resize (r.n_queries);
    k_sqr_distances.resize (r.n_queries);
    for (std::size_t q = 0; q < r.n_queries; ++q) {
      const std::size_t c = static_cast<std::size_t> (r.counts[q]);
      k_indices[q].assign (r.row (q), r.row (q) + c);
      k_sqr_distances[q].assign (r.distRow (q), r.distRow (q) + c);
    }
  }

  /** \brief Collective: radius search of the queries (see nearestKSearch). */
  void
  radiusSearch (const PointCloud& cloud, const Indices& indices, double radius, std::vector<Indices>& k_indices,
                std::vector<std::vector<float>>& k_sqr_distances, unsigned int max_nn = 0) const
  {
    PartitionedRadiusResult r;
    radiusSearchFlat (cloud, indices, radius, r, max_nn);
    k_indices.resize (r.n_queries);
    k_sqr_distances.resize (r.n_queries);
    for (std::size_t q = 0; q < r.n_queries; ++q) {
      const std::size_t o = static_cast<std::size_t> (r.offsets[q]), e = static_cast<std::size_t> (r.offsets[q + 1]);
      k_indices[q].assign (r.indices.begin () + static_cast<std::ptrdiff_t> (o), r.indices.begin () + static_cast<std::ptrdiff_t> (e));
      k_sqr_distances[q].assign (r.sqr_distances.begin () + static_cast<std::ptrdiff_t> (o),
                                 r.sqr_distances.begin () + static_cast<std::ptrdiff_t> (e));
    }
  }

  /** \brief Collective: kNN (or hybrid kNN under a radius cap) into flat rows of 64-bit global indices,
   *  which for tens of millions of queries costs much less than a vector per query. */
  void
  nearestKSearchFlat (const PointCloud& cloud, const Indices& indices, int k, PartitionedKnnResult& out,
                      float radius = std::numeric_limits<float>::infinity ()) const
  {
    requireIndex ("nearestKSearch");
    std::vector<float> packed;
    std::size_t stride = 0, n = 0;
    const float* q = queries (cloud, indices, packed, stride, n);
    // Every rank takes the same path: the self search when every rank asks it.
    const bool self = &cloud == input_.get () && indices.empty ();
    if (!comm_->anyRank (!self)) index_->selfKnn (k, out, radius);
    else index_->knn (q, n, stride, k, out, radius);
  }

  /** \brief Collective: radius search into CSR rows of 64-bit global indices. */
  void
  radiusSearchFlat (const PointCloud& cloud, const Indices& indices, double radius, PartitionedRadiusResult& out, unsigned int max_nn = 0) const
  {
    requireIndex ("radiusSearch");
    std::vector<float> packed;
    std::size_t stride = 0, n = 0;
    const float* q = queries (cloud, indices, packed, stride, n);
    index_->radiusSearch (q, n, stride, static_cast<float> (radius), out, static_cast<int> (max_nn));
  }

private:
  void
  requireIndex (const char* what) const
  {
    if (comm_->anyRank (!index_))
      throw InvalidArgument (std::string ("pcl_multigpu: DistributedKdSearch::") + what + " before setInputCloud() on some rank");
  }

  /** \brief The queries as (pointer, stride, count): the cloud's own points, or the subset packed. Bad
   *  indices throw on every rank. */
  const float*
  queries (const PointCloud& cloud, const Indices& indices, std::vector<float>& packed, std::size_t& stride, std::size_t& n) const
  {
    bool bad = false;
    for (const pcl::index_t i : indices) bad = bad || i < 0 || static_cast<std::size_t> (i) >= cloud.size ();
    if (comm_->anyRank (bad)) throw InvalidArgument ("pcl_multigpu: DistributedKdSearch: a query index outside its cloud on some rank");
    if (indices.empty ()) {
      stride = sizeof (PointT);
      n = cloud.size ();
      return cloud.empty () ? nullptr : &cloud[0].x;
    }
    packed.resize (3 * indices.size ());
    for (std::size_t j = 0; j < indices.size (); ++j) {
      const PointT& p = cloud[static_cast<std::size_t> (indices[j])];
      packed[3 * j] = p.x;
      packed[3 * j + 1] = p.y;
      packed[3 * j + 2] = p.z;
    }
    stride = 3 * sizeof (float);
    n = indices.size ();
    return packed.data ();
  }

  Communicator::Ptr comm_;
  DevicePool::Ptr pool_;
  PartitionOptions options_;
  PointCloudConstPtr input_;
  std::unique_ptr<PartitionedKnnIndex> index_;
};

} // namespace multigpu
} // namespace pcl
