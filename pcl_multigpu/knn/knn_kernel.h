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
#include <cstring>

#include "pcl_multigpu/grid/grid.h"
#include "pcl_multigpu/runtime/hd.h"

namespace pcl {
namespace multigpu {

/** \brief A sorted candidate list of capacity k over caller-provided storage (local memory on the
 *  device, a per-thread buffer on the host). Each candidate is one 64-bit key, squared distance bits
 *  above and index below, so that one integer comparison orders by (d2, index) and an insertion moves
 *  one word per step. */
struct KnnList
{
  std::uint64_t* keys;
  int k;
  int count;
  /** \brief keys[k - 1] once the list is full (a register copy: the hot reject test reads no memory). */
  std::uint64_t worst = ~std::uint64_t (0);

  /** \brief The key of a candidate (d >= 0). */
  PCL_MULTIGPU_HD static std::uint64_t
  pack (float d, std::int32_t i)
  {
    return (static_cast<std::uint64_t> (floatBits (d)) << 32) | static_cast<std::uint32_t> (i);
  }
  /** \brief Squared distance of entry j. */
  PCL_MULTIGPU_HD float dist (int j) const { return bitsFloat (static_cast<std::uint32_t> (keys[j] >> 32)); }
  /** \brief Index of entry j. */
  PCL_MULTIGPU_HD std::int32_t index (int j) const { return static_cast<std::int32_t> (static_cast<std::uint32_t> (keys[j])); }

  /** \brief Empty the list. */
  PCL_MULTIGPU_HD void
  clear ()
  {
    count = 0;
    worst = ~std::uint64_t (0);
  }

  /** \brief Squared distance a candidate must not exceed to enter (the k-th, or the cap while not full). */
  PCL_MULTIGPU_HD float
  bound (float cap2) const
  {
    return count < k ? cap2 : bitsFloat (static_cast<std::uint32_t> (worst >> 32));
  }

  /** \brief Offer a candidate already known to be within the cap. */
  PCL_MULTIGPU_HD void
  offer (float d, std::int32_t i)
  {
    const std::uint64_t key = pack (d, i);
    int j;
    if (count < k) {
      j = count++;
    } else {
      if (key >= worst) return;
      j = k - 1;
    }
    while (j > 0 && keys[j - 1] > key) {
      keys[j] = keys[j - 1];
      --j;
    }
    keys[j] = key;
    if (count == k) worst = keys[k - 1];
  }

