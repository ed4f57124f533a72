/** \file kd_search.h
 *  \brief MultiGpuKdSearch: a drop-in pcl::search::KdTree whose queries run on the pcl_multigpu device pool. */
#pragma once

#include <pcl/pcl_config.h>
#include <pcl/point_cloud.h>
#include <pcl/search/kdtree.h>

#include <atomic>
#include <cstdint>
#include <limits>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "pcl_multigpu/grid/host_grid.h"
#include "pcl_multigpu/knn/host_knn.h"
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
 *  - index calls (nearestKSearch(index, ...), and (cloud, index, ...) on the input cloud itself) that form a
 *    sweep (many distinct input indices in a row, as NormalEstimation, EuclideanClusterExtraction or
 *    RegionGrowing make them) are served from one batched device query over the whole cloud, made once the
 *    sweep shows and cached; a smaller k is served from a larger k's table (the first k of its sorted
 *    rows); a hit costs two uncontended atomic operations, one atomic load and the copy into PCL's vectors;
 *    kNN calls whose k are within a factor of two count as one sweep, its table made for the largest;
 *  - any other index call is answered by itself (a one-query device call, or the host grid once a cloud
 *    has had many of them), so that a few queries cost what a few queries cost;
 *  - the cache holds at most one kNN table and one radius table, under a memory budget (setCacheBudget(),
 *    by default half the host's available memory): a table is dropped when the k grows or the radius
 *    changes, and a sweep whose table would not fit is answered query by query, with the same answers;
 *  - a point call whose point is an element of the input cloud (its address lies in the cloud's storage)
 *    is served as the index call; any other point is searched on a host copy of the grid, with no device
 *    round trip;
 *  - setInputCloud() drops the caches; the batch overloads go straight to the device pool;
 *  - nearestKSearchFlat() / radiusSearchFlat() return contiguous arrays instead of a vector per query,
 *    which for tens of millions of queries costs less than filling the vectors.
 *
 *  The calls that PCL declares as returning a count never throw: a failure is reported with PCL_ERROR and
 *  answered with no neighbours. */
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

  /** \brief Bytes the cached tables of batched rows may hold together; 0 (the default) for half of the
   *  host memory available when a table is about to be made. A sweep whose table would not fit is answered
   *  query by query. */
  void setCacheBudget (std::size_t bytes);
  /** \brief The budget set (0: derived from the available host memory). */
  std::size_t getCacheBudget () const { return cache_budget_; }
  /** \brief The budget in force now, in bytes (getCacheBudget(), or the default it derives). */
  std::size_t cacheBudgetBytes () const;
  /** \brief Bytes held by the cached tables now. */
  std::size_t cacheBytes () const;
  /** \brief Whole-cloud batched queries made for the cache since construction (a sweep makes one). */
  std::size_t batches () const { return batches_.load (std::memory_order_relaxed); }
  /** \brief Sweeps answered query by query because their table would not fit the budget (or could not be
   *  allocated), since construction. */
  std::size_t budgetFallbacks () const { return budget_fallbacks_.load (std::memory_order_relaxed); }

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

  /** \brief The sweep detector of one kind of call (kNN or radius): which input indices were asked for
   *  the current key (a bit each), how many distinct ones, and how many of those followed a neighbour
   *  index already asked (the mark of a sweep in input order). Guarded by mutex_. */
  struct SweepTracker
  {
    bool active = false;               ///< a key is tracked
    int k = 0;                         ///< kNN: the largest k of the sweep (see kSameSweep)
    double radius = 0.0;               ///< radius key
    unsigned int max_nn = 0;           ///< radius key
    bool sorted = true;                ///< radius key
    bool decided = false;              ///< the calls showed a sweep (its table was made or declined)
    bool declined = false;             ///< its table did not fit: answer query by query until the key changes
    std::size_t distinct = 0, runs = 0;
    std::vector<std::uint64_t> seen;   ///< a bit per input index
    std::vector<std::uint32_t> marked; ///< the indices set, to clear them cheaply
    /** \brief Forget every index (the key changed). */
    void reset ();
    /** \brief Note index i; true when the calls now show a sweep of an n-point cloud. */
    bool note (std::size_t i, std::size_t n);
  };

  /** \brief One slot of the readers' count (a cache line each, so that threads do not share one). Held
   *  in an array of its own: the class itself is not over-aligned (PCL may allocate it with Eigen's
   *  allocator, which aligns to 16). */
  struct alignas (64) ReaderSlot
  {
    std::atomic<std::uint32_t> n{0};
  };
  static constexpr std::size_t kReaderSlots = 64;
  /** \brief Marks the calling thread as reading a published table for its lifetime. */
  class ReadSection
  {
  public:
    explicit ReadSection (const MultiGpuKdSearch& s);
    ~ReadSection ();
    ReadSection (const ReadSection&) = delete;
    ReadSection& operator= (const ReadSection&) = delete;

  private:
    std::atomic<std::uint32_t>& n_;
  };
  /** \brief Wait until no thread reads a table unpublished before the call (mutex_ held; never called
   *  from inside a ReadSection). */
  void waitForReaders () const;

  /** \brief kNN of input-cloud point i (finite), from the table or by itself. */
  int knnAtInput (index_t i, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const;
  /** \brief Radius search at input-cloud point i (finite), from the table or by itself. */
  int radiusAtInput (index_t i, double radius, unsigned int max_nn, Indices& k_indices,
                     std::vector<float>& k_sqr_distances) const;
  /** \brief Whether a kNN call for k belongs to a sweep tracked for `tracked`: within a factor of two,
   *  so that one table (made for the larger) answers both at most twice the cost of the smaller's (and
   *  callers mixing nearby k, or threads of two such callers, do not restart each other's sweep). */
  static bool kSameSweep (int k, int tracked) { return k <= 2 * tracked && 2 * k >= tracked; }
  /** \brief Note a kNN index call that the table did not answer; makes (and publishes) the table when the
   *  calls show a sweep and it fits the budget. Returns whether a table now answers k. */
  bool knnSweepStep (index_t i, int k) const;
  /** \brief As knnSweepStep, for radius calls. */
  bool radiusSweepStep (index_t i, double radius, unsigned int max_nn) const;
  /** \brief kNN of one point by itself: a one-query device call, or the host grid once the cloud has had
   *  many such calls (or has one already). */
  int knnOne (const PointT& point, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const;
  /** \brief Radius search of one point by itself (see knnOne). */
  int radiusOne (const PointT& point, double radius, unsigned int max_nn, Indices& k_indices,
                 std::vector<float>& k_sqr_distances) const;
  /** \brief kNN of one point on the host grid. */
  int knnHost (const PointT& point, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const;
  /** \brief Radius search of one point on the host grid. */
  int radiusHost (const PointT& point, double radius, unsigned int max_nn, Indices& k_indices,
                  std::vector<float>& k_sqr_distances) const;
  /** \brief Whether one-point calls should go to the host grid (it exists, or enough calls were made). */
  bool useHostGrid () const;
  /** \brief Bytes of a kNN table of width entries a row. */
  std::size_t knnTableBytes (int width) const;
  /** \brief Estimated bytes of a radius table, from a sample of the cloud's points. */
  std::size_t radiusTableEstimate (double radius, unsigned int max_nn) const;
  /** \brief A radius call's key (radius, max_nn, the sorted flag) in one word, never 0: equal keys give
   *  equal words (different ones rarely do, which costs a lock, never an answer). */
  static std::uint64_t radiusKey (double radius, unsigned int max_nn, bool sorted);
  /** \brief Decline the current sweep of that kind: counted, and its key mirrored for the lock-free check
   *  (mutex_ held). */
  void declineKnn (SweepTracker& s) const;
  void declineRadius (SweepTracker& s) const;
  /** \brief Unpublish and free the kNN table (mutex_ held). */
  void retireKnnTable () const;
  /** \brief Unpublish and free the radius table (mutex_ held). */
  void retireRadiusTable () const;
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

  // Caches: made under mutex_, at most one table of each kind, published through an atomic pointer so
  // that a per-point call reads the current one with one acquire load: no lock and no shared reference
  // count on the path that 16 threads take millions of times (std::atomic_load of a shared_ptr is a
  // locked, contended operation). A table is freed only after it was unpublished and every reader that
  // could have seen it has left its ReadSection (a count per thread slot, so the counts stay uncontended).
  mutable std::mutex mutex_;
  mutable std::unique_ptr<const KnnCache> knn_table_;
  mutable std::atomic<const KnnCache*> knn_last_{nullptr};
  mutable std::unique_ptr<const RadiusCache> radius_table_;
  mutable std::atomic<const RadiusCache*> radius_last_{nullptr};
  mutable std::size_t radius_table_bytes_ = 0;
  mutable SweepTracker knn_sweep_, radius_sweep_;
  std::unique_ptr<ReaderSlot[]> readers_{new ReaderSlot[kReaderSlots]};
  /// The keys whose sweep was declined (SweepTracker::declined, mirrored for the calls that miss: they
  /// go query by query without taking mutex_): the kNN sweep's k (0: none; a k of the same sweep, by
  /// kSameSweep, is declined too), the radius key (radiusKey(); 0: none).
  mutable std::atomic<int> knn_declined_{0};
  mutable std::atomic<std::uint64_t> radius_declined_{0};
  mutable std::unique_ptr<const HostGrid> host_grid_;
  mutable std::atomic<const HostGrid*> host_grid_last_{nullptr};
  mutable std::atomic<std::size_t> one_calls_{0}; ///< one-point device calls since setInputCloud
  std::size_t cache_budget_ = 0;
  mutable std::atomic<std::size_t> batches_{0}, budget_fallbacks_{0};
};

} // namespace multigpu
} // namespace pcl

#ifdef PCL_NO_PRECOMPILE
#include "pcl/multigpu/impl/kd_search.hpp"
#endif
