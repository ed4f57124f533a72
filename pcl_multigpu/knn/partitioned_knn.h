/** \file partitioned_knn.h
 *  \brief PartitionedKnnIndex: exact kNN and radius search over a reference set cut into spatial partitions with halos
 *  (grid/partition.h), each partition indexed and searched on its own. One design, used three ways:
 *  - out of core on one device: the partitions stream through it (each partition's KnnIndex built, its
 *    queries answered, its memory given back) when the points and their grids do not fit;
 *  - over the devices of a pool without replication: partition j lives on logical device j mod D, so a
 *    device holds about N / D points plus the halo, where KnnIndex holds all N on every device;
 *  - over the ranks of a Communicator (threads, or MPI processes with comm_mpi.h): each rank gives its
 *    share of the points and of the queries and gets the rows of its queries; points and queries move to
 *    the rank whose partition owns their cell.
 *
 *  The rows are KnnIndex's, bit for bit: the k smallest (squared distance, index) pairs over every valid
 *  point, indices global (rank r's point i is offset(r) + i, offset(r) = the points of the ranks before
 *  it), the same whatever the partitions, devices or ranks. Why: a query is searched in the partition
 *  that owns its cell, over that partition's points and halo; the row is complete when its k-th distance
 *  is provably complete (SpatialPartition::complete(): every point missing from that local set is farther). A
 *  row that is not is sent on to every other partition whose points' box lies within its k-th distance,
 *  and the rows merge by (squared distance, global index): each partition returns the k smallest of a
 *  set that holds every true neighbour it owns. Distances are squaredDistance() of the same floats on
 *  every path, so they carry the same bits.
 *
 *  Semantics as KnnIndex (knn_index.h): NaN points are not indexed; a NaN query finds nothing; row width
 *  min(k, valid points over all ranks); -1 / +inf past the count; the radius cap is strict (d2 < r^2). */
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <limits>
#include <memory>
#include <mutex>
#include <vector>

#include "pcl_multigpu/grid/partition.h"
#include "pcl_multigpu/knn/knn_options.h"
#include "pcl_multigpu/runtime/comm.h"
#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/runtime/host_memory.h"

namespace pcl {
namespace multigpu {

class KnnIndex;
struct RadiusResult;

/** \brief How a PartitionedKnnIndex cuts and keeps its partitions. */
struct PartitionOptions
{
  /// Partitions of each rank (0: automatic: the logical devices of the pool, more when the points, their
  /// grids and the queries' working memory would not fit device_memory; always a multiple of the devices).
  int parts_per_rank = 0;
  /// Bytes of each logical device that a partition's index and its queries may use (0: 70% of its free
  /// memory at build()). A small value forces the out-of-core path (the tests do so on the CPU).
  std::size_t device_memory = 0;
  /// Points a cell of the partition grid aims at (<= 0: max(16, k hint)), so that the k-th neighbour of
  /// nearly every query lies inside the one-cell halo (partition.h says why).
  double points_per_cell = 0.0;
  /// The partitions' own indexes (their cell size, kernel, query order; memory_budget is set from
  /// device_memory).
  KnnOptions knn;
};

/** \brief kNN rows with global 64-bit indices (this rank's queries, in their order). */
struct PartitionedKnnResult
{
  std::size_t n_queries = 0;
  int k = 0;                          ///< row width: min(k asked, valid points over all ranks)
  HostVector<std::int64_t> indices;  ///< n_queries * k, -1 where fewer were found
  HostVector<float> sqr_distances;   ///< n_queries * k, +inf where fewer were found
  HostVector<std::int32_t> counts;   ///< neighbours found per query

