/** \file gabriel_rows.h
 *  \brief The elliptic Gabriel rows of a range of a device's grid points and the export of its points for
 *  the smoothing passes, on either backend (gabriel_rows_cpu.cpp, gabriel_rows_cuda.cu). */
#pragma once

#include <cstddef>
#include <cstdint>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/exact_sum.h"
#include "pcl_multigpu/smoothing/gabriel_kernel.h"

namespace pcl {
namespace multigpu {

/** \brief How the CUDA backend finds a point's elliptic Gabriel row. The same rows in the same order and
 *  the same length sums every way; the CPU backend has one way (gabrielRow of gabriel_search.h). */
enum class GabrielKernel
{
  WarpTest,    ///< the k + 1 nearest by the warp kNN, then the test by a warp a point: the default, the fastest measured
  ThreadTest,  ///< the warp kNN's lists, the test by a thread a point (gabrielRowFromList)
  ThreadSearch ///< the search and the test by a thread a point (gabrielRow, the portable functor)
};

namespace detail {

/** \brief Elliptic Gabriel rows of the points at sorted positions [begin, end) of the grid, from their k
 *  nearest (themselves excluded). Neighbours are sorted positions, in the kNN order. Results in the
 *  grid's device memory: offsets gets end - begin + 1 entries from 0, nbr the rows. Works in chunks of at
 *  most `budget` bytes of scratch. Returns the exact sum of the rows' edge lengths (of each row's float
 *  sum, the same bits on either backend): the same for every split of the rows over devices and ranks
 *  (PartitionedSmoother reproduces it). k <= 127 on CUDA. */
ExactFloatSum gabrielRows (DeviceGrid& grid, std::size_t begin, std::size_t end, int k, float alpha, std::size_t budget, GabrielKernel kernel,
                    DeviceBuffer<std::int64_t>& offsets, DeviceBuffer<std::int32_t>& nbr);
/** \brief A device's local array for the passes (SmoothDevice::encode's LocalRows), minus centre, into
 *  out (device memory): the points at sorted positions [begin, end), then those at halo[0, halo_n)
 *  (sorted positions, in the grid's memory). */
void exportPoints (DeviceGrid& grid, const float centre[3], std::size_t begin, std::size_t end, const std::uint32_t* halo,
                   std::size_t halo_n, SmoothPoint* out);

ExactFloatSum gabrielRowsCpu (DeviceGrid& grid, std::size_t begin, std::size_t end, int k, float alpha, std::size_t budget,
                       DeviceBuffer<std::int64_t>& offsets, DeviceBuffer<std::int32_t>& nbr);
ExactFloatSum gabrielRowsCuda (DeviceGrid& grid, std::size_t begin, std::size_t end, int k, float alpha, std::size_t budget, GabrielKernel kernel,
                        DeviceBuffer<std::int64_t>& offsets, DeviceBuffer<std::int32_t>& nbr);
void exportPointsCpu (DeviceGrid& grid, const float centre[3], std::size_t begin, std::size_t end, const std::uint32_t* halo,
                      std::size_t halo_n, SmoothPoint* out);
void exportPointsCuda (DeviceGrid& grid, const float centre[3], std::size_t begin, std::size_t end, const std::uint32_t* halo,
                       std::size_t halo_n, SmoothPoint* out);

inline ExactFloatSum
gabrielRows (DeviceGrid& grid, std::size_t begin, std::size_t end, int k, float alpha, std::size_t budget, GabrielKernel kernel,
             DeviceBuffer<std::int64_t>& offsets, DeviceBuffer<std::int32_t>& nbr)
{
  return grid.device ().isCuda () ? gabrielRowsCuda (grid, begin, end, k, alpha, budget, kernel, offsets, nbr)
                                  : gabrielRowsCpu (grid, begin, end, k, alpha, budget, offsets, nbr);
}

inline void
exportPoints (DeviceGrid& grid, const float centre[3], std::size_t begin, std::size_t end, const std::uint32_t* halo, std::size_t halo_n,
              SmoothPoint* out)
{
  if (grid.device ().isCuda ()) exportPointsCuda (grid, centre, begin, end, halo, halo_n, out);
  else exportPointsCpu (grid, centre, begin, end, halo, halo_n, out);
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
