/** \file host_grid.h
 *  \brief HostGrid: the grid in host memory, searched one query at a time from any thread, without the
 *  device pool. The CPU backend's replicas are HostGrids; the PCL adapters use one to answer per-point
 *  calls on arbitrary points with no device round trip (knn/host_knn.h: the same functors as KnnIndex, the
 *  same answers). */
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

#include "pcl_multigpu/grid/grid.h"

namespace pcl {
namespace multigpu {

/** \brief The grid over a set of reference points, in host memory. Queries are const and thread-safe. */
class HostGrid
{
public:
  /** \brief Build over n points read at stride_bytes (NaN/Inf skipped), choosing the grid as KnnIndex does
   *  for k_hint (cell_size > 0 forces the cell edge). Uses up to `threads` OpenMP threads (0: all). */
  void build (const float* xyz, std::size_t n, std::size_t stride_bytes, int k_hint = 16, double cell_size = 0.0, int threads = 0);
  /** \brief Build with given parameters; when refine, adjust the cell edge as KnnIndex does (refineFactor). */
  void build (const char* xyz, std::size_t n, std::size_t stride, GridParams& params, bool refine, double target, int threads);

  /** \brief The view the functors read. */
  GridView view () const;
  const GridParams& params () const { return params_; }
  std::size_t size () const { return where_.size (); }
  std::size_t validSize () const { return points_.size (); }
  std::size_t cells () const { return keys_.size (); }
  /** \brief Points in grid (cell) order, with their input index. */
  const std::vector<GridPoint>& points () const { return points_; }
  /** \brief Position in points() of input point i, or kInvalid for a non-finite one. */
  std::uint32_t position (std::size_t i) const { return where_[i]; }
  /** \brief position() of every input point, as an array. */
  const std::uint32_t* positions () const { return where_.data (); }
  /** \brief Input indices of the non-finite points, ascending. */
  const std::vector<std::uint32_t>& invalid () const { return invalid_; }

  static constexpr std::uint32_t kInvalid = ~std::uint32_t (0);

private:
  void buildOnce (const char* xyz, std::size_t n, std::size_t stride, const GridParams& params);

  int threads_ = 1;
  GridParams params_;
  std::vector<GridPoint> points_;
  std::vector<std::uint64_t> keys_;
  std::vector<std::uint32_t> start_;
  std::vector<std::uint32_t> dense_;
  std::vector<std::uint32_t> where_;
  std::vector<std::uint32_t> invalid_;
};

} // namespace multigpu
} // namespace pcl
