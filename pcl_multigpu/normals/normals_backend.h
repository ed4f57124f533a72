/** \file normals_backend.h
 *  \brief Internal: the normals of one query batch on one device's grid (normals_cpu.cpp,
 *  normals_cuda.cu): out gets (nx, ny, nz, curvature) a row, in that device's memory; row r is query
 *  batch.begin + r. k > 0 (capped by a finite radius) or k == 0 (every point within the radius). */
#pragma once

#include <cstddef>

#include "pcl_multigpu/grid/device_grid.h"

namespace pcl {
namespace multigpu {
namespace detail {

void normalRowsCpu (DeviceGrid& g, const QueryBatch& b, int k, float radius, const float vp[3], float* out);
void normalRowsCuda (DeviceGrid& g, const QueryBatch& b, int k, float radius, const float vp[3], float* out);

inline void
normalRows (DeviceGrid& g, const QueryBatch& b, int k, float radius, const float vp[3], float* out)
{
  if (g.device ().isCuda ()) normalRowsCuda (g, b, k, radius, vp, out);
  else normalRowsCpu (g, b, k, radius, vp, out);
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
