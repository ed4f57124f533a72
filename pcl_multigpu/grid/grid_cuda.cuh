/** \file grid_cuda.cuh
 *  \brief Internal (nvcc only): the CUDA backend's DeviceGrid, and how the algorithms' kernels read the
 *  queries it stages (host queries uploaded and put in cell order, or its own sorted points). */
#pragma once

#include <cuda_runtime.h>

#include <cstddef>
#include <cstdint>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/launch.cuh"

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief Point i of a device array of structs, stride bytes apart. */
__device__ __forceinline__ const float*
rawPoint (const char* raw, std::size_t stride, std::size_t i)
{
  return reinterpret_cast<const float*> (raw + i * stride);
}

/** \brief Where a kernel's queries come from (CudaGrid::stage). */
struct StagedQueries
{
  const char* raw = nullptr;            ///< the batch's uploaded queries (host batches)
  std::size_t stride = 0;
  const std::uint32_t* order = nullptr; ///< cell order (host) or selected sorted positions (self); null: identity
  std::size_t n = 0;
  bool self = false;
  std::size_t row_base = 0;             ///< self: first reference index of the batch
  /// self without order: query t is the sorted point sorted_begin + t; sorted_rows: its row is t (the
  /// Gabriel rows' chunks), else its reference index - row_base.
  std::size_t sorted_begin = 0;
  bool sorted_rows = false;
};

/** \brief Query t's coordinates; returns the row it is answered in. */
__device__ __forceinline__ std::size_t
loadQuery (const GridView& g, const StagedQueries& a, std::size_t t, float q[3])
{
  if (a.self) {
    const GridPoint p = g.points[a.order ? a.order[t] : a.sorted_begin + t];
    q[0] = p.x;
    q[1] = p.y;
    q[2] = p.z;
    return a.sorted_rows ? t : static_cast<std::size_t> (p.index) - a.row_base;
  }
  const std::size_t r = a.order ? a.order[t] : t;
  const float* p = rawPoint (a.raw, a.stride, r);
  q[0] = p[0];
  q[1] = p[1];
  q[2] = p[2];
  return r;
}

/** \brief The sorted points [begin, begin + n) of the grid as self queries answered in rows 0..n-1. */
inline StagedQueries
sortedRange (std::size_t begin, std::size_t n)
{
  StagedQueries a;
  a.self = true;
  a.n = n;
  a.sorted_begin = begin;
  a.sorted_rows = true;
  return a;
}

/** \brief A CUDA logical device's grid: built on the device (keys, CUB radix sort, run-length
 *  compaction, optional dense table), with the staging of query batches that every algorithm's kernels
 *  share. Scratch buffers are kept between calls. */
class CudaGrid : public DeviceGrid
{
public:
  CudaGrid (const DevicePool& pool, std::size_t i);

  const Device& device () const override { return device_; }
  void build (const char* xyz, std::size_t n, std::size_t stride, GridParams& params, bool refine, double target,
              const BoundsRule* rule) override;
  std::size_t cells () const override { return n_cells_; }
  GridView view () const override;
  const std::uint32_t* positions () const override { return where_.data (); }
  void sortedIndices (std::uint32_t* host) override;
  std::size_t queryBytesPerQuery (std::size_t stride, bool sorted) const override { return stride + (sorted ? 2 * 8 + 2 * 4 : 0); }
  void copy (void* dst, const void* src, std::size_t bytes) override;

  cudaStream_t stream () const { return stream_; }
  void sync () const;
  /** \brief Stage a batch: host queries uploaded (timings.upload_ms) and, with the batch's cell order,
   *  sorted by cell; self queries as the grid's sorted points, restricted to the batch's index range. */
  void stage (const QueryBatch& b, StagedQueries& a);
  /** \brief Input indices of the non-finite points, ascending (this device's memory), and their count. */
  const std::uint32_t* invalid () const { return invalid_.data (); }
  std::size_t invalidCount () const { return n_invalid_; }
  /** \brief Working memory an algorithm keeps between calls on this grid (grows, never shrinks). */
  template <typename T>
  T*
  workspace (std::size_t count)
  {
    work_.reserve (device_, std::max (work_.size (), count * sizeof (T)));
    return reinterpret_cast<T*> (work_.data ());
  }
  /** \brief Bytes held by the staging and the workspace (KnnTimings::scratch_bytes). */
  std::size_t scratchBytes () const;

private:
  void sortKeys (const char* raw, std::size_t n, std::size_t stride, const GridParams& p);
  void deviceBounds (const char* raw, std::size_t n, std::size_t stride, float bmin[3], float bmax[3], std::size_t& n_valid);
  void buildOnce (const char* raw, std::size_t n, std::size_t stride, const GridParams& params);
  void copyIn (void* dst, const void* src, std::size_t bytes);
  void upload (const QueryBatch& b, StagedQueries& a);
  void prepareSelf (const QueryBatch& b, StagedQueries& a);

  Device device_;
  cudaStream_t stream_;
  GridParams params_;
  std::size_t n_cells_ = 0;
  std::size_t n_invalid_ = 0;
  DeviceBuffer<GridPoint> points_;
  DeviceBuffer<std::uint64_t> cell_keys_;
  DeviceBuffer<std::uint32_t> cell_start_;
  DeviceBuffer<std::uint32_t> dense_;
  DeviceBuffer<std::uint32_t> invalid_;
  DeviceBuffer<std::uint32_t> where_; ///< position in points_ of each input index
  // scratch, reused between calls
  DeviceBuffer<std::uint64_t> keys_[2];
  DeviceBuffer<std::uint32_t> values_[2];
  DeviceBuffer<std::uint32_t> counts_;
  DeviceBuffer<int> runs_;
  DeviceBuffer<char> temp_;
  DeviceBuffer<char> qraw_;
  DeviceBuffer<char> flags_;
  DeviceBuffer<char> work_;
};

} // namespace detail
} // namespace multigpu
} // namespace pcl
