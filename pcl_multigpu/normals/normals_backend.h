/** \file normals_backend.h
 *  \brief Internal: the normals of one query batch on one device's grid (normals_cpu.cpp,
 *  normals_cuda.cu): out gets (nx, ny, nz, curvature) a row, in that device's memory; row r is query
 *  batch.begin + r. k > 0 (capped by a finite radius) or k == 0 (every point within the radius). */
#pragma once

#include <cstddef>
#include <functional>

#include "pcl_multigpu/grid/device_grid.h"

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief A CPU batch's progress (optional): the rows done since the last call, on the batch's first
 *  thread (the caller's), every kRowsStep rows of one of its threads and once at the end with the rest (the
 *  calls add up to the batch's size). What it throws is rethrown once the batch is done. */
using RowsDone = std::function<void (std::size_t rows)>;

void normalRowsCpu (DeviceGrid& g, const QueryBatch& b, int k, float radius, const float vp[3], float* out, const RowsDone& rows_done = {});
void normalRowsCuda (DeviceGrid& g, const QueryBatch& b, int k, float radius, const float vp[3], float* out);

/** \brief rows_done: CPU only (the CUDA backend's callers count its chunks). */
inline void
normalRows (DeviceGrid& g, const QueryBatch& b, int k, float radius, const float vp[3], float* out, const RowsDone& rows_done = {})
{
  if (g.device ().isCuda ()) normalRowsCuda (g, b, k, radius, vp, out);
  else normalRowsCpu (g, b, k, radius, vp, out, rows_done);
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
