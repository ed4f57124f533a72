/** \file knn_kernel.h
 *  \brief The per-query work of exact kNN, hybrid kNN and radius search on the grid, written once for the
 *  host and the device (PCL_MULTIGPU_HD): the CPU backend calls it in an OpenMP loop, the CUDA backend
 *  from a kernel, so CPU-only CI tests the logic the GPU runs.
 *
 *  The search (the paper's Section 3.2, Algorithms 1-4, made exact everywhere):
 *  - level 0: the query's cell, then the 26 cells around it (the "offset 1" shell);
 *  - when the offset would reach 2, the cell edge doubles (level L+1) and the search restarts at offset 1:
 *    the 3x3x3 block of coarse cells around the query, minus the block already searched. Queries outside
 *    the box start in the layer of cells just outside it, so a far query reaches the points in a few
 *    levels;
 *  - every cell whose box is farther than the current k-th distance (or the radius cap) is skipped;
 *  - a query stops after a block when every point outside the block is provably farther than its k-th
 *    candidate (Figure 2's condition, computed as the distance from the query to the grid outside the
 *    block, less a rounding margin), or when no grid cell is left outside.
 *  Candidates are ordered by (squared distance, index), so the answer is the k smallest such pairs: the
 *  same on every backend, for every split of the queries and every visiting order. */
#pragma once

#include <cmath>
#include <cstdint>

#include "pcl_multigpu/grid/grid.h"
#include "pcl_multigpu/runtime/hd.h"

namespace pcl {
namespace multigpu {

/** \brief A sorted candidate list of capacity k over caller-provided storage (registers/local memory on
 *  the device, the output row on the host). Ascending by (d2, index). */
struct KnnList
{
  float* d2;
  std::int32_t* idx;
  int k;
  int count;

  /** \brief Squared distance a candidate must not exceed to enter (the k-th, or the cap while not full). */
  PCL_MULTIGPU_HD float
  bound (float cap2) const
  {
    return count < k ? cap2 : d2[k - 1];
  }

