/** \file kd_search.h
 *  \brief MultiGpuKdSearch: a drop-in pcl::search::KdTree whose queries run on the pcl_multigpu device pool. */
#pragma once

#include <pcl/pcl_config.h>
#include <pcl/point_cloud.h>
#include <pcl/search/kdtree.h>

#include <atomic>
#include <limits>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "pcl_multigpu/grid/host_grid.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {

/** \brief Exact kNN and radius search over a point cloud on the device pool, usable wherever PCL takes a
 *  pcl::search::KdTree (it derives from it: Registration::setSearchMethodTarget, CorrespondenceEstimation,
 *  NormalEstimation, EuclideanClusterExtraction, MovingLeastSquares, RegionGrowing ...).
 *
 *  Same answers as pcl::search::KdTree (FLANN) on the same input: NaN/Inf points are skipped; indices are
 *  in the input cloud's numbering, also when built on an index subset; k is clipped to the valid points;
 *  kNN rows are sorted by distance (ties by the smaller index, where FLANN's order among equal distances
 *  is its own); radius results are those with squared distance < r^2, sorted when sorted results are set
 *  (the default), at most max_nn of them (the closest) when max_nn > 0; the same return values. The search
 *  is exact: setEpsilon() has no effect, and setPointRepresentation() is ignored (x, y, z are used).
 *
 *  Fast behind PCL's per-point interface:
 *  - index calls (nearestKSearch(index, ...), and (cloud, index, ...) on the input cloud itself) are served
 *    from one batched device query over the whole cloud, made on first use for that k (or that radius and
 *    max_nn) and cached; concurrent first calls compute it once; a smaller k is served from a larger k's
 *    table (the first k of its sorted rows); the tables stay until setInputCloud(), and a hit costs one
 *    atomic load and the copy into PCL's vectors;
 *  - a point call whose point is an element of the input cloud (its address lies in the cloud's storage)
 *    is served as the index call; any other point is searched on a host copy of the grid, with no device
 *    round trip;
 *  - setInputCloud() drops the caches; the batch overloads go straight to the device pool;
 *  - nearestKSearchFlat() / radiusSearchFlat() return contiguous arrays instead of a vector per query,
 *    which for tens of millions of queries costs less than filling the vectors. */
template <typename PointT>
class MultiGpuKdSearch : public pcl::search::KdTree<PointT>
{
public:
  using Ptr = shared_ptr<MultiGpuKdSearch<PointT>>;
  using ConstPtr = shared_ptr<const MultiGpuKdSearch<PointT>>;
  using PointCloud = typename pcl::search::Search<PointT>::PointCloud;
  using PointCloudConstPtr = typename pcl::search::Search<PointT>::PointCloudConstPtr;
  using IndicesConstPtr = pcl::IndicesConstPtr;
  using pcl::search::Search<PointT>::nearestKSearch;
  using pcl::search::Search<PointT>::radiusSearch;

  /** \brief An empty search; sorted radius results by default, as pcl::search::KdTree. */
  explicit MultiGpuKdSearch (bool sorted = true);
  ~MultiGpuKdSearch () override = default;

  /** \brief Devices to run on (the process-wide default pool when never set or null). */
  void setDevicePool (DevicePool::Ptr pool);
  /** \brief The pool in use. */
  DevicePool::Ptr getDevicePool () const { return pool_; }

  /** \brief "MultiGpuKdSearch". */
  const std::string& getName () const override { return name_; }
  void setSortedResults (bool sorted) override;

#if PCL_VERSION_COMPARE(>=, 1, 14, 0)
  /** \brief Index the cloud (or the points at `indices`); drops the caches. */
  bool setInputCloud (const PointCloudConstPtr& cloud, const IndicesConstPtr& indices = IndicesConstPtr ()) override;
#else
  /** \brief Index the cloud (or the points at `indices`); drops the caches. */
  void setInputCloud (const PointCloudConstPtr& cloud, const IndicesConstPtr& indices = IndicesConstPtr ()) override;
#endif

