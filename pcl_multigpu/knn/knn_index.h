/** \file knn_index.h
 *  \brief KnnIndex: the engine's exact grid kNN, hybrid kNN and radius search over a device pool.
 *
 *  Plain arrays in, plain arrays out (no PCL, no CUDA types). Points are read from any array of structs
 *  whose first three floats are x, y, z, given the stride in bytes (12 for packed xyz, 16 for
 *  pcl::PointXYZ, 32 for pcl::PointNormal ...), so PCL clouds are read in place.
 *
 *  Semantics, the same on every backend and every split of devices:
 *  - reference points with a NaN or infinite coordinate are not in the index and are never returned;
 *    such a query finds nothing (count 0);
 *  - kNN rows are sorted by squared distance, ties by the smaller index; k larger than the number of
 *    valid points returns them all (the row width is min(k, validSize())); unfilled slots hold index -1
 *    and squared distance +inf;
 *  - hybrid kNN (a radius cap): at most k neighbours with squared distance < radius^2;
 *  - radius search: every point with squared distance < radius^2 (the strict test of
 *    pcl::search::KdTree / FLANN), at most max_nn of them (the closest ones) when max_nn > 0;
 *  - exact: no approximation parameter.
 *
 *  Cell size: cubic cells of edge h = (V m / n)^(1/d) over the d non-degenerate axes of the reference
 *  box (volume or area V, n valid points), m = defaultPointsPerCell(k) = clamp(0.35 k, 2, 24) points per
 *  cell on the CPU backend (measured by a sweep), clamp(0.35 k, 2, 48) on CUDA (the warp kernel; the same
 *  volume argument, its sweep still to run); when the occupied cells then hold more than 3m or fewer than
 *  m/3 points on average (the points
 *  lie on a surface, not in a volume), h is scaled by sqrt(m / occupancy), at most twice.
 *  setCellSize() forces h. The rule and its measurement are in
 *  bench/NOTES-knn.md.
 *
 *  Multi-device: queries are split into contiguous ranges, one per logical device; each device holds its
 *  own replica of the grid and its own results. Memory: queries are processed in chunks sized to the
 *  device's free memory (or setMemoryBudget()); chunking never changes a result. */
#pragma once

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <memory>
#include <vector>

#include "pcl_multigpu/grid/grid.h"
#include "pcl_multigpu/knn/knn_options.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {

/** \brief kNN results in host memory: n_queries rows of k, row-major, 64-bit offsets. */
struct KnnResult
{
  std::size_t n_queries = 0;
  int k = 0;                          ///< row width: min(k asked, valid reference points)
  std::vector<std::int32_t> indices;  ///< n_queries * k, -1 where fewer were found
  std::vector<float> sqr_distances;   ///< n_queries * k, +inf where fewer were found
  std::vector<std::int32_t> counts;   ///< neighbours found per query

  const std::int32_t* row (std::size_t q) const { return indices.data () + q * static_cast<std::size_t> (k); }
  const float* distRow (std::size_t q) const { return sqr_distances.data () + q * static_cast<std::size_t> (k); }
};

/** \brief Caller-owned host arrays for knnInto() / selfKnnInto(): nq x rowWidth(k) indices and squared
 *  distances, nq counts. sqr_distances may be null: indices only (half the copy from a GPU; the caller
 *  recomputes a distance with squaredDistance() of knn_kernel.h, bit for bit the engine's). */
struct KnnOutput
{
  std::int32_t* indices = nullptr;
  float* sqr_distances = nullptr;
  std::int32_t* counts = nullptr;
};

/** \brief kNN results left on the devices: one part per logical device, for its query range. */
struct DeviceKnnResult
{
  /** \brief One device's rows. */
  struct Part
  {
    std::size_t pool_index = 0; ///< logical device in the pool
    void* stream = nullptr;     ///< the pool's stream of that device: toHost's copies run on it
    Range queries;              ///< the queries whose rows these are
    DeviceBuffer<std::int32_t> indices;
    DeviceBuffer<float> sqr_distances;
    DeviceBuffer<std::int32_t> counts;
  };
  std::size_t n_queries = 0;
  int k = 0;
  std::vector<Part> parts;

  /** \brief Copy everything to host memory (in the original query order). */
  KnnResult toHost () const;
};

