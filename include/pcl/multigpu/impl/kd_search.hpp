#pragma once

#include <pcl/common/point_tests.h>
#include <pcl/console/print.h>

#include <algorithm>
#include <cmath>

#include "pcl/multigpu/kd_search.h"
#include "pcl_multigpu/knn/knn_kernel.h"

namespace pcl {
namespace multigpu {

template <typename PointT>
MultiGpuKdSearch<PointT>::MultiGpuKdSearch (bool sorted) : pcl::search::KdTree<PointT> (sorted)
{
  name_ = "MultiGpuKdSearch";
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::setDevicePool (DevicePool::Ptr pool)
{
  pool_ = std::move (pool);
  if (input_) setInputCloud (input_, indices_);
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::setSortedResults (bool sorted)
{
  std::lock_guard<std::mutex> lock (mutex_);
  sorted_results_ = sorted;
  radius_last_.store (nullptr, std::memory_order_release); // the tables are matched on the flag too
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::dropCaches ()
{
  knn_last_.store (nullptr, std::memory_order_release);
  radius_last_.store (nullptr, std::memory_order_release);
  host_grid_last_.store (nullptr, std::memory_order_release);
  knn_tables_.clear ();
  radius_tables_.clear ();
  host_grid_.reset ();
}

template <typename PointT>
#if PCL_VERSION_COMPARE(>=, 1, 14, 0)
bool
#else
void
#endif
MultiGpuKdSearch<PointT>::setInputCloud (const PointCloudConstPtr& cloud, const IndicesConstPtr& indices)
{
  // Deliberately not KdTree::setInputCloud: it would build a FLANN tree we never use.
  std::lock_guard<std::mutex> lock (mutex_);
  input_ = cloud;
  indices_ = indices;
  dropCaches ();
  packed_.clear ();
  identity_ = !indices;
  index_.reset ();
  n_valid_ = 0;
  bool ok = static_cast<bool> (cloud);
  if (ok) {
    if (indices) {
      packed_.resize (3 * indices->size ());
      for (std::size_t i = 0; i < indices->size (); ++i) {
        const PointT& p = (*cloud)[(*indices)[i]];
        packed_[3 * i] = p.x;
        packed_[3 * i + 1] = p.y;
        packed_[3 * i + 2] = p.z;
      }
    }
    try {
      index_ = std::make_shared<KnnIndex> (pool_ ? pool_ : defaultDevicePool ());
      std::size_t n, stride;
      const float* ref = referencePoints (n, stride);
      index_->build (ref, n, stride);
      n_valid_ = index_->validSize ();
      ++builds_;
    } catch (const std::exception& e) {
      PCL_ERROR ("[pcl::multigpu::MultiGpuKdSearch::setInputCloud] %s\n", e.what ());
      index_.reset ();
      ok = false;
    }
  }
#if PCL_VERSION_COMPARE(>=, 1, 14, 0)
  return ok;
#endif
}

template <typename PointT>
const float*
MultiGpuKdSearch<PointT>::referencePoints (std::size_t& n, std::size_t& stride) const
{
  if (indices_) {
    n = packed_.size () / 3;
    stride = 3 * sizeof (float);
    return packed_.data ();
  }
  n = input_->size ();
  stride = sizeof (PointT);
  return reinterpret_cast<const float*> (input_->data ());
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::toCloudNumbering (std::int32_t* idx, std::size_t n) const
{
  if (identity_) return;
  const Indices& map = *indices_;
  for (std::size_t i = 0; i < n; ++i)
    if (idx[i] >= 0) idx[i] = static_cast<std::int32_t> (map[static_cast<std::size_t> (idx[i])]);
}

template <typename PointT>
index_t
MultiGpuKdSearch<PointT>::inputIndexOf (const PointT& point) const
{
  if (!input_ || input_->empty ()) return -1;
  const PointT* begin = input_->data ();
  const PointT* p = &point;
  // Pointer comparison through uintptr_t: the point need not belong to the cloud's array.
  const auto a = reinterpret_cast<std::uintptr_t> (begin), b = reinterpret_cast<std::uintptr_t> (p);
  if (b < a || b >= a + input_->size () * sizeof (PointT) || (b - a) % sizeof (PointT)) return -1;
  return static_cast<index_t> ((b - a) / sizeof (PointT));
}

template <typename PointT>
const typename MultiGpuKdSearch<PointT>::KnnCache*
MultiGpuKdSearch<PointT>::knnRows (int k) const
{
  const KnnCache* c = knn_last_.load (std::memory_order_acquire);
  if (c && c->k >= k) return c;
  std::lock_guard<std::mutex> lock (mutex_);
  // Another thread may have made it while we waited; any table of a larger k answers k too.
  const KnnCache* best = nullptr;
  for (const auto& t : knn_tables_)
    if (t->k >= k && (!best || t->k < best->k)) best = t.get ();
  if (!best) {
    auto fresh = std::make_unique<KnnCache> ();
    fresh->k = k;
    fresh->width = index_->rowWidth (k);
    const std::size_t nq = input_->size (), cells = nq * static_cast<std::size_t> (fresh->width);
    fresh->indices.reset (new std::int32_t[std::max<std::size_t> (cells, 1)]);
    fresh->counts.reset (new std::int32_t[std::max<std::size_t> (nq, 1)]);
    // Indices only: the distances are recomputed per call from the cloud (half the copy and the memory).
    const KnnOutput out{fresh->indices.get (), nullptr, fresh->counts.get ()};
    // Queries: every point of the input cloud, rows in the cloud's numbering. Indexed whole, the cloud's
    // points are the devices' own: a self query, nothing uploaded.
    if (identity_)
      index_->selfKnnInto (k, out);
    else
      index_->knnInto (reinterpret_cast<const float*> (input_->data ()), nq, sizeof (PointT), k, out);
    toCloudNumbering (fresh->indices.get (), cells);
    best = fresh.get ();
    knn_tables_.push_back (std::move (fresh));
  }
  knn_last_.store (best, std::memory_order_release);
  return best;
}

template <typename PointT>
const typename MultiGpuKdSearch<PointT>::RadiusCache*
MultiGpuKdSearch<PointT>::radiusRows (double radius, unsigned int max_nn) const
{
  const bool sorted = sorted_results_;
  auto match = [&] (const RadiusCache* c) { return c && c->radius == radius && c->max_nn == max_nn && c->sorted == sorted; };
  const RadiusCache* c = radius_last_.load (std::memory_order_acquire);
  if (match (c)) return c;
  std::lock_guard<std::mutex> lock (mutex_);
  c = nullptr;
  for (const auto& t : radius_tables_)
    if (match (t.get ())) c = t.get ();
  if (!c) {
    auto fresh = std::make_unique<RadiusCache> ();
    fresh->radius = radius;
    fresh->max_nn = max_nn;
    fresh->sorted = sorted;
    const int cap = (max_nn == 0 || max_nn >= n_valid_) ? 0 : static_cast<int> (max_nn);
    index_->radiusSearch (reinterpret_cast<const float*> (input_->data ()), input_->size (), sizeof (PointT),
                          static_cast<float> (radius), fresh->rows, cap, sorted);
    toCloudNumbering (fresh->rows.indices.data (), fresh->rows.indices.size ());
    c = fresh.get ();
    radius_tables_.push_back (std::move (fresh));
  }
  radius_last_.store (c, std::memory_order_release);
  return c;
}

template <typename PointT>
const HostGrid*
MultiGpuKdSearch<PointT>::hostGrid () const
{
  const HostGrid* g = host_grid_last_.load (std::memory_order_acquire);
  if (g) return g;
  std::lock_guard<std::mutex> lock (mutex_);
  if (!host_grid_) {
    auto fresh = std::make_unique<HostGrid> ();
    std::size_t n, stride;
    const float* ref = referencePoints (n, stride);
    fresh->build (ref, n, stride);
    host_grid_ = std::move (fresh);
  }
  host_grid_last_.store (host_grid_.get (), std::memory_order_release);
  return host_grid_.get ();
}

namespace detail {
/** \brief Copy one row into PCL's vectors. */
inline int
assignRow (const std::int32_t* idx, const float* d2, int count, Indices& k_indices, std::vector<float>& k_sqr_distances)
{
  k_indices.assign (idx, idx + count);
  k_sqr_distances.assign (d2, d2 + count);
  return count;
}

/** \brief Copy one cached row (indices only) into PCL's vectors, the squared distances recomputed from
 *  the cloud with the engine's own formula (the same bits as the devices computed). */
template <typename PointT>
inline int
assignCachedRow (const PointT* cloud, const PointT& query, const std::int32_t* idx, int count, Indices& k_indices,
                 std::vector<float>& k_sqr_distances)
{
  k_indices.assign (idx, idx + count);
  k_sqr_distances.resize (static_cast<std::size_t> (count));
  for (int j = 0; j < count; ++j) {
    const PointT& p = cloud[idx[j]];
    k_sqr_distances[static_cast<std::size_t> (j)] = squaredDistance (query.x, query.y, query.z, p.x, p.y, p.z);
  }
  return count;
}
} // namespace detail

template <typename PointT>
index_t
MultiGpuKdSearch<PointT>::cloudIndexOf (index_t index) const
{
  if (!input_) return -1;
  if (!indices_) return index >= 0 && index < static_cast<index_t> (input_->size ()) ? index : -1;
  return index >= 0 && index < static_cast<index_t> (indices_->size ()) ? (*indices_)[static_cast<std::size_t> (index)] : -1;
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::nearestKSearch (index_t index, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const
{
  const index_t i = cloudIndexOf (index);
  if (i < 0) {
    k_indices.clear ();
    k_sqr_distances.clear ();
    return 0;
  }
  return nearestKSearch (*input_, i, k, k_indices, k_sqr_distances);
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::nearestKSearch (const PointCloud& cloud, index_t index, int k, Indices& k_indices,
                                          std::vector<float>& k_sqr_distances) const
{
  if (&cloud == input_.get () && index >= 0 && index < static_cast<index_t> (cloud.size ()) && index_ && k > 0) {
    const KnnCache& r = *knnRows (k);
    const auto q = static_cast<std::size_t> (index);
    return detail::assignCachedRow (input_->data (), cloud[index], r.row (q), std::min (r.counts[q], k), k_indices, k_sqr_distances);
  }
  if (index < 0 || index >= static_cast<index_t> (cloud.size ())) {
    k_indices.clear ();
    k_sqr_distances.clear ();
    return 0;
  }
  return nearestKSearch (cloud[index], k, k_indices, k_sqr_distances);
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::nearestKSearch (const PointT& point, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const
{
  k_indices.clear ();
  k_sqr_distances.clear ();
  if (!index_ || k <= 0 || !pcl::isXYZFinite (point)) return 0;
  const index_t self = inputIndexOf (point);
  if (self >= 0) {
    const KnnCache& r = *knnRows (k);
    const auto q = static_cast<std::size_t> (self);
    return detail::assignCachedRow (input_->data (), point, r.row (q), std::min (r.counts[q], k), k_indices, k_sqr_distances);
  }
  const HostGrid* grid = hostGrid ();
  const int kk = std::min<int> (k, static_cast<int> (n_valid_));
  thread_local std::vector<std::uint64_t> scratch;
  scratch.resize (static_cast<std::size_t> (std::max (1, kk)));
  k_indices.resize (static_cast<std::size_t> (kk));
  k_sqr_distances.resize (static_cast<std::size_t> (kk));
  const int found = grid->knn (point.x, point.y, point.z, kk, INFINITY, scratch.data (), k_indices.data (), k_sqr_distances.data ());
  k_indices.resize (static_cast<std::size_t> (found));
  k_sqr_distances.resize (static_cast<std::size_t> (found));
  toCloudNumbering (k_indices.data (), k_indices.size ());
  return found;
}

template <typename PointT>
const float*
MultiGpuKdSearch<PointT>::batchQueries (const PointCloud& cloud, const Indices& indices, std::vector<float>& packed,
                                        std::size_t& stride, std::size_t& n) const
{
  if (indices.empty ()) {
    stride = sizeof (PointT);
    n = cloud.size ();
    return reinterpret_cast<const float*> (cloud.data ());
  }
  packed.resize (3 * indices.size ());
  for (std::size_t i = 0; i < indices.size (); ++i) {
    const PointT& p = cloud[indices[i]];
    packed[3 * i] = p.x;
    packed[3 * i + 1] = p.y;
    packed[3 * i + 2] = p.z;
  }
  stride = 3 * sizeof (float);
  n = indices.size ();
  return packed.data ();
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::nearestKSearchRaw (const float* xyz, std::size_t n, std::size_t stride, int k, KnnResult& out,
                                             float radius) const
{
  out = KnnResult{};
  if (!index_ || k <= 0) return;
  index_->knn (xyz, n, stride, k, out, radius);
  toCloudNumbering (out.indices.data (), out.indices.size ());
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::nearestKSearchFlat (const PointCloud& cloud, const Indices& indices, int k, KnnResult& out) const
{
  std::vector<float> packed;
  std::size_t stride, n;
  const float* q = batchQueries (cloud, indices, packed, stride, n);
  nearestKSearchRaw (q, n, stride, k, out);
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::nearestKSearch (const PointCloud& cloud, const Indices& indices, int k,
                                          std::vector<Indices>& k_indices, std::vector<std::vector<float>>& k_sqr_distances) const
{
  KnnResult r;
  nearestKSearchFlat (cloud, indices, k, r);
  const std::size_t n = indices.empty () ? cloud.size () : indices.size ();
  k_indices.resize (n);
  k_sqr_distances.resize (n);
  for (std::size_t i = 0; i < n; ++i) {
    if (r.n_queries == 0) {
      k_indices[i].clear ();
      k_sqr_distances[i].clear ();
      continue;
    }
    detail::assignRow (r.row (i), r.distRow (i), r.counts[i], k_indices[i], k_sqr_distances[i]);
  }
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::radiusSearch (index_t index, double radius, Indices& k_indices, std::vector<float>& k_sqr_distances,
                                        unsigned int max_nn) const
{
  const index_t i = cloudIndexOf (index);
  if (i < 0) {
    k_indices.clear ();
    k_sqr_distances.clear ();
    return 0;
  }
  return radiusSearch (*input_, i, radius, k_indices, k_sqr_distances, max_nn);
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::radiusSearch (const PointCloud& cloud, index_t index, double radius, Indices& k_indices,
                                        std::vector<float>& k_sqr_distances, unsigned int max_nn) const
{
  if (&cloud == input_.get () && index >= 0 && index < static_cast<index_t> (cloud.size ()) && index_) {
    k_indices.clear ();
    k_sqr_distances.clear ();
    if (!(radius > 0.0)) return 0;
    const RadiusResult& r = radiusRows (radius, max_nn)->rows;
    const std::int64_t o = r.offsets[static_cast<std::size_t> (index)];
    const int count = static_cast<int> (r.offsets[static_cast<std::size_t> (index) + 1] - o);
    return detail::assignRow (r.indices.data () + o, r.sqr_distances.data () + o, count, k_indices, k_sqr_distances);
  }
  if (index < 0 || index >= static_cast<index_t> (cloud.size ())) {
    k_indices.clear ();
    k_sqr_distances.clear ();
    return 0;
  }
  return radiusSearch (cloud[index], radius, k_indices, k_sqr_distances, max_nn);
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::radiusSearch (const PointT& point, double radius, Indices& k_indices, std::vector<float>& k_sqr_distances,
                                        unsigned int max_nn) const
{
  k_indices.clear ();
  k_sqr_distances.clear ();
  if (!index_ || !(radius > 0.0) || !pcl::isXYZFinite (point)) return 0;
  const index_t self = inputIndexOf (point);
  if (self >= 0) return radiusSearch (*input_, self, radius, k_indices, k_sqr_distances, max_nn);
  const HostGrid* grid = hostGrid ();
  const float r = static_cast<float> (radius);
  if (max_nn > 0 && max_nn < n_valid_) {
    // The closest max_nn within the radius (FLANN's KNNRadiusResultSet): a capped kNN.
    thread_local std::vector<std::uint64_t> scratch;
    scratch.resize (max_nn);
    k_indices.resize (max_nn);
    k_sqr_distances.resize (max_nn);
    const int found = grid->knn (point.x, point.y, point.z, static_cast<int> (max_nn), r * r, scratch.data (), k_indices.data (),
                                 k_sqr_distances.data ());
    k_indices.resize (static_cast<std::size_t> (found));
    k_sqr_distances.resize (static_cast<std::size_t> (found));
  } else {
    grid->radius (point.x, point.y, point.z, r, k_indices, k_sqr_distances);
    if (sorted_results_) {
      thread_local std::vector<std::pair<float, index_t>> row;
      row.resize (k_indices.size ());
      for (std::size_t j = 0; j < row.size (); ++j) row[j] = {k_sqr_distances[j], k_indices[j]};
      std::sort (row.begin (), row.end ());
      for (std::size_t j = 0; j < row.size (); ++j) {
        k_sqr_distances[j] = row[j].first;
        k_indices[j] = row[j].second;
      }
    }
  }
  toCloudNumbering (k_indices.data (), k_indices.size ());
  return static_cast<int> (k_indices.size ());
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::radiusSearchFlat (const PointCloud& cloud, const Indices& indices, double radius, RadiusResult& out,
                                            unsigned int max_nn) const
{
  out = RadiusResult{};
  const std::size_t n = indices.empty () ? cloud.size () : indices.size ();
  out.n_queries = n;
  out.offsets.assign (n + 1, 0);
  if (!index_ || !(radius > 0.0)) return;
  std::vector<float> packed;
  std::size_t stride, nq;
  const float* q = batchQueries (cloud, indices, packed, stride, nq);
  const int cap = (max_nn == 0 || max_nn >= n_valid_) ? 0 : static_cast<int> (max_nn);
  index_->radiusSearch (q, nq, stride, static_cast<float> (radius), out, cap, sorted_results_);
  toCloudNumbering (out.indices.data (), out.indices.size ());
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::radiusSearch (const PointCloud& cloud, const Indices& indices, double radius,
                                        std::vector<Indices>& k_indices, std::vector<std::vector<float>>& k_sqr_distances,
                                        unsigned int max_nn) const
{
  RadiusResult r;
  radiusSearchFlat (cloud, indices, radius, r, max_nn);
  k_indices.resize (r.n_queries);
  k_sqr_distances.resize (r.n_queries);
  for (std::size_t i = 0; i < r.n_queries; ++i) {
    const std::int64_t o = r.offsets[i];
    detail::assignRow (r.indices.data () + o, r.sqr_distances.data () + o, static_cast<int> (r.offsets[i + 1] - o), k_indices[i],
                       k_sqr_distances[i]);
  }
}

} // namespace multigpu
} // namespace pcl

#define PCL_INSTANTIATE_MultiGpuKdSearch(T) template class PCL_EXPORTS pcl::multigpu::MultiGpuKdSearch<T>;
