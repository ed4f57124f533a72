/** \file gabriel_search.h
 *  \brief The elliptic Gabriel row of one grid point: its kNN (knn_kernel.h), then the test of
 *  gabriel_kernel.h. One functor for the CPU loops and the CUDA kernels. */
#pragma once

#include <cmath>
#include <cstdint>

#include "pcl_multigpu/knn/knn_kernel.h"
#include "pcl_multigpu/smoothing/gabriel_kernel.h"

namespace pcl {
namespace multigpu {

/** \brief Scratch of one row: keys for k + 1 entries, coordinates and positions for k. */
struct GabrielScratch
{
  std::uint64_t* keys;
  float* cx;
  float* cy;
  float* cz;
  std::int32_t* pos;
};

/** \brief The test of a row's m candidates (s.cx/cy/cz: their coordinates relative to the point, nearest
 *  first; s.pos: their names): writes the names of those that stay to row, in candidate order; returns
 *  how many, and the sum of their distances to the point (a float, in that order) in len. */
PCL_MULTIGPU_HD int
gabrielSelect (GabrielScratch s, int m, float alpha2, std::int32_t* row, float& len)
{
  int kept = 0;
  float sum = 0.f;
  for (int c = 0; c < m; ++c) {
    if (!ellipticGabriel (s.cx, s.cy, s.cz, c, alpha2)) continue;
    row[kept++] = s.pos[c];
    sum += sqrtf (s.cx[c] * s.cx[c] + s.cy[c] * s.cy[c] + s.cz[c] * s.cz[c]);
  }
  len = sum;
  return kept;
}

/** \brief The EGN of the grid point p among its k nearest (itself excluded; index_at(e), e < count: the
 *  input index of its e-th nearest of k + 1): writes its neighbours' sorted positions to row (at most k),
 *  in kNN order; returns how many, and the sum of their distances to the point in len. where maps input
 *  indices to sorted positions. gabrielRow: with its own kNN search. */
template <typename IndexAt>
PCL_MULTIGPU_HD int
gabrielRowFrom (const GridView& g, const std::uint32_t* where, const GridPoint& p, int k, float alpha2, GabrielScratch s, int count,
                IndexAt index_at, std::int32_t* row, float& len)
{
  int m = 0;
  for (int e = 0; e < count && m < k; ++e) {
    const std::int32_t idx = index_at (e);
    if (idx == p.index) continue;
    const std::uint32_t q = where[idx];
    const GridPoint c = g.points[q];
    s.cx[m] = c.x - p.x;
    s.cy[m] = c.y - p.y;
    s.cz[m] = c.z - p.z;
    s.pos[m] = static_cast<std::int32_t> (q);
    ++m;
  }
  return gabrielSelect (s, m, alpha2, row, len);
}

PCL_MULTIGPU_HD int
gabrielRow (const GridView& g, const std::uint32_t* where, std::size_t j, int k, float alpha2, GabrielScratch s,
            std::int32_t* row, float& len)
{
  const GridPoint p = g.points[j];
  KnnList list{s.keys, k + 1, 0};
  knnSearch (g, p.x, p.y, p.z, INFINITY, list);
  return gabrielRowFrom (g, where, p, k, alpha2, s, list.count, [&] (int e) { return list.index (e); }, row, len);
}

/** \brief The same row from the point's k + 1 nearest already found (their input indices, nearest first,
 *  `count` of them): the CUDA path that takes them from the warp kNN. */
PCL_MULTIGPU_HD int
gabrielRowFromList (const GridView& g, const std::uint32_t* where, std::size_t j, int k, float alpha2, GabrielScratch s,
                    const std::int32_t* nearest, int count, std::int32_t* row, float& len)
{
  const GridPoint p = g.points[j]; // a copy: the loop reads it once, not a load per candidate
  return gabrielRowFrom (g, where, p, k, alpha2, s, count, [&] (int e) { return nearest[e]; }, row, len);
}

} // namespace multigpu
} // namespace pcl