  int nearestKSearch (const PointT& point, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const override;
  int nearestKSearch (const PointCloud& cloud, index_t index, int k, Indices& k_indices,
                      std::vector<float>& k_sqr_distances) const override;
  int nearestKSearch (index_t index, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const override;
  void nearestKSearch (const PointCloud& cloud, const Indices& indices, int k, std::vector<Indices>& k_indices,
                       std::vector<std::vector<float>>& k_sqr_distances) const override;

  int radiusSearch (const PointT& point, double radius, Indices& k_indices, std::vector<float>& k_sqr_distances,
                    unsigned int max_nn = 0) const override;
  int radiusSearch (const PointCloud& cloud, index_t index, double radius, Indices& k_indices,
                    std::vector<float>& k_sqr_distances, unsigned int max_nn = 0) const override;
  int radiusSearch (index_t index, double radius, Indices& k_indices, std::vector<float>& k_sqr_distances,
                    unsigned int max_nn = 0) const override;
  void radiusSearch (const PointCloud& cloud, const Indices& indices, double radius, std::vector<Indices>& k_indices,
                     std::vector<std::vector<float>>& k_sqr_distances, unsigned int max_nn = 0) const override;

  /** \brief Batch kNN into flat arrays: the queries are cloud[indices[i]] (all of cloud when indices is
   *  empty); row i of out holds query i's neighbours in the input cloud's numbering. */
  void nearestKSearchFlat (const PointCloud& cloud, const Indices& indices, int k, KnnResult& out) const;
  /** \brief Batch radius search into CSR arrays (see nearestKSearchFlat for the queries). */
  void radiusSearchFlat (const PointCloud& cloud, const Indices& indices, double radius, RadiusResult& out,
                         unsigned int max_nn = 0) const;

  /** \brief Batch kNN (radius = +inf) or hybrid kNN of raw query points (x, y, z first, stride bytes
   *  apart, any point type), indices in the input cloud's numbering: what the other batch calls use. */
  void nearestKSearchRaw (const float* xyz, std::size_t n, std::size_t stride, int k, KnnResult& out,
                          float radius = std::numeric_limits<float>::infinity ()) const;

  /** \brief The engine's timings of its last build or batched query (upload, build, search, download). */
  KnnTimings engineTimings () const { return index_ ? index_->lastTimings () : KnnTimings{}; }

  /** \brief Grids built on the devices so far (one per setInputCloud). */
  std::size_t builds () const { return builds_; }

protected:
  /** \brief kNN rows of every input-cloud point for one k. */
  struct KnnCache
  {
    int k = 0;     ///< the k asked
    int width = 0; ///< entries per row (min(k, valid points))
    /// Not value-initialised: the engine first-touches them in parallel. No distances: a call recomputes
    /// its row's from the cloud, the engine's bits.
    std::unique_ptr<std::int32_t[]> indices, counts;
    const std::int32_t* row (std::size_t q) const { return indices.get () + q * static_cast<std::size_t> (width); }
  };
  /** \brief Radius rows of every input-cloud point for one (radius, max_nn, sorted). */
  struct RadiusCache
  {
    double radius = 0.0;
    unsigned int max_nn = 0;
    bool sorted = true;
    RadiusResult rows;
  };

  /** \brief Cached rows that answer k (a table made for k or for a larger k, whose sorted rows start with
   *  the k nearest), computing them on first use. */
  const KnnCache* knnRows (int k) const;
  /** \brief Cached rows for (radius, max_nn, the current sorted flag), computing them on first use. */
  const RadiusCache* radiusRows (double radius, unsigned int max_nn) const;
  /** \brief Input-cloud index of index call `index` (through the indices given to setInputCloud), or -1. */
  index_t cloudIndexOf (index_t index) const;
  /** \brief Input-cloud index of a point, or -1 when it is not an element of the input cloud. */
  index_t inputIndexOf (const PointT& point) const;
  /** \brief Engine results in the engine's numbering to the input cloud's. */
  void toCloudNumbering (std::int32_t* idx, std::size_t n) const;
  /** \brief Queries of a batch: pointer, stride, count (packing a subset when indices are given). */
  const float* batchQueries (const PointCloud& cloud, const Indices& indices, std::vector<float>& packed, std::size_t& stride,
                             std::size_t& n) const;
  const HostGrid* hostGrid () const;
  /** \brief Drop every cache (under mutex_; no search may run concurrently, as PCL requires). */
  void dropCaches ();
  /** \brief The reference points the engine indexes (cloud data or the packed subset) and their stride. */
  const float* referencePoints (std::size_t& n, std::size_t& stride) const;

  using pcl::search::Search<PointT>::input_;
  using pcl::search::Search<PointT>::indices_;
  using pcl::search::Search<PointT>::sorted_results_;
  using pcl::search::Search<PointT>::name_;

  DevicePool::Ptr pool_;
  std::shared_ptr<KnnIndex> index_;
  std::vector<float> packed_; ///< the subset's xyz when built on indices
  bool identity_ = true;      ///< engine index == cloud index
  std::size_t n_valid_ = 0;
  std::size_t builds_ = 0;

  // Caches: made under mutex_, at most once per input cloud and key, and kept until setInputCloud() (PCL's
  // contract: no search runs concurrently with it), so that a per-point call reads the current one with a
  // single acquire load: no lock and no shared reference count on the path that 16 threads take millions of
  // times (std::atomic_load of a shared_ptr is a locked, contended operation).
  mutable std::mutex mutex_;
  mutable std::vector<std::unique_ptr<const KnnCache>> knn_tables_;
  mutable std::atomic<const KnnCache*> knn_last_{nullptr};
  mutable std::vector<std::unique_ptr<const RadiusCache>> radius_tables_;
  mutable std::atomic<const RadiusCache*> radius_last_{nullptr};
  mutable std::unique_ptr<const HostGrid> host_grid_;
  mutable std::atomic<const HostGrid*> host_grid_last_{nullptr};
};

} // namespace multigpu
} // namespace pcl

#ifdef PCL_NO_PRECOMPILE
#include "pcl/multigpu/impl/kd_search.hpp"
#endif
