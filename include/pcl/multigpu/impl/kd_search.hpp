#pragma once

#include <pcl/common/point_tests.h>
#include <pcl/console/print.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <exception>
#include <thread>
#include <unistd.h>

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
  // The radius table and its sweep are matched on the flag too: a call under the other flag changes the key.
  std::lock_guard<std::mutex> lock (mutex_);
  sorted_results_ = sorted;
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::dropCaches ()
{
  knn_last_.store (nullptr, std::memory_order_release);
  radius_last_.store (nullptr, std::memory_order_release);
  host_grid_last_.store (nullptr, std::memory_order_release);
  knn_table_.reset ();
  radius_table_.reset ();
  radius_table_bytes_ = 0;
  knn_sweep_ = SweepTracker{};
  radius_sweep_ = SweepTracker{};
  knn_declined_.store (0, std::memory_order_relaxed);
  radius_declined_.store (0, std::memory_order_relaxed);
  host_grid_.reset ();
  one_calls_.store (0, std::memory_order_relaxed);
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

namespace detail {
/** \brief Host memory available to the process now (MemAvailable on Linux), in bytes. */
inline std::size_t
availableHostMemory ()
{
  if (std::FILE* f = std::fopen ("/proc/meminfo", "r")) {
    char line[256];
    unsigned long long kb = 0;
    bool found = false;
    while (!found && std::fgets (line, sizeof line, f)) found = std::sscanf (line, "MemAvailable: %llu kB", &kb) == 1;
    std::fclose (f);
    if (found) return static_cast<std::size_t> (kb) * 1024;
  }
  const long pages = sysconf (_SC_AVPHYS_PAGES), page = sysconf (_SC_PAGESIZE);
  return pages > 0 && page > 0 ? static_cast<std::size_t> (pages) * static_cast<std::size_t> (page) : std::size_t (1) << 30;
}

/** \brief Run f on a thread of its own and wait for it, rethrowing what it threw. A whole-cloud batch is
 *  made by the call that shows the sweep, inside the caller's parallel region (NormalEstimationOMP's),
 *  where the engine's OpenMP loops (the rows' download, the first touch of the table) would run on that
 *  one thread, OpenMP's nesting being off, while the team's other threads wait for the table: on a fresh
 *  thread they have a team of their own. */
template <typename F>
inline void
onFreshThread (F&& f)
{
  std::exception_ptr error;
  std::thread t ([&] {
    try {
      f ();
    } catch (...) {
      error = std::current_exception ();
    }
  });
  t.join ();
  if (error) std::rethrow_exception (error);
}

/** \brief The calling thread's reader slot (threads numbered in order of first use). */
inline std::size_t
readerSlot ()
{
  static std::atomic<std::size_t> next{0};
  thread_local const std::size_t slot = next.fetch_add (1, std::memory_order_relaxed);
  return slot;
}

/** \brief Calls whose index follows one already asked (i +- 1, i - 2) that make a sweep: few enough that a
 *  sweep in input order (NormalEstimation's, one thread or many) pays for a handful of one-query calls
 *  before its batch; many more than a caller that looks at a few points and their neighbours makes. */
constexpr std::size_t kSweepRuns = 128;
/** \brief Distinct indices that make a sweep in any order (a breadth-first search over a cloud in random
 *  order): the larger of this and a 64th of the cloud. */
constexpr std::size_t kSweepDistinct = 1024;
/** \brief One-point device calls per input cloud before those calls move to the host grid: a sweep is
 *  seen long before (so it never pays the host grid's build), a workload of scattered queries soon after. */
constexpr std::size_t kOneCallsBeforeHostGrid = 256;
} // namespace detail

template <typename PointT>
void
MultiGpuKdSearch<PointT>::SweepTracker::reset ()
{
  if (marked.size () > seen.size ())
    std::fill (seen.begin (), seen.end (), 0);
  else
    for (const std::uint32_t i : marked) seen[i >> 6] = 0;
  marked.clear ();
  active = decided = declined = false;
  distinct = runs = 0;
}

template <typename PointT>
bool
MultiGpuKdSearch<PointT>::SweepTracker::note (std::size_t i, std::size_t n)
{
  if (seen.size () != (n + 63) / 64) seen.assign ((n + 63) / 64, 0);
  auto has = [&] (std::size_t j) { return j < n && (seen[j >> 6] >> (j & 63) & 1u); };
  if (has (i)) return false;
  seen[i >> 6] |= std::uint64_t (1) << (i & 63);
  marked.push_back (static_cast<std::uint32_t> (i));
  ++distinct;
  if ((i >= 1 && has (i - 1)) || (i >= 2 && has (i - 2)) || has (i + 1)) ++runs;
  if (runs < detail::kSweepRuns && distinct < std::max (detail::kSweepDistinct, n / 64)) return false;
  // Decided: the bits are not needed until the key changes.
  decided = true;
  std::vector<std::uint64_t> ().swap (seen);
  std::vector<std::uint32_t> ().swap (marked);
  return true;
}

template <typename PointT>
MultiGpuKdSearch<PointT>::ReadSection::ReadSection (const MultiGpuKdSearch& s)
  : n_ (s.readers_[detail::readerSlot () % kReaderSlots].n)
{
  // seq_cst, paired with waitForReaders(): either the writer sees this count, or this reader sees the
  // pointer the writer stored before it looked.
  n_.fetch_add (1, std::memory_order_seq_cst);
}

template <typename PointT>
MultiGpuKdSearch<PointT>::ReadSection::~ReadSection ()
{
  n_.fetch_sub (1, std::memory_order_release);
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::waitForReaders () const
{
  // A reader's section is a row copy and never waits on mutex_, so this ends within that time.
  for (std::size_t i = 0; i < kReaderSlots; ++i)
    while (readers_[i].n.load (std::memory_order_seq_cst) != 0) std::this_thread::yield ();
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::retireKnnTable () const
{
  if (!knn_table_) return;
  knn_last_.store (nullptr, std::memory_order_seq_cst);
  waitForReaders ();
  knn_table_.reset ();
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::retireRadiusTable () const
{
  if (!radius_table_) return;
  radius_last_.store (nullptr, std::memory_order_seq_cst);
  waitForReaders ();
  radius_table_.reset ();
  radius_table_bytes_ = 0;
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::setCacheBudget (std::size_t bytes)
{
  std::lock_guard<std::mutex> lock (mutex_);
  cache_budget_ = bytes;
  // Tables made under a larger budget go; the sweeps are judged again under this one.
  const std::size_t knn_bytes = knn_table_ ? knnTableBytes (knn_table_->width) : 0;
  if (knn_bytes + radius_table_bytes_ > cacheBudgetBytes ()) {
    retireKnnTable ();
    retireRadiusTable ();
  }
  knn_sweep_.reset ();
  radius_sweep_.reset ();
  knn_declined_.store (0, std::memory_order_relaxed);
  radius_declined_.store (0, std::memory_order_relaxed);
}

template <typename PointT>
std::uint64_t
MultiGpuKdSearch<PointT>::radiusKey (double radius, unsigned int max_nn, bool sorted)
{
  // The radius as the float the engine searches with (positive: its bit 31 is clear, and bit 63 marks
  // the word as a key), max_nn's low 31 bits, the flag.
  const float r = static_cast<float> (radius);
  std::uint32_t bits;
  std::memcpy (&bits, &r, sizeof bits);
  return (std::uint64_t (1) << 63) | (std::uint64_t (bits) << 32) | (std::uint64_t (max_nn & 0x7fffffffu) << 1) | (sorted ? 1u : 0u);
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::declineKnn (SweepTracker& s) const
{
  s.declined = true;
  budget_fallbacks_.fetch_add (1, std::memory_order_relaxed);
  knn_declined_.store (s.k, std::memory_order_relaxed);
}

template <typename PointT>
void
MultiGpuKdSearch<PointT>::declineRadius (SweepTracker& s) const
{
  s.declined = true;
  budget_fallbacks_.fetch_add (1, std::memory_order_relaxed);
  radius_declined_.store (radiusKey (s.radius, s.max_nn, s.sorted), std::memory_order_relaxed);
}

template <typename PointT>
std::size_t
MultiGpuKdSearch<PointT>::cacheBudgetBytes () const
{
  return cache_budget_ ? cache_budget_ : detail::availableHostMemory () / 2;
}

template <typename PointT>
std::size_t
MultiGpuKdSearch<PointT>::cacheBytes () const
{
  std::lock_guard<std::mutex> lock (mutex_);
  return (knn_table_ ? knnTableBytes (knn_table_->width) : 0) + radius_table_bytes_;
}

template <typename PointT>
std::size_t
MultiGpuKdSearch<PointT>::knnTableBytes (int width) const
{
  return input_ ? input_->size () * (static_cast<std::size_t> (width) + 1) * sizeof (std::int32_t) : 0;
}

template <typename PointT>
std::size_t
MultiGpuKdSearch<PointT>::radiusTableEstimate (double radius, unsigned int max_nn) const
{
  // Count the rows of an even sample of the cloud (holes included, as in the table), and allow for the
  // sample's error: the table is 8 bytes an entry and 8 a row.
  const std::size_t n = input_->size (), m = std::min<std::size_t> (n, 256);
  std::vector<float> xyz (3 * m);
  for (std::size_t s = 0; s < m; ++s) {
    const PointT& p = (*input_)[s * n / m];
    xyz[3 * s] = p.x;
    xyz[3 * s + 1] = p.y;
    xyz[3 * s + 2] = p.z;
  }
  const int cap = (max_nn == 0 || max_nn >= n_valid_) ? 0 : static_cast<int> (max_nn);
  RadiusResult r;
  index_->radiusSearch (xyz.data (), m, 3 * sizeof (float), static_cast<float> (radius), r, cap, false);
  const double mean = m ? static_cast<double> (r.offsets[m]) / static_cast<double> (m) : 0.0;
  return static_cast<std::size_t> (1.5 * mean * static_cast<double> (n) * 8.0) + 8 * (n + 1);
}

template <typename PointT>
bool
MultiGpuKdSearch<PointT>::knnSweepStep (index_t i, int k) const
{
  std::lock_guard<std::mutex> lock (mutex_);
  if (knn_table_ && knn_table_->k >= k) return true; // made by another thread while this one waited
  SweepTracker& s = knn_sweep_;
  const bool same = s.active && kSameSweep (k, s.k);
  if (same && s.declined) return false; // the sweep's table did not fit: it goes on query by query
  if (!same || (k > s.k && s.decided)) {
    // Another sweep: a k far from the tracked one, or a larger k than this sweep's table was made for
    // (a table of a smaller k cannot answer it). The table goes, the detection starts again.
    retireKnnTable ();
    s.reset ();
    knn_declined_.store (0, std::memory_order_relaxed);
    s.active = true;
    s.k = k;
  }
  s.k = std::max (s.k, k); // a nearby larger k, before the sweep showed: its table answers both
  if (s.declined || !s.note (static_cast<std::size_t> (i), input_->size ())) return false;
  k = s.k;
  const int width = index_->rowWidth (k);
  const std::size_t nq = input_->size ();
  if (knnTableBytes (width) + radius_table_bytes_ > cacheBudgetBytes ()) {
    declineKnn (s);
    return false;
  }
  try {
    auto fresh = std::make_unique<KnnCache> ();
    fresh->k = k;
    fresh->width = width;
    const std::size_t cells = nq * static_cast<std::size_t> (width);
    fresh->indices.reset (new std::int32_t[std::max<std::size_t> (cells, 1)]);
    fresh->counts.reset (new std::int32_t[std::max<std::size_t> (nq, 1)]);
    // Indices only: the distances are recomputed per call from the cloud (half the copy and the memory).
    const KnnOutput out{fresh->indices.get (), nullptr, fresh->counts.get ()};
    // Queries: every point of the input cloud, rows in the cloud's numbering. Indexed whole, the cloud's
    // points are the devices' own: a self query, nothing uploaded.
    detail::onFreshThread ([&] {
      if (identity_)
        index_->selfKnnInto (k, out);
      else
        index_->knnInto (reinterpret_cast<const float*> (input_->data ()), nq, sizeof (PointT), k, out);
      toCloudNumbering (fresh->indices.get (), cells);
    });
    knn_table_ = std::move (fresh);
  } catch (const std::exception& e) {
    // Out of memory, or the devices failed on the whole cloud: the sweep goes query by query.
    PCL_WARN ("[pcl::multigpu::MultiGpuKdSearch::nearestKSearch] no table of the whole cloud (%s): answering query by query\n", e.what ());
    declineKnn (s);
    return false;
  }
  batches_.fetch_add (1, std::memory_order_relaxed);
  knn_last_.store (knn_table_.get (), std::memory_order_seq_cst);
  return true;
}

template <typename PointT>
bool
MultiGpuKdSearch<PointT>::radiusSweepStep (index_t i, double radius, unsigned int max_nn) const
{
  std::lock_guard<std::mutex> lock (mutex_);
  const bool sorted = sorted_results_;
  const RadiusCache* t = radius_table_.get ();
  if (t && t->radius == radius && t->max_nn == max_nn && t->sorted == sorted) return true;
  SweepTracker& s = radius_sweep_;
  if (!s.active || s.radius != radius || s.max_nn != max_nn || s.sorted != sorted) {
    retireRadiusTable ();
    s.reset ();
    radius_declined_.store (0, std::memory_order_relaxed);
    s.active = true;
    s.radius = radius;
    s.max_nn = max_nn;
    s.sorted = sorted;
  }
  if (s.declined || !s.note (static_cast<std::size_t> (i), input_->size ())) return false;
  const std::size_t knn_bytes = knn_table_ ? knnTableBytes (knn_table_->width) : 0, budget = cacheBudgetBytes ();
  try {
    if (knn_bytes + radiusTableEstimate (radius, max_nn) > budget) {
      declineRadius (s);
      return false;
    }
    auto fresh = std::make_unique<RadiusCache> ();
    fresh->radius = radius;
    fresh->max_nn = max_nn;
    fresh->sorted = sorted;
    const int cap = (max_nn == 0 || max_nn >= n_valid_) ? 0 : static_cast<int> (max_nn);
    detail::onFreshThread ([&] {
      index_->radiusSearch (reinterpret_cast<const float*> (input_->data ()), input_->size (), sizeof (PointT),
                            static_cast<float> (radius), fresh->rows, cap, sorted);
    });
    const std::size_t bytes = fresh->rows.indices.size () * (sizeof (std::int32_t) + sizeof (float)) +
                              fresh->rows.offsets.size () * sizeof (std::int64_t);
    if (knn_bytes + bytes > budget) {
      // The sample under-counted: the rows are here, but keeping them would overrun the budget.
      declineRadius (s);
      return false;
    }
    toCloudNumbering (fresh->rows.indices.data (), fresh->rows.indices.size ());
    radius_table_ = std::move (fresh);
    radius_table_bytes_ = bytes;
  } catch (const std::exception& e) {
    PCL_WARN ("[pcl::multigpu::MultiGpuKdSearch::radiusSearch] no table of the whole cloud (%s): answering query by query\n", e.what ());
    declineRadius (s);
    return false;
  }
  batches_.fetch_add (1, std::memory_order_relaxed);
  radius_last_.store (radius_table_.get (), std::memory_order_seq_cst);
  return true;
}

template <typename PointT>
bool
MultiGpuKdSearch<PointT>::useHostGrid () const
{
  return host_grid_last_.load (std::memory_order_acquire) != nullptr ||
         one_calls_.fetch_add (1, std::memory_order_relaxed) >= detail::kOneCallsBeforeHostGrid;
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

namespace detail {
/** \brief Run a search that PCL declares as returning a count: an exception becomes PCL_ERROR and an
 *  empty answer, as an allocation failure or a device error must not end the caller. */
template <typename F>
inline int
guardedSearch (const char* where, Indices& k_indices, std::vector<float>& k_sqr_distances, F&& search) noexcept
{
  try {
    return search ();
  } catch (const std::exception& e) {
    PCL_ERROR ("[pcl::multigpu::MultiGpuKdSearch::%s] %s\n", where, e.what ());
  } catch (...) {
    PCL_ERROR ("[pcl::multigpu::MultiGpuKdSearch::%s] unknown error\n", where);
  }
  k_indices.clear ();
  k_sqr_distances.clear ();
  return 0;
}
} // namespace detail

template <typename PointT>
int
MultiGpuKdSearch<PointT>::knnAtInput (index_t i, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const
{
  const PointT& point = (*input_)[i];
  const auto q = static_cast<std::size_t> (i);
  for (int attempt = 0; attempt < 2; ++attempt) {
    {
      ReadSection reading (*this);
      const KnnCache* r = knn_last_.load (std::memory_order_seq_cst);
      if (r && r->k >= k)
        return detail::assignCachedRow (input_->data (), point, r->row (q), std::min (r->counts[q], k), k_indices, k_sqr_distances);
    }
    // A declined k goes query by query without the lock (16 threads would queue on it at every call).
    if (attempt == 0) {
      const int declined = knn_declined_.load (std::memory_order_relaxed);
      if ((declined && kSameSweep (k, declined)) || !knnSweepStep (i, k)) break;
    }
  }
  return knnOne (point, k, k_indices, k_sqr_distances);
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::knnOne (const PointT& point, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const
{
  const int kk = std::min<int> (k, static_cast<int> (n_valid_));
  if (!useHostGrid ()) {
    KnnResult r;
    index_->knn (reinterpret_cast<const float*> (&point), 1, sizeof (PointT), kk, r);
    const int found = r.n_queries ? r.counts[0] : 0;
    detail::assignRow (r.row (0), r.distRow (0), found, k_indices, k_sqr_distances);
    toCloudNumbering (k_indices.data (), k_indices.size ());
    return found;
  }
  return knnHost (point, kk, k_indices, k_sqr_distances);
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::knnHost (const PointT& point, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const
{
  const HostGrid* grid = hostGrid ();
  const int kk = std::min<int> (k, static_cast<int> (n_valid_));
  thread_local std::vector<std::uint64_t> scratch;
  scratch.resize (static_cast<std::size_t> (std::max (1, kk)));
  k_indices.resize (static_cast<std::size_t> (kk));
  k_sqr_distances.resize (static_cast<std::size_t> (kk));
  const int found = hostKnn (*grid, point.x, point.y, point.z, kk, INFINITY, scratch.data (), k_indices.data (), k_sqr_distances.data ());
  k_indices.resize (static_cast<std::size_t> (found));
  k_sqr_distances.resize (static_cast<std::size_t> (found));
  toCloudNumbering (k_indices.data (), k_indices.size ());
  return found;
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::nearestKSearch (index_t index, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const
{
  return detail::guardedSearch ("nearestKSearch", k_indices, k_sqr_distances, [&] {
    const index_t i = cloudIndexOf (index);
    if (i < 0) {
      k_indices.clear ();
      k_sqr_distances.clear ();
      return 0;
    }
    return nearestKSearch (*input_, i, k, k_indices, k_sqr_distances);
  });
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::nearestKSearch (const PointCloud& cloud, index_t index, int k, Indices& k_indices,
                                          std::vector<float>& k_sqr_distances) const
{
  return detail::guardedSearch ("nearestKSearch", k_indices, k_sqr_distances, [&] {
    if (index < 0 || index >= static_cast<index_t> (cloud.size ())) {
      k_indices.clear ();
      k_sqr_distances.clear ();
      return 0;
    }
    return nearestKSearch (cloud[index], k, k_indices, k_sqr_distances);
  });
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::nearestKSearch (const PointT& point, int k, Indices& k_indices, std::vector<float>& k_sqr_distances) const
{
  return detail::guardedSearch ("nearestKSearch", k_indices, k_sqr_distances, [&] {
    if (!index_ || k <= 0 || !pcl::isXYZFinite (point)) {
      k_indices.clear ();
      k_sqr_distances.clear ();
      return 0;
    }
    const index_t self = inputIndexOf (point);
    if (self >= 0) return knnAtInput (self, k, k_indices, k_sqr_distances);
    return knnHost (point, k, k_indices, k_sqr_distances);
  });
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
MultiGpuKdSearch<PointT>::radiusAtInput (index_t i, double radius, unsigned int max_nn, Indices& k_indices,
                                         std::vector<float>& k_sqr_distances) const
{
  const bool sorted = sorted_results_;
  const auto q = static_cast<std::size_t> (i);
  for (int attempt = 0; attempt < 2; ++attempt) {
    {
      ReadSection reading (*this);
      const RadiusCache* c = radius_last_.load (std::memory_order_seq_cst);
      if (c && c->radius == radius && c->max_nn == max_nn && c->sorted == sorted) {
        const RadiusResult& r = c->rows;
        const std::int64_t o = r.offsets[q];
        const int count = static_cast<int> (r.offsets[q + 1] - o);
        return detail::assignRow (r.indices.data () + o, r.sqr_distances.data () + o, count, k_indices, k_sqr_distances);
      }
    }
    if (attempt == 0 && (radius_declined_.load (std::memory_order_relaxed) == radiusKey (radius, max_nn, sorted) ||
                         !radiusSweepStep (i, radius, max_nn)))
      break;
  }
  return radiusOne ((*input_)[i], radius, max_nn, k_indices, k_sqr_distances);
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::radiusOne (const PointT& point, double radius, unsigned int max_nn, Indices& k_indices,
                                     std::vector<float>& k_sqr_distances) const
{
  if (!useHostGrid ()) {
    const int cap = (max_nn == 0 || max_nn >= n_valid_) ? 0 : static_cast<int> (max_nn);
    RadiusResult r;
    index_->radiusSearch (reinterpret_cast<const float*> (&point), 1, sizeof (PointT), static_cast<float> (radius), r, cap,
                          sorted_results_);
    const int count = static_cast<int> (r.offsets[1] - r.offsets[0]);
    detail::assignRow (r.indices.data (), r.sqr_distances.data (), count, k_indices, k_sqr_distances);
    toCloudNumbering (k_indices.data (), k_indices.size ());
    return count;
  }
  return radiusHost (point, radius, max_nn, k_indices, k_sqr_distances);
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::radiusHost (const PointT& point, double radius, unsigned int max_nn, Indices& k_indices,
                                      std::vector<float>& k_sqr_distances) const
{
  k_indices.clear ();
  k_sqr_distances.clear ();
  const HostGrid* grid = hostGrid ();
  const float r = static_cast<float> (radius);
  if (max_nn > 0 && max_nn < n_valid_) {
    // The closest max_nn within the radius (FLANN's KNNRadiusResultSet): a capped kNN.
    thread_local std::vector<std::uint64_t> scratch;
    scratch.resize (max_nn);
    k_indices.resize (max_nn);
    k_sqr_distances.resize (max_nn);
    const int found = hostKnn (*grid, point.x, point.y, point.z, static_cast<int> (max_nn), r * r, scratch.data (), k_indices.data (),
                                 k_sqr_distances.data ());
    k_indices.resize (static_cast<std::size_t> (found));
    k_sqr_distances.resize (static_cast<std::size_t> (found));
  } else {
    hostRadius (*grid, point.x, point.y, point.z, r, k_indices, k_sqr_distances);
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
int
MultiGpuKdSearch<PointT>::radiusSearch (index_t index, double radius, Indices& k_indices, std::vector<float>& k_sqr_distances,
                                        unsigned int max_nn) const
{
  return detail::guardedSearch ("radiusSearch", k_indices, k_sqr_distances, [&] {
    const index_t i = cloudIndexOf (index);
    if (i < 0) {
      k_indices.clear ();
      k_sqr_distances.clear ();
      return 0;
    }
    return radiusSearch (*input_, i, radius, k_indices, k_sqr_distances, max_nn);
  });
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::radiusSearch (const PointCloud& cloud, index_t index, double radius, Indices& k_indices,
                                        std::vector<float>& k_sqr_distances, unsigned int max_nn) const
{
  return detail::guardedSearch ("radiusSearch", k_indices, k_sqr_distances, [&] {
    if (index < 0 || index >= static_cast<index_t> (cloud.size ())) {
      k_indices.clear ();
      k_sqr_distances.clear ();
      return 0;
    }
    return radiusSearch (cloud[index], radius, k_indices, k_sqr_distances, max_nn);
  });
}

template <typename PointT>
int
MultiGpuKdSearch<PointT>::radiusSearch (const PointT& point, double radius, Indices& k_indices, std::vector<float>& k_sqr_distances,
                                        unsigned int max_nn) const
{
  return detail::guardedSearch ("radiusSearch", k_indices, k_sqr_distances, [&] {
    if (!index_ || !(radius > 0.0) || !pcl::isXYZFinite (point)) {
      k_indices.clear ();
      k_sqr_distances.clear ();
      return 0;
    }
    const index_t self = inputIndexOf (point);
    if (self >= 0) return radiusAtInput (self, radius, max_nn, k_indices, k_sqr_distances);
    return radiusHost (point, radius, max_nn, k_indices, k_sqr_distances);
  });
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
