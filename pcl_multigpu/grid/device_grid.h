/** \file device_grid.h
 *  \brief Internal: one logical device's copy of the grid (its build, its read-only view, the input index
 *  of every sorted point), with one implementation per backend: CpuGrid (grid_cpu.h) and CudaGrid
 *  (grid_cuda.cuh). The grid knows no algorithm: kNN, normals, the Gabriel rows and the ICP
 *  correspondences run their own kernels over view() in their own folders. Every method runs on the
 *  device's own host thread (inside DevicePool::run), so a grid is never used by two threads at once. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>

#include "pcl_multigpu/grid/grid.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief Where a batch of queries comes from: rows [begin, end) of a host array, or the reference points
 *  with indices [begin, end) (self queries, read from the grid's own copy). */
struct QueryBatch
{
  const char* host = nullptr; ///< element 0 of the host array (not of the batch); unused for self
  std::size_t stride = 0;
  std::size_t begin = 0, end = 0;
  bool self = false;
  bool cell_order = true; ///< visit host queries in cell order (false: as given; bench/knn --sweep measures it)
  std::size_t size () const { return end - begin; }
};

/** \brief How an index chooses its grid from a bounding box (the host's, or with DeviceGrid::build's rule
 *  the one a device computes over its own copy of the points). */
struct BoundsRule
{
  double points_per_cell = 0.0;
  double cell_size = 0.0;
  GridParams params (const float bmin[3], const float bmax[3], std::size_t n_valid) const
  {
    return makeGridParams (bmin, bmax, n_valid, points_per_cell, cell_size);
  }
};

/** \brief Wall-clock times of a grid's last build, or of the last algorithm call on it (milliseconds). */
struct GridTimings
{
  double build_ms = 0.0;
  double upload_ms = 0.0;
  double search_ms = 0.0;
  std::size_t scratch_bytes = 0; ///< working memory held at the end of the call (see KnnTimings)
};

/** \brief A device's copy of the grid. Pointers it returns are in this device's memory (host memory for
 *  the CPU backend). */
class DeviceGrid
{
public:
  virtual ~DeviceGrid () = default;
  /** \brief The physical device. */
  virtual const Device& device () const = 0;
  /** \brief Build from n host points (stride bytes apart). params comes in as the first choice and goes
   *  out as the final one: when refine is set and the occupied cells hold far more or fewer than target
   *  points on average, the cell edge changes (refineFactor; deterministic: every device makes the same
   *  choice). With `rule`, the first choice is made here instead, from the bounding box of this device's
   *  own copy of the points (on CUDA a reduction on the device after the upload): rule->params (box,
   *  valid count). Minima and maxima do not depend on the order they are taken in, so every device makes
   *  the choice hostBoundingBox would. */
  virtual void build (const char* xyz, std::size_t n, std::size_t stride, GridParams& params, bool refine, double target,
                      const BoundsRule* rule = nullptr) = 0;
  /** \brief Occupied fine cells. */
  virtual std::size_t cells () const = 0;
  /** \brief The read-only view the search functors take (pointers in this device's memory). */
  virtual GridView view () const = 0;
  /** \brief Position in the sorted points of each input index (this device's memory; ~0 for an invalid
   *  point). */
  virtual const std::uint32_t* positions () const = 0;
  /** \brief The input index of every sorted position (validSize entries) into host memory. */
  virtual void sortedIndices (std::uint32_t* host) = 0;
  /** \brief Bytes per query of a chunk's copy of the queries and, when `sorted`, of their sort into cell
   *  order: the staging memory that grows with a chunk. */
  virtual std::size_t queryBytesPerQuery (std::size_t stride, bool sorted) const = 0;
  /** \brief Copy bytes between this device's memory and the host (blocking, on the device's stream). */
  virtual void copy (void* dst, const void* src, std::size_t bytes) = 0;
  /** \brief Times of the last build or algorithm call. */
  GridTimings timings;
};

/** \brief The CPU backend's grid for logical device i of the pool. */
std::unique_ptr<DeviceGrid> makeCpuGrid (const DevicePool& pool, std::size_t i);
/** \brief The CUDA backend's grid (throws InvalidArgument in a CPU-only build). */
std::unique_ptr<DeviceGrid> makeCudaGrid (const DevicePool& pool, std::size_t i);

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