  /** \brief Write the row: indices and squared distances, -1 / +inf past count. */
  PCL_MULTIGPU_HD void
  write (std::int32_t* idx, float* d2) const
  {
    for (int j = 0; j < k; ++j) {
      idx[j] = j < count ? index (j) : -1;
      d2[j] = j < count ? dist (j) : INFINITY;
    }
  }
};

/** \brief Lists of at most this many neighbours visit the first shell in a fixed order; longer ones sort
 *  it by lower bound first. */
constexpr int kShellSortMinK = 4;

/** \brief True when a list whose k-th key is `worst` can take no point of index >= `index` any more:
 *  the list is full of points at squared distance 0 (coincident with the query) and the k-th of them
 *  has an index <= `index`. A cell lists its points by ascending input index (both grids sort (cell,
 *  index) pairs), so once this holds for a point of a cell, the rest of that cell is skipped: a later
 *  point has distance >= 0 and a larger index, so a larger key. This keeps a cluster of L coincident
 *  points (LiDAR no-returns at the origin, merged scans) from costing L candidates a query, L^2 in all,
 *  and changes no result. An empty or partly filled list has worst ~0 (distance bits non-zero). */
PCL_MULTIGPU_HD bool
coincidentFull (std::uint64_t worst, std::int32_t index)
{
  return (worst >> 32) == 0 && static_cast<std::uint32_t> (worst) <= static_cast<std::uint32_t> (index);
}

namespace detail {

/** \brief The cells [lo, hi] at `level` of the box [b0, b1] (cell coordinates at that level, inclusive)
 *  clipped to the grid and to the ball of squared radius `bound` around q; false when none is left. */
PCL_MULTIGPU_HD bool
clipBox (const GridView& g, const float q[3], int level, const std::int32_t b0[3], const std::int32_t b1[3], float bound,
         std::int32_t lo[3], std::int32_t hi[3])
{
  const float hl = g.p.h * static_cast<float> (std::uint32_t (1) << level);
  const float reach = bound < INFINITY ? sqrtf (bound) + 2.f * g.p.margin : INFINITY;
  for (int a = 0; a < 3; ++a) {
    const std::int32_t top = (g.p.dims[a] - 1) >> level;
    lo[a] = b0[a] < 0 ? 0 : b0[a];
    hi[a] = b1[a] > top ? top : b1[a];
    if (reach < INFINITY) { // only cells the ball around q can reach
      const float tlo = (q[a] - reach - g.p.lo[a]) / hl, thi = (q[a] + reach - g.p.lo[a]) / hl;
      if (!(thi >= 0.f) || tlo >= static_cast<float> (top + 1)) return false;
      if (tlo > static_cast<float> (lo[a])) lo[a] = static_cast<std::int32_t> (tlo);
      if (thi < static_cast<float> (hi[a])) hi[a] = static_cast<std::int32_t> (thi);
    }
    if (lo[a] > hi[a]) return false;
  }
  return true;
}

/** \brief Visit the cells at `level` of the box [b0, b1] (cell coordinates at that level, inclusive),
 *  clipped to the grid and to the query's current search ball, except those inside [s0, s1] (pass
 *  s0 > s1 for none); skip cells whose lower bound exceeds visitor.bound(); hand the points of a
 *  remaining cell to visitor.point() in the cell's order (ascending input index), until it returns false
 *  (no later point of that cell can count). */
template <typename Visitor>
PCL_MULTIGPU_HD void
visitBox (const GridView& g, const float q[3], int level, const std::int32_t b0[3], const std::int32_t b1[3],
          const std::int32_t s0[3], const std::int32_t s1[3], Visitor& visitor)
{
  std::int32_t lo[3], hi[3];
  if (!clipBox (g, q, level, b0, b1, visitor.bound (), lo, hi)) return;
  std::int32_t c[3];
  for (c[2] = lo[2]; c[2] <= hi[2]; ++c[2])
    for (c[1] = lo[1]; c[1] <= hi[1]; ++c[1])
      for (c[0] = lo[0]; c[0] <= hi[0]; ++c[0]) {
        if (c[0] >= s0[0] && c[0] <= s1[0] && c[1] >= s0[1] && c[1] <= s1[1] && c[2] >= s0[2] && c[2] <= s1[2]) {
          c[0] = s1[0]; // jump over the skipped run on this row
          continue;
        }
        if (g.cellLowerBound2 (q, c, level) > visitor.bound ()) continue;
        std::uint32_t b, e;
        g.cellRange (c[0], c[1], c[2], level, b, e);
        for (std::uint32_t j = b; j < e; ++j)
          if (!visitor.point (g.points[j])) break;
      }
}

/** \brief Per axis, the side of cell c the query is nearer to (-1: below the cell's middle, +1 above). */
PCL_MULTIGPU_HD void
nearSides (const GridView& g, const float q[3], const std::int32_t c[3], std::int32_t s[3])
{
  for (int a = 0; a < 3; ++a) {
    const float mid = g.p.lo[a] + (static_cast<float> (c[a]) + 0.5f) * g.p.h;
    s[a] = q[a] < mid ? -1 : 1;
  }
}

/** \brief The j-th (0..25) of the 26 cells around cell c at level 0 in a fixed order of expected
 *  distance, mirrored per axis by the near sides s (nearSides()): the three near faces, the near edges,
 *  the near corner, the far faces, ... the far corner (lower bounds with the query a quarter of a cell
 *  from its near faces: 1, 2, 3, 9, 10, 11, 18, 19, 27 sixteenths of h^2). False when it lies outside
 *  the grid. */
PCL_MULTIGPU_HD bool
shell1FixedCell (const GridView& g, const std::int32_t c[3], const std::int32_t s[3], int j, std::int32_t cc[3])
{
  // 2 bits per axis (0: the same slab, 1: the near side, 2: the far side), 6 bits an entry, ten a word.
  constexpr std::uint64_t w0 = 0x88815151501110ull, w1 = 0xa16665192261624ull, w2 = 0xa9a9a92a2ull;
  const std::uint64_t w = j < 10 ? w0 : (j < 20 ? w1 : w2);
  const unsigned e = static_cast<unsigned> (w >> (6 * (j % 10))) & 63u;
  bool inside = true;
  for (int a = 0; a < 3; ++a) {
    const unsigned u = (e >> (2 * a)) & 3u;
    cc[a] = c[a] + (u == 0u ? 0 : (u == 1u ? s[a] : -s[a]));
    inside = inside && cc[a] >= 0 && cc[a] < g.p.dims[a];
  }
  return inside;
}

/** \brief Visit the 26 cells around cell c at level 0 in shell1FixedCell()'s order, each skipped when
 *  its lower bound exceeds visitor.bound(). No sort and no array: this runs for every query, and a sorted
 *  list of 26 keys lived in local memory on the GPU. */
template <typename Visitor>
PCL_MULTIGPU_HD void
visitShell1Fixed (const GridView& g, const float q[3], const std::int32_t c[3], Visitor& visitor)
{
  std::int32_t s[3];
  nearSides (g, q, c, s);
  for (int j = 0; j < 26; ++j) {
    std::int32_t cc[3];
    if (!shell1FixedCell (g, c, s, j, cc) || g.cellLowerBound2 (q, cc, 0) > visitor.bound ()) continue;
    std::uint32_t b, e;
    g.cellRange (static_cast<std::uint32_t> (cc[0]), static_cast<std::uint32_t> (cc[1]), static_cast<std::uint32_t> (cc[2]), 0, b, e);
    for (std::uint32_t i = b; i < e; ++i)
      if (!visitor.point (g.points[i])) break;
  }
}

/** \brief Visit the 26 cells around cell c at level 0, nearest first (by lower bound), stopping at the
 *  first one beyond visitor.bound(): a tight bound early means fewer candidates enter the list (for k
 *  beyond a few, this pays for the sort; measured in bench/NOTES-knn.md). */
template <typename Visitor>
PCL_MULTIGPU_HD void
visitShell1Sorted (const GridView& g, const float q[3], const std::int32_t c[3], Visitor& visitor)
{
  // Key: lower bound's float bits with the low 5 bits cleared (still a lower bound), cell offset below.
  std::uint32_t keys[26];
  int n = 0;
  const float bound = visitor.bound ();
  for (int o = 0; o < 27; ++o) {
    if (o == 13) continue; // the centre
    const std::int32_t cc[3] = {c[0] + o % 3 - 1, c[1] + (o / 3) % 3 - 1, c[2] + o / 9 - 1};
    if (cc[0] < 0 || cc[1] < 0 || cc[2] < 0 || cc[0] >= g.p.dims[0] || cc[1] >= g.p.dims[1] || cc[2] >= g.p.dims[2]) continue;
    const float lb = g.cellLowerBound2 (q, cc, 0);
    if (lb > bound) continue;
    std::uint32_t key = (floatBits (lb) & ~31u) | static_cast<std::uint32_t> (o);
    int j = n++;
    while (j > 0 && keys[j - 1] > key) {
      keys[j] = keys[j - 1];
      --j;
    }
    keys[j] = key;
  }
  for (int j = 0; j < n; ++j) {
    if (bitsFloat (keys[j] & ~31u) > visitor.bound ()) break;
    const int o = static_cast<int> (keys[j] & 31u);
    std::uint32_t b, e;
    g.cellRange (static_cast<std::uint32_t> (c[0] + o % 3 - 1), static_cast<std::uint32_t> (c[1] + (o / 3) % 3 - 1),
                 static_cast<std::uint32_t> (c[2] + o / 9 - 1), 0, b, e);
    for (std::uint32_t i = b; i < e; ++i)
      if (!visitor.point (g.points[i])) break;
  }
}

struct KnnVisitor
{
  float q[3];
  float cap2;
  KnnList* list;
  std::uint32_t* seen; ///< optional: counts the candidates looked at (null: none; the count folds away)
  PCL_MULTIGPU_HD float bound () const { return list->bound (cap2); }
  /** \brief Offer p; false when no later point of its cell can enter (see coincidentFull()). */
  PCL_MULTIGPU_HD bool
  point (const GridPoint& p)
  {
    if (seen) ++*seen;
    const float d = squaredDistance (q[0], q[1], q[2], p.x, p.y, p.z);
    if (d < cap2) list->offer (d, p.index);
    return !coincidentFull (list->worst, p.index);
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

/** \brief The coarser levels of a kNN search, once the level-0 block [s0, s1] (fine cells) is searched:
 *  at level L the 3x3x3 block of level-L cells around the query's cell c, visited at the granularity of
 *  level L - 1 (so that the skip of the block already searched and the ball clipping are exact), until
 *  every point outside the searched block is provably farther than search.bound() or no grid is left.
 *  `search` gives bound() and box(level, b0, b1, s0, s1) (visit the cells of [b0, b1] at `level` minus
 *  [s0, s1]): the thread's functor and the warp's (knn_warp.cuh) share this loop, and so its stopping
 *  test. Returns the number of levels used. */
template <typename Search>
PCL_MULTIGPU_HD int
coarseLevels (const GridView& g, const float q[3], const std::int32_t c[3], std::int32_t s0[3], std::int32_t s1[3], Search& search)
{
  for (int level = 1;; ++level) {
    std::int32_t n0[3], n1[3], f0[3], f1[3], b0[3], b1[3];
    for (int a = 0; a < 3; ++a) {
      const std::int32_t cl = c[a] >> level; // floor, also for -1
      n0[a] = cl - 1;
      n1[a] = cl + 1;
      f0[a] = 2 * n0[a]; // the same block in cells of the level below, where s0/s1 live
      f1[a] = 2 * n1[a] + 1;
    }
    search.box (level - 1, f0, f1, s0, s1);
    fineBox (n0, n1, level, b0, b1);
    bool exhausted = false;
    const float out2 = g.outsideLowerBound2 (q, b0, b1, exhausted);
    if (exhausted || out2 > search.bound () || level > g.p.max_level + 1) return level + 1;
    for (int a = 0; a < 3; ++a) {
      s0[a] = n0[a];
      s1[a] = n1[a];
    }
  }
}

/** \brief coarseLevels()'s search for the thread functor: visitBox with the kNN visitor. */
struct FunctorBoxes
{
  const GridView& g;
  const float* q;
  KnnVisitor& v;
  PCL_MULTIGPU_HD float bound () const { return v.bound (); }
  PCL_MULTIGPU_HD void
  box (int level, const std::int32_t b0[3], const std::int32_t b1[3], const std::int32_t s0[3], const std::int32_t s1[3])
  {
    visitBox (g, q, level, b0, b1, s0, s1, v);
  }
};

} // namespace detail

/** \brief Exact k nearest neighbours of q among the grid's points with squared distance < cap2 (INFINITY
 *  for plain kNN); the list receives them sorted by (d2, index). Returns the number of levels used.
 *  `candidates`, when given, receives how many grid points the search looked at (bench/knn reports it). */
PCL_MULTIGPU_HD int
knnSearch (const GridView& g, float qx, float qy, float qz, float cap2, KnnList& list, std::uint32_t* candidates = nullptr)
{
  list.clear ();
  if (candidates) *candidates = 0;
  if (g.p.n_valid == 0 || list.k <= 0 || !finite3 (qx, qy, qz)) return 0;
  detail::KnnVisitor v{{qx, qy, qz}, cap2, &list, candidates};
  const float* q = v.q;
  std::int32_t c[3] = {g.cellCoord (qx, 0), g.cellCoord (qy, 1), g.cellCoord (qz, 2)};
  const std::int32_t none0[3] = {1, 1, 1}, none1[3] = {0, 0, 0};
  bool exhausted = false;

  // Level 0, offset 0: the query's own cell.
  detail::visitBox (g, q, 0, c, c, none0, none1, v);
  float out2 = g.outsideLowerBound2 (q, c, c, exhausted);
  if (exhausted || out2 > v.bound ()) return 1;

  // Level 0, offset 1.
  std::int32_t s0[3], s1[3];
  for (int a = 0; a < 3; ++a) {
    s0[a] = c[a] - 1;
    s1[a] = c[a] + 1;
  }
  if (list.k <= kShellSortMinK) detail::visitShell1Fixed (g, q, c, v);
  else detail::visitShell1Sorted (g, q, c, v);
  out2 = g.outsideLowerBound2 (q, s0, s1, exhausted);
  if (exhausted || out2 > v.bound ()) return 1;

  // Coarser levels, offset 1 each, minus the block of the level below.
  detail::FunctorBoxes boxes{g, q, v};
  return detail::coarseLevels (g, q, c, s0, s1, boxes);
}

namespace detail {

/** \brief Granularity of a radius search: the finest level whose cells are at least half the radius
 *  wide, so that the ball spans at most five cells per axis. */
PCL_MULTIGPU_HD int
radiusLevel (const GridView& g, float radius)
{
  int level = 0;
  while (level < g.p.max_level && 2.f * g.p.h * static_cast<float> (1u << level) < radius) ++level;
  return level;
}

struct CountVisitor
{
  float q[3];
  float r2;
  std::uint32_t count;
  PCL_MULTIGPU_HD float bound () const { return r2; }
  PCL_MULTIGPU_HD bool
  point (const GridPoint& p)
  {
    count += squaredDistance (q[0], q[1], q[2], p.x, p.y, p.z) < r2 ? 1u : 0u;
    return true;
  }
};

struct FillVisitor
{
  float q[3];
  float r2;
  std::int32_t* idx;
  float* d2;
  std::uint32_t count;
  PCL_MULTIGPU_HD float bound () const { return r2; }
  PCL_MULTIGPU_HD bool
  point (const GridPoint& p)
  {
    const float d = squaredDistance (q[0], q[1], q[2], p.x, p.y, p.z);
    if (d < r2) {
      idx[count] = p.index;
      d2[count] = d;
      ++count;
    }
    return true;
  }
};

template <typename Visitor>
PCL_MULTIGPU_HD void
radiusVisit (const GridView& g, float radius, Visitor& v)
{
  if (g.p.n_valid == 0 || !(radius > 0.f) || !finite3 (v.q[0], v.q[1], v.q[2])) return;
  const int level = radiusLevel (g, radius);
  const std::int32_t none0[3] = {1, 1, 1}, none1[3] = {0, 0, 0};
  const std::int32_t all0[3] = {0, 0, 0};
  const std::int32_t all1[3] = {g.p.dims[0], g.p.dims[1], g.p.dims[2]};
  // The whole grid, clipped by visitBox to the cells the ball reaches.
  visitBox (g, v.q, level, all0, all1, none0, none1, v);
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
