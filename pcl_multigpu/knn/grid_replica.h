/** \file grid_replica.h
 *  \brief Internal: one logical device's copy of the grid and the searches it runs. One implementation per
 *  backend (knn_cpu.cpp, knn_cuda.cu); both call the functors of knn_kernel.h. Every method runs on the
 *  device's own host thread (inside DevicePool::run), so a replica is never used by two threads at once. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>

#include "pcl_multigpu/grid/grid.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/smoothing/gabriel_kernel.h"

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief Where a batch of queries comes from: rows [begin, end) of a host array, or the reference points
 *  with indices [begin, end) (self queries, read from the replica's own copy). */
struct QueryBatch
{
  const char* host = nullptr; ///< element 0 of the host array (not of the batch); unused for self
  std::size_t stride = 0;
  std::size_t begin = 0, end = 0;
  bool self = false;
  bool cell_order = true; ///< visit host queries in cell order (false: as given; bench/knn --sweep measures it)
  std::size_t size () const { return end - begin; }
};

/** \brief How an index chooses its grid from a bounding box (KnnIndex::build's, or with GridReplica::build's
 *  rule the one a replica computes itself). */
struct BoundsRule
{
  double points_per_cell = 0.0;
  double cell_size = 0.0;
  GridParams params (const float bmin[3], const float bmax[3], std::size_t n_valid) const
  {
    return makeGridParams (bmin, bmax, n_valid, points_per_cell, cell_size);
  }
};

/** \brief A device's replica of the grid. Output pointers are in this device's memory (host memory for
 *  the CPU backend); row r of an output belongs to query batch.begin + r. */
class GridReplica
{
public:
  virtual ~GridReplica () = default;
  /** \brief The physical device. */
  virtual const Device& device () const = 0;
  /** \brief Build from n host points (stride bytes apart). params comes in as the first choice and goes
   *  out as the final one: when refine is set and the occupied cells hold fewer than target/3 points on
   *  average, the cell edge grows once (deterministically: every replica makes the same choice). With
   *  `rule`, the first choice is made here instead, from the bounding box of this replica's own copy of
   *  the points (on CUDA a reduction on the device after the upload, not a host pass):
   *  rule->params (box, valid count). The box's minima and
   *  maxima do not depend on the order they are taken in, so every replica makes the same choice as the
   *  host's hostBoundingBox would. */
  virtual void build (const char* xyz, std::size_t n, std::size_t stride, GridParams& params, bool refine, double target,
                      const BoundsRule* rule = nullptr) = 0;
  /** \brief Occupied fine cells. */
  virtual std::size_t cells () const = 0;
  /** \brief Working bytes per query of a chunk of k-neighbour queries (k = 0: radius), results excluded. */
  virtual std::size_t bytesPerQuery (std::size_t stride, int k) const = 0;
  /** \brief Bytes per query of a chunk's copy of the queries and, when `sorted`, of their sort (keys and
   *  values, all buffers): the search's working memory that grows with the chunk. */
  virtual std::size_t queryBytesPerQuery (std::size_t stride, bool sorted) const = 0;
  /** \brief kNN rows (width k, k <= validSize) of the batch. */
  virtual void knn (const QueryBatch& batch, int k, float cap2, std::int32_t* idx, float* d2, std::int32_t* counts) = 0;
  /** \brief Neighbours within the radius, per query. */
  virtual void radiusCount (const QueryBatch& batch, float radius, std::uint32_t* counts) = 0;
  /** \brief Fill the neighbours within the radius: query r's start at offsets[r] (relative to the batch). */
  virtual void radiusFill (const QueryBatch& batch, float radius, const std::int64_t* offsets, std::int32_t* idx, float* d2) = 0;
  /** \brief Normals (nx, ny, nz, curvature per query) of the batch from its k nearest (k > 0, capped by a
   *  finite radius) or all neighbours within the radius (k == 0); see normals/normal_search.h. */
  virtual void normals (const QueryBatch& batch, int k, float radius, const float viewpoint[3], float* out) = 0;
  /** \brief Elliptic Gabriel rows (smoothing/gabriel_kernel.h) of the points at sorted positions [begin, end)
   *  of this grid, from their k nearest (themselves excluded). Neighbours are sorted positions, in the kNN
   *  order. Results in this device's memory: offsets gets end - begin + 1 entries from 0, nbr the rows.
   *  Works in chunks of at most `budget` bytes of scratch. Returns the sum of the edge lengths. */
  virtual double gabriel (std::size_t begin, std::size_t end, int k, float alpha, std::size_t budget,
                          DeviceBuffer<std::int64_t>& offsets, DeviceBuffer<std::int32_t>& nbr) = 0;
  /** \brief The valid points in sorted order, minus centre, into out (nv entries, this device's memory). */
  virtual void exportPoints (const float centre[3], SmoothPoint* out) = 0;
  /** \brief The input index of every sorted position (nv entries) into host memory. */
  virtual void sortedIndices (std::uint32_t* host) = 0;
  /** \brief The device-resident grid (pointers in this device's memory), for other modules' kernels. */
  virtual GridView gridView () const = 0;
  /** \brief Position in the sorted points of each input index (this device's memory; ~0 for an invalid
   *  point). */
  virtual const std::uint32_t* positions () const = 0;
  /** \brief Copy bytes between this device's memory and the host (blocking). */
  virtual void copy (void* dst, const void* src, std::size_t bytes) = 0;
  /** \brief Times of the last call. */
  KnnTimings timings;
};

/** \brief The CPU backend's replica for logical device i of the pool. */
std::unique_ptr<GridReplica> makeCpuReplica (const DevicePool& pool, std::size_t i);
/** \brief The CUDA backend's replica (throws InvalidArgument in a CPU-only build). */
std::unique_ptr<GridReplica> makeCudaReplica (const DevicePool& pool, std::size_t i);

/** \brief Bounding box and count of the finite points (host, parallel). */
void hostBoundingBox (const char* xyz, std::size_t n, std::size_t stride, float bmin[3], float bmax[3], std::size_t& n_valid);

/** \brief Whether the grid gets a dense cell table (its Morton space is at most max(2^22, 4 n) entries),
 *  and that table's size. The same choice on every backend. */
bool useDenseTable (const GridParams& p);
std::uint64_t denseTableSize (const GridParams& p);

/** \brief Milliseconds since an arbitrary origin (steady clock). */
double nowMs ();

} // namespace detail
} // namespace multigpu
} // namespace pcl