  const std::int64_t* row (std::size_t q) const { return indices.data () + q * static_cast<std::size_t> (k); }
  const float* distRow (std::size_t q) const { return sqr_distances.data () + q * static_cast<std::size_t> (k); }
};

/** \brief Radius-search rows in CSR form with global 64-bit indices (this rank's queries, in their order):
 *  query q's neighbours are [offsets[q], offsets[q + 1]), sorted by (squared distance, global index). */
struct PartitionedRadiusResult
{
  std::size_t n_queries = 0;
  std::vector<std::int64_t> offsets; ///< n_queries + 1
  HostVector<std::int64_t> indices;
  HostVector<float> sqr_distances;
};

/** \brief What the last build() and query cost, on this rank (the bytes: what this rank sent). */
struct PartitionStats
{
  int parts = 0;                        ///< partitions in all
  int parts_per_rank = 0;
  bool resident = false;                ///< the partitions' indexes stay built between queries
  std::uint64_t owned_points = 0;       ///< points this rank's partitions own
  std::uint64_t halo_points = 0;        ///< halo copies this rank's partitions hold
  std::uint64_t largest_part = 0;       ///< points (own + halo) of this rank's largest partition
  std::uint64_t build_bytes_sent = 0;   ///< points sent to other ranks by build() (records of 24 bytes)
  std::uint64_t queries_forwarded = 0;  ///< rows of this rank's partitions sent on to other partitions
  std::uint64_t query_bytes_sent = 0;   ///< queries and rows sent to other ranks by the last query
  std::uint64_t capped_searches = 0;    ///< searches of the last query that capIndex answered (kNN round two, radius rounds): over its index, or none when no point lies within any row's cap
  std::uint64_t capped_points = 0;      ///< the points those capped indexes held, all together
  double build_ms = 0.0;                ///< the last build(), collective steps included
  double exchange_ms = 0.0;             ///< the last query's all-to-all exchanges
  double search_ms = 0.0;               ///< the last query's partition searches (index builds included when streaming)
};

/** \brief Exact kNN over partitions; see the file's description. Every method but the getters is
 *  collective over the communicator. Not copyable. It keeps its largest working buffers between queries
 *  (a partition's rows on each logical device, the rows exchanged with the other ranks), as KnnIndex keeps
 *  its device buffers: a repeated query writes into pages it has; the destructor frees them. */
class PartitionedKnnIndex
{
public:
  /** \brief On this rank's pool (the default pool when null) and a communicator (this process alone
   *  when null). */
  explicit PartitionedKnnIndex (DevicePool::Ptr pool = nullptr, Communicator::Ptr comm = nullptr);
  ~PartitionedKnnIndex ();
  PartitionedKnnIndex (const PartitionedKnnIndex&) = delete;
  PartitionedKnnIndex& operator= (const PartitionedKnnIndex&) = delete;

  /** \brief Options from the next build() on. */
  void setOptions (const PartitionOptions& options) { options_ = options; }
  const PartitionOptions& getOptions () const { return options_; }

  /** \brief Collective: index this rank's n points (stride_bytes apart from xyz; copied, so the array
   *  may go after the call). k_hint tunes the cell sizes. Throws InvalidArgument on every rank when any
   *  rank's input is bad. */
  void build (const float* xyz, std::size_t n, std::size_t stride_bytes = 3 * sizeof (float), int k_hint = 16);

  /** \brief Points this rank gave to build(), valid or not. */
  std::size_t localSize () const { return n_local_; }
  /** \brief Global index of this rank's first point. */
  std::uint64_t localOffset () const { return offset_; }
  /** \brief Every rank's first global index, and the points of all ranks last (size() + 1 entries). */
  const std::vector<std::uint64_t>& rankOffsets () const { return rank_offsets_; }
  /** \brief Points over all ranks, valid or not. */
  std::uint64_t globalSize () const { return n_global_; }
  /** \brief Valid points over all ranks. */
  std::uint64_t validSize () const { return partition_.validPoints (); }
  /** \brief The partition (the same on every rank). */
  const SpatialPartition& partition () const { return partition_; }
  /** \brief Costs of the last build() and query. */
  const PartitionStats& stats () const { return stats_; }
  /** \brief The ranks it is collective over. */
  const Communicator::Ptr& communicator () const { return comm_; }
  /** \brief This rank's devices. */
  const DevicePool::Ptr& devicePool () const { return pool_; }