/** \brief Radius-search results in CSR form: the neighbours of query q are [offsets[q], offsets[q+1]). */
struct RadiusResult
{
  std::size_t n_queries = 0;
  std::vector<std::int64_t> offsets; ///< n_queries + 1
  std::vector<std::int32_t> indices;
  std::vector<float> sqr_distances;
};

/** \brief Wall-clock times of the last build or query, in milliseconds (the slowest device). */
struct KnnTimings
{
  double build_ms = 0.0;    ///< grid construction on the devices (points already there)
  double upload_ms = 0.0;   ///< host-to-device copies
  double search_ms = 0.0;   ///< the search itself (query sort included)
  double download_ms = 0.0; ///< device-to-host copies of results
  std::size_t chunks = 0;   ///< query chunks processed (all devices)
  /// Working memory of the search on the device that held the most: what it allocated beyond its points,
  /// its grid and the results (a chunk's copy of the queries, the query sort's keys and values, CUB's
  /// temporary storage, the lists of k > 128), as held at the end of the call (buffers keep their
  /// largest size). The chunks keep the query copy and sort within 8% of the results from 2^16 queries a
  /// chunk up; the lists of k > 128 (8k bytes a query) come on top.
  std::size_t scratch_bytes = 0;
};

namespace detail {
class DeviceGrid;
struct KnnIndexAccess;
} // namespace detail

/** \brief Exact grid-based kNN / radius search over a device pool. Not copyable; movable. Queries are
 *  const and may run from several threads at once. */
class KnnIndex
{
public:
  /** \brief An empty index on the pool (the default pool when null). */
  explicit KnnIndex (DevicePool::Ptr pool = nullptr);
  ~KnnIndex ();
  KnnIndex (KnnIndex&&) noexcept;
  KnnIndex& operator= (KnnIndex&&) noexcept;

  /** \brief Use this pool from the next build() on. */
  void setDevicePool (DevicePool::Ptr pool);
  /** \brief The pool in use. */
  const DevicePool::Ptr& getDevicePool () const { return pool_; }
  /** \brief Options from the next build() (cell size, points per cell, bounds) or query (the rest) on. */
  void setOptions (const KnnOptions& options) { options_ = options; }
  /** \brief The options in use. */
  const KnnOptions& getOptions () const { return options_; }
  /** \brief Force the fine cell edge (<= 0: automatic, the default). */
  void setCellSize (double h) { options_.cell_size = h; }
  /** \brief Points per cell the automatic rule aims at (<= 0: from the k hint of build()). */
  void setPointsPerCell (double m) { options_.points_per_cell = m; }
  /** \brief Whether kNN visits host queries in cell order (the default; false: in the given order, the
   *  same answers, slower: for measurements). */
  void setQueryCellOrder (bool on) { options_.query_cell_order = on; }
  /** \brief Bytes of working memory each logical device may use for a query (0: from its free memory). */
  void setMemoryBudget (std::size_t bytes) { options_.memory_budget = bytes; }
  /** \brief Which CUDA kernel answers k-neighbour queries (KnnKernel; the same answers). */
  void setKernel (KnnKernel kernel) { options_.kernel = kernel; }

  /** \brief Build the grid over n points read at stride_bytes from xyz (host memory). k_hint is the k the
   *  queries will mostly use; it only tunes the cell size. An empty or all-NaN cloud gives an empty index
   *  (every query finds nothing). Throws InvalidArgument for a bad stride, DeviceError on device failure. */
  void build (const float* xyz, std::size_t n, std::size_t stride_bytes = 3 * sizeof (float), int k_hint = 16);

  /** \brief From now until the next build(): rows name point i as labels[i] (n = size() labels, each
   *  in [0, 2^31), copied to every device), in every kNN, self-kNN and radius row; null: as given again.
   *  The ties keep their order by point index, so ascending labels give rows ordered as by label. The
   *  mapping runs where the rows are found (on a GPU, before they come down): a caller whose own numbering
   *  is not the points' order (a partition's global indices) gets its rows without a gather on the host,
   *  whose random reads of one 64-byte line an entry bound it by the memory's bandwidth. */
  void setRowLabels (const std::int32_t* labels);
  /** \brief Whether rows carry labels (setRowLabels()). */
  bool hasRowLabels () const { return !labels_.empty (); }

