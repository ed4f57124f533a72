#include "pcl_multigpu/grid/grid.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {

double
defaultPointsPerCell (int k, bool gpu)
{
  // On the GPU a warp serves a query (knn_warp.cuh): a candidate costs a lane, not a thread's list
  // insertion, while a query that leaves the 3x3x3 block costs a coarser pass, so the GPU takes the
  // volume argument below with a higher ceiling (k = 100: 35 points per cell, the k-th neighbour at 0.88
  // cell edges). Run 2's sweep of the thread-per-query kernel had put its best at m = 2 (bench/NOTES-knn.md).
  if (gpu) return std::min (48.0, std::max (2.0, 0.35 * static_cast<double> (k)));
  // A query is finished after the 3x3x3 block around its cell when its k-th neighbour is closer than
  // the block's faces (>= one cell edge away). With m points per cell of a filled volume the k-th
  // neighbour lies at (3k / (4 pi m))^(1/3) cell edges, so m >= 0.24 k finishes most queries there;
  // a little more (0.35 k) lets the rest finish without a coarser pass. Bounded so that tiny k still
  // reads whole cells and large k leaves the work to the coarser levels. Measured in bench/knn --sweep.
  return std::min (24.0, std::max (2.0, 0.35 * static_cast<double> (k)));
}

namespace {

void
finishParams (GridParams& p)
{
  float extent = 0.f;
  for (int a = 0; a < 3; ++a) {
    const double len = static_cast<double> (p.bmax[a]) - static_cast<double> (p.bmin[a]);
    const double cells = std::floor (len / static_cast<double> (p.h)) + 1.0;
    if (cells > double (1 << kMortonBits))
      throw InvalidArgument ("pcl_multigpu: grid cell size too small for the box (more than 2^21 cells on an axis)");
    p.dims[a] = static_cast<std::int32_t> (cells);
    p.lo[a] = p.bmin[a];
    extent = std::max ({extent, std::fabs (p.bmin[a]), std::fabs (p.bmax[a])});
  }
  p.max_level = 0;
  while (((p.dims[0] - 1) >> p.max_level) > 0 || ((p.dims[1] - 1) >> p.max_level) > 0 || ((p.dims[2] - 1) >> p.max_level) > 0)
    ++p.max_level;
  // Float rounding when assigning points to cells and computing bounds is a few ulps of the largest
  // coordinate; keep every lower bound that much short of the exact one.
  p.margin = 1e-4f * p.h + 16.f * std::numeric_limits<float>::epsilon () * extent;
}

} // namespace

GridParams
makeGridParams (const float bmin[3], const float bmax[3], std::size_t n_valid, double points_per_cell, double cell_size)
{
  GridParams p;
  p.n_valid = n_valid;
  double len[3], vol = 1.0, max_len = 0.0;
  for (int a = 0; a < 3; ++a) {
    p.bmin[a] = bmin[a];
    p.bmax[a] = bmax[a];
    len[a] = static_cast<double> (bmax[a]) - static_cast<double> (bmin[a]);
    max_len = std::max (max_len, len[a]);
  }
  double h = cell_size;
  if (!(h > 0.0)) {
    const double n = static_cast<double> (std::max<std::size_t> (1, n_valid));
    const double m = points_per_cell > 0.0 ? points_per_cell : defaultPointsPerCell (16);
    // Degenerate axes (a plane, a line) do not count toward the volume.
    const double floor_len = std::max (max_len * 1e-3, 1e-30);
    int dims_used = 0;
    for (int a = 0; a < 3; ++a)
      if (len[a] > floor_len) {
        vol *= len[a];
        ++dims_used;
      }
    if (dims_used == 0) h = std::max (max_len, 1e-6 * std::max (1.0, std::fabs (static_cast<double> (bmin[0]))));
    else h = std::pow (vol * m / n, 1.0 / dims_used);
    // Never more than 2^20 cells on an axis, and at least a cell of 1e-6 relative size.
    h = std::max (h, max_len / double (1 << 20));
    if (!(h > 0.0) || !std::isfinite (h)) h = 1.0;
  }
  p.h = static_cast<float> (h);
  finishParams (p);
  return p;
}

double
refineFactor (const GridParams& p, std::size_t occupied_cells, double target)
{
  if (occupied_cells == 0 || p.n_valid == 0) return 1.0;
  const double occupancy = static_cast<double> (p.n_valid) / static_cast<double> (occupied_cells);
  if (occupancy > target / 3.0 && occupancy < 3.0 * target) return 1.0;
  // Never below the resolution bound makeGridParams keeps (2^20 cells on an axis).
  double max_len = 0.0;
  for (int a = 0; a < 3; ++a) max_len = std::max (max_len, static_cast<double> (p.bmax[a]) - static_cast<double> (p.bmin[a]));
  const double factor = std::sqrt (target / occupancy);
  if (factor < 1.0 && static_cast<double> (p.h) * factor < max_len / double (1 << 20)) return 1.0;
  return factor;
}

GridParams
rescaleGrid (const GridParams& in, double factor)
{
  GridParams p = in;
  p.h = static_cast<float> (static_cast<double> (in.h) * factor);
  finishParams (p);
  return p;
}

} // namespace multigpu
} // namespace pcl