  /** \brief Collective: kNN (or hybrid kNN with a radius cap) of this rank's nq queries. */
  void knn (const float* queries, std::size_t nq, std::size_t stride_bytes, int k, PartitionedKnnResult& out,
            float radius = std::numeric_limits<float>::infinity ());
  /** \brief Collective: kNN of this rank's own points (query i = its point i; a point is its own first
   *  neighbour, ties by the smaller global index). */
  void selfKnn (int k, PartitionedKnnResult& out, float radius = std::numeric_limits<float>::infinity ());

  /** \brief Collective: radius search of this rank's nq queries: every valid point with squared distance
   *  < radius^2, rows sorted as KnnIndex::radiusSearch()'s sorted rows; max_nn > 0 keeps the max_nn
   *  closest (the hybrid kNN's rows, compacted). */
  void radiusSearch (const float* queries, std::size_t nq, std::size_t stride_bytes, float radius, PartitionedRadiusResult& out,
                     int max_nn = 0);

private:
  struct Part;
  struct Round;
  /** \brief Search each partition's queries of the round on its device; deliver(j, job) takes partition
   *  j's rows as soon as they are found (then they are freed), from that device's thread. */
  void runRound (Round& round, int k, float radius, const std::function<void (std::size_t, Round&)>& deliver);
  KnnIndex& partIndex (Part& part, std::size_t device);
  /** \brief A few rows on a streamed partition (kNN round two, radius rounds): an index of only those of
   *  its points that can enter one of the job's rows (within some row's cap, or the radius), where
   *  rebuilding the whole partition's index for a few rows would cost its upload and grid again. Null
   *  where it would not pay (see the definition); `none`: no point can enter any row (then null too). The
   *  rows are the whole index's, bit for bit. Counts what it answers into stats_ (capped_*). */
  std::unique_ptr<KnnIndex> capIndex (const Part& part, const Round& round, std::size_t j, float radius, std::size_t device, bool& none);
  void query (Round& round, int k, float radius, PartitionedKnnResult& out);
  /** \brief Send a row that is not provably complete on: a record to every partition but from_part whose
   *  own points' box lies within sqrt(bound2) of qp (less the grid's rounding margin). */
  void sendOn (const float* qp, float bound2, int from_part, std::uint64_t pos, int origin, std::vector<std::vector<char>>& forwards);
  /** \brief Each of this rank's queries to the rank and partition that own its cell (collective). */
  void route (const float* queries, std::size_t nq, std::size_t stride, Round& round);
  /** \brief As runRound(), a radius search: deliver(j, job, rows) gets partition j's rows (local indices). */
  void runRadiusRound (Round& round, float radius, const std::function<void (std::size_t, const Round&, const RadiusResult&)>& deliver);
  void distribute (const char* base, std::size_t n, std::size_t stride, int parts_per_rank);
  int rankOf (std::uint64_t global_index) const;

  /** \brief A logical device's rows of one partition search (local indices), kept between queries. */
  struct Scratch
  {
    HostVector<std::int32_t> idx;
    HostVector<float> d2;
    HostVector<std::int32_t> counts;
  };

  DevicePool::Ptr pool_;
  Communicator::Ptr comm_;
  PartitionOptions options_;
  std::vector<Scratch> scratch_;                       ///< one a logical device
  std::vector<std::vector<char>> replies_ws_, recv_ws_; ///< a query's rows to and from the other ranks
  std::vector<DevicePool::Ptr> device_pools_; ///< one single-device pool a logical device of pool_
  SpatialPartition partition_;
  std::vector<std::unique_ptr<Part>> parts_;  ///< this rank's partitions
  std::vector<float> part_boxes_;             ///< 6 a partition (all ranks'): min xyz, max xyz of its own points
  std::vector<std::uint64_t> rank_offsets_;   ///< size() + 1
  std::uint64_t offset_ = 0, n_global_ = 0;
  std::size_t n_local_ = 0;
  std::size_t budget_ = 0;                    ///< bytes of a logical device the partitions may use
  int k_hint_ = 16;
  bool resident_ = false;
  PartitionStats stats_;
  std::mutex stats_mutex_; ///< capIndex's counts, from the devices' threads
};

} // namespace multigpu
} // namespace pcl