  /** \brief Points given to build(), valid or not. */
  std::size_t size () const { return n_points_; }
  /** \brief Finite points in the index. */
  std::size_t validSize () const { return params_.n_valid; }
  /** \brief The grid's geometry (identical on every device). */
  const GridParams& gridParams () const { return params_; }
  /** \brief Occupied fine cells. */
  std::size_t occupiedCells () const { return n_cells_; }

  /** \brief kNN (radius = +inf) or hybrid kNN of nq host queries; results to host memory.
   *  Throws InvalidArgument for k < 1 or a bad stride. */
  void knn (const float* queries, std::size_t nq, std::size_t stride_bytes, int k, KnnResult& out,
            float radius = std::numeric_limits<float>::infinity ()) const;
  /** \brief As knn(), into caller-owned arrays (KnnOutput, rowWidth(k) entries a row) that need not be
   *  initialised: no serial zero-fill of a std::vector first (for 4M queries x 40 that is 1.3 GB of page
   *  faults on one thread); the arrays are first touched by all host threads. */
  void knnInto (const float* queries, std::size_t nq, std::size_t stride_bytes, int k, const KnnOutput& out,
                float radius = std::numeric_limits<float>::infinity ()) const;
  /** \brief As selfKnn(), into caller-owned arrays (see knnInto()). */
  void selfKnnInto (int k, const KnnOutput& out, float radius = std::numeric_limits<float>::infinity ()) const;
  /** \brief Entries per row for k: min(k, validSize()). */
  int rowWidth (int k) const { return static_cast<int> (std::min<std::size_t> (static_cast<std::size_t> (k < 0 ? 0 : k), params_.n_valid)); }
  /** \brief As knn(), the results left on the devices (no chunking of results: they must fit). */
  void knnOnDevices (const float* queries, std::size_t nq, std::size_t stride_bytes, int k, DeviceKnnResult& out,
                     float radius = std::numeric_limits<float>::infinity ()) const;
  /** \brief kNN of the reference points themselves (query i = reference point i of build(); a point is
   *  its own first neighbour; rows of invalid points find nothing). Served from the devices' own sorted
   *  copy of the points, in cell order. */
  void selfKnn (int k, KnnResult& out, float radius = std::numeric_limits<float>::infinity ()) const;

  /** \brief As selfKnn(), the results left on the devices. */
  void selfKnnOnDevices (int k, DeviceKnnResult& out, float radius = std::numeric_limits<float>::infinity ()) const;

  /** \brief Radius search of nq host queries; rows sorted by (d2, index) when sorted, else in the grid's
   *  order (deterministic). max_nn > 0 keeps the max_nn closest (then always sorted). */
  void radiusSearch (const float* queries, std::size_t nq, std::size_t stride_bytes, float radius, RadiusResult& out,
                     int max_nn = 0, bool sorted = true) const;

  /** \brief Bytes of working memory device i may use now (setMemoryBudget() or 70% of its free memory). */
  std::size_t memoryBudget (std::size_t i) const { return budget (i); }

  /** \brief Timings of the last build() or query on this thread's last call. */
  const KnnTimings& lastTimings () const { return timings_; }

private:
  friend struct detail::KnnIndexAccess;
  struct Batch;
  void knnImpl (const Batch& batch, int k, float radius, KnnResult* host, DeviceKnnResult* dev, const KnnOutput* raw = nullptr) const;
  std::size_t budget (std::size_t device) const;
  /** \brief Queries per chunk on a device for per_query working bytes: what the budget holds, at least 1,
   *  at most the range and 2^30 (CUB's item counts are int). */
  std::size_t chunkSize (std::size_t device, std::size_t per_query, std::size_t range) const;
  /** \brief Device i's copy of the row labels (null without labels). */
  const std::int32_t* labelsOn (std::size_t device) const;

  DevicePool::Ptr pool_;
  std::vector<std::unique_ptr<detail::DeviceGrid>> grids_;
  GridParams params_;
  std::size_t n_points_ = 0;
  std::size_t n_cells_ = 0;
  KnnOptions options_;
  mutable KnnTimings timings_;
  std::vector<std::int32_t> labels_;                       ///< setRowLabels(), host copy
  std::vector<DeviceBuffer<std::int32_t>> device_labels_;   ///< a GPU device's copy (empty for a CPU device)
};

} // namespace multigpu
} // namespace pcl