  /** \brief Offer a candidate already known to be within the cap. */
  PCL_MULTIGPU_HD void
  offer (float d, std::int32_t i)
  {
    int j;
    if (count < k) {
      j = count++;
    } else {
      if (d > d2[k - 1] || (d == d2[k - 1] && i > idx[k - 1])) return;
      j = k - 1;
    }
    while (j > 0 && (d2[j - 1] > d || (d2[j - 1] == d && idx[j - 1] > i))) {
      d2[j] = d2[j - 1];
      idx[j] = idx[j - 1];
      --j;
    }
    d2[j] = d;
    idx[j] = i;
  }
};

/** \brief Squared distance as every backend and the tests' brute force compute it. */
PCL_MULTIGPU_HD float
squaredDistance (float ax, float ay, float az, float bx, float by, float bz)
{
  const float dx = ax - bx, dy = ay - by, dz = az - bz;
  return dx * dx + dy * dy + dz * dz;
}

/** \brief True when all three coordinates are finite. */
PCL_MULTIGPU_HD bool
finite3 (float x, float y, float z)
{
#if defined(__CUDA_ARCH__)
  return isfinite (x) && isfinite (y) && isfinite (z);
#else
  return std::isfinite (x) && std::isfinite (y) && std::isfinite (z);
#endif
}

namespace detail {

/** \brief Visit the cells of the block [c0, c1] at `level` (clipped to the grid) that are not inside the
 *  block [s0, s1] at `level - 1` (pass s0 > s1 for none); skip cells whose lower bound exceeds
 *  visitor.bound(); hand every point of a remaining cell to visitor.point(). At level >= 1 each cell is
 *  opened as its eight children so that the skip applies to the finer boxes. */
template <typename Visitor>
PCL_MULTIGPU_HD void
visitBlock (const GridView& g, const float q[3], int level, const std::int32_t c0[3], const std::int32_t c1[3],
            const std::int32_t s0[3], const std::int32_t s1[3], Visitor& visitor)
{
  std::int32_t lo[3], hi[3];
  for (int a = 0; a < 3; ++a) {
    const std::int32_t top = (g.p.dims[a] - 1) >> level;
    lo[a] = c0[a] < 0 ? 0 : c0[a];
    hi[a] = c1[a] > top ? top : c1[a];
    if (lo[a] > hi[a]) return;
  }
  std::int32_t c[3];
  for (c[2] = lo[2]; c[2] <= hi[2]; ++c[2])
    for (c[1] = lo[1]; c[1] <= hi[1]; ++c[1])
      for (c[0] = lo[0]; c[0] <= hi[0]; ++c[0]) {
        if (level == 0) {
          if (c[0] >= s0[0] && c[0] <= s1[0] && c[1] >= s0[1] && c[1] <= s1[1] && c[2] >= s0[2] && c[2] <= s1[2]) continue;
          if (g.cellLowerBound2 (q, c, 0) > visitor.bound ()) continue;
          std::uint32_t b, e;
          g.cellRange (c[0], c[1], c[2], 0, b, e);
          for (std::uint32_t j = b; j < e; ++j) visitor.point (g.points[j]);
          continue;
        }
        if (g.cellLowerBound2 (q, c, level) > visitor.bound ()) continue;
        for (int child = 0; child < 8; ++child) {
          std::int32_t cc[3] = {2 * c[0] + (child & 1), 2 * c[1] + ((child >> 1) & 1), 2 * c[2] + ((child >> 2) & 1)};
          bool inside = true, in_grid = true;
          for (int a = 0; a < 3; ++a) {
            inside = inside && cc[a] >= s0[a] && cc[a] <= s1[a];
            in_grid = in_grid && cc[a] <= ((g.p.dims[a] - 1) >> (level - 1));
          }
          if (inside || !in_grid) continue;
          if (g.cellLowerBound2 (q, cc, level - 1) > visitor.bound ()) continue;
          std::uint32_t b, e;
          g.cellRange (cc[0], cc[1], cc[2], level - 1, b, e);
          for (std::uint32_t j = b; j < e; ++j) visitor.point (g.points[j]);
        }
      }
}

struct KnnVisitor
{
  float q[3];
  float cap2;
  KnnList* list;
  PCL_MULTIGPU_HD float bound () const { return list->bound (cap2); }
  PCL_MULTIGPU_HD void
  point (const GridPoint& p)
  {
    const float d = squaredDistance (q[0], q[1], q[2], p.x, p.y, p.z);
    if (d < cap2) list->offer (d, p.index);
  }
};

/** \brief Fine-cell box [b0, b1] covered by the block [c0, c1] of cells at `level`. */
PCL_MULTIGPU_HD void
fineBox (const std::int32_t c0[3], const std::int32_t c1[3], int level, std::int32_t b0[3], std::int32_t b1[3])
{
  for (int a = 0; a < 3; ++a) {
    b0[a] = c0[a] * (1 << level);
    b1[a] = (c1[a] + 1) * (1 << level) - 1;
  }
}

} // namespace detail

/** \brief Exact k nearest neighbours of q among the grid's points with squared distance < cap2 (INFINITY
 *  for plain kNN); the list receives them sorted by (d2, index). Returns the number of levels used. */
PCL_MULTIGPU_HD int
knnSearch (const GridView& g, float qx, float qy, float qz, float cap2, KnnList& list)
{
  list.count = 0;
  if (g.p.n_valid == 0 || list.k <= 0 || !finite3 (qx, qy, qz)) return 0;
  detail::KnnVisitor v{{qx, qy, qz}, cap2, &list};
  const float* q = v.q;
  std::int32_t c[3] = {g.cellCoord (qx, 0), g.cellCoord (qy, 1), g.cellCoord (qz, 2)};
  const std::int32_t none0[3] = {1, 1, 1}, none1[3] = {0, 0, 0};
  std::int32_t b0[3], b1[3];
  bool exhausted = false;

  // Level 0, offset 0: the query's own cell.
  detail::visitBlock (g, q, 0, c, c, none0, none1, v);
  float out2 = g.outsideLowerBound2 (q, c, c, exhausted);
  if (exhausted || out2 > v.bound ()) return 1;

  // Level 0, offset 1.
  std::int32_t s0[3], s1[3];
  for (int a = 0; a < 3; ++a) {
    s0[a] = c[a] - 1;
    s1[a] = c[a] + 1;
  }
  detail::visitBlock (g, q, 0, s0, s1, c, c, v);
  out2 = g.outsideLowerBound2 (q, s0, s1, exhausted);
  if (exhausted || out2 > v.bound ()) return 1;

  // Coarser levels, offset 1 each, minus the block of the level below.
  for (int level = 1;; ++level) {
    std::int32_t n0[3], n1[3];
    for (int a = 0; a < 3; ++a) {
      const std::int32_t cl = c[a] >> level; // floor, also for -1
      n0[a] = cl - 1;
      n1[a] = cl + 1;
    }
    detail::visitBlock (g, q, level, n0, n1, s0, s1, v);
    detail::fineBox (n0, n1, level, b0, b1);
    out2 = g.outsideLowerBound2 (q, b0, b1, exhausted);
    if (exhausted || out2 > v.bound () || level > g.p.max_level + 1) return level + 1;
    for (int a = 0; a < 3; ++a) {
      s0[a] = n0[a];
      s1[a] = n1[a];
    }
  }
}

namespace detail {

/** \brief Level whose cells are at least the radius wide, so the 3x3x3 block around the query's cell holds
 *  the whole ball. */
PCL_MULTIGPU_HD int
radiusLevel (const GridView& g, float radius)
{
  int level = 0;
  while (level < g.p.max_level && g.p.h * static_cast<float> (1u << level) < radius) ++level;
  return level;
}

struct CountVisitor
{
  float q[3];
  float r2;
  std::uint32_t count;
  PCL_MULTIGPU_HD float bound () const { return r2; }
  PCL_MULTIGPU_HD void point (const GridPoint& p) { count += squaredDistance (q[0], q[1], q[2], p.x, p.y, p.z) < r2 ? 1u : 0u; }
};

struct FillVisitor
{
  float q[3];
  float r2;
  std::int32_t* idx;
  float* d2;
  std::uint32_t count;
  PCL_MULTIGPU_HD float bound () const { return r2; }
  PCL_MULTIGPU_HD void
  point (const GridPoint& p)
  {
    const float d = squaredDistance (q[0], q[1], q[2], p.x, p.y, p.z);
    if (d < r2) {
      idx[count] = p.index;
      d2[count] = d;
      ++count;
    }
  }
};

template <typename Visitor>
PCL_MULTIGPU_HD void
radiusVisit (const GridView& g, float radius, Visitor& v)
{
  if (g.p.n_valid == 0 || !(radius > 0.f) || !finite3 (v.q[0], v.q[1], v.q[2])) return;
  const int level = radiusLevel (g, radius);
  const std::int32_t none0[3] = {1, 1, 1}, none1[3] = {0, 0, 0};
  std::int32_t c0[3], c1[3];
  for (int a = 0; a < 3; ++a) {
    const std::int32_t cl = g.cellCoord (v.q[a], a) >> level;
    c0[a] = cl - 1;
    c1[a] = cl + 1;
  }
  // visitBlock opens the level's cells as children; at level 0 it scans cells directly.
  visitBlock (g, v.q, level, c0, c1, none0, none1, v);
}

} // namespace detail

/** \brief Number of grid points with squared distance < radius^2 from q. */
PCL_MULTIGPU_HD std::uint32_t
radiusCount (const GridView& g, float qx, float qy, float qz, float radius)
{
  detail::CountVisitor v{{qx, qy, qz}, radius * radius, 0u};
  detail::radiusVisit (g, radius, v);
  return v.count;
}

/** \brief Write the grid points within the radius (squared distance < radius^2) into idx/d2, in the
 *  grid's visiting order; returns how many (as radiusCount gives). */
PCL_MULTIGPU_HD std::uint32_t
radiusFill (const GridView& g, float qx, float qy, float qz, float radius, std::int32_t* idx, float* d2)
{
  detail::FillVisitor v{{qx, qy, qz}, radius * radius, idx, d2, 0u};
  detail::radiusVisit (g, radius, v);
  return v.count;
}

} // namespace multigpu
} // namespace pcl
