/** \file grid.h
 *  \brief The uniform grid over the reference points: its parameters, the rule that picks the cell size,
 *  and GridView, the plain view of one device's grid that the search functors read. */
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>

#include "pcl_multigpu/grid/morton.h"
#include "pcl_multigpu/runtime/hd.h"

namespace pcl {
namespace multigpu {

/** \brief Bits of a non-negative float as an unsigned integer: the same order as the floats. */
PCL_MULTIGPU_HD std::uint32_t
floatBits (float f)
{
#if defined(__CUDA_ARCH__)
  return __float_as_uint (f);
#else
  std::uint32_t u;
  std::memcpy (&u, &f, sizeof u);
  return u;
#endif
}

/** \brief The float whose bits floatBits() gave. */
PCL_MULTIGPU_HD float
bitsFloat (std::uint32_t u)
{
#if defined(__CUDA_ARCH__)
  return __uint_as_float (u);
#else
  float f;
  std::memcpy (&f, &u, sizeof f);
  return f;
#endif
}

/** \brief A float's bits in an order that sorts as the floats do, negatives included. */
PCL_MULTIGPU_HD std::uint32_t
orderedBits (float f)
{
  const std::uint32_t b = floatBits (f);
  return (b & 0x80000000u) ? ~b : (b | 0x80000000u);
}

/** \brief The float whose orderedBits() gave. */
PCL_MULTIGPU_HD float
orderedBitsFloat (std::uint32_t o)
{
  return bitsFloat ((o & 0x80000000u) ? (o & 0x7fffffffu) : ~o);
}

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

/** \brief A reference point in the grid's sorted order: coordinates and its index in the input cloud.
 *  16 bytes, so the device reads it with one 16-byte load. */
struct alignas (16) GridPoint
{
  float x, y, z;
  std::int32_t index;
};

/** \brief Geometry of the grid, the same on every device (computed once on the host). */
struct GridParams
{
  float lo[3] = {0.f, 0.f, 0.f};   ///< corner of fine cell (0,0,0)
  float bmin[3] = {0.f, 0.f, 0.f}; ///< tight bounding box of the valid reference points
  float bmax[3] = {0.f, 0.f, 0.f};
  float h = 1.f;                   ///< edge of a fine (level-0) cell; cells are cubes
  std::int32_t dims[3] = {1, 1, 1}; ///< fine cells per axis (each <= 2^21)
  std::int32_t max_level = 0;       ///< first level at which one cell holds the whole grid
  float margin = 0.f;              ///< absolute slack on every lower bound, covering float rounding
  std::size_t n_valid = 0;          ///< finite reference points in the grid
};

/** \brief Bits per axis of the grid's Morton keys: enough for its largest cell count. */
inline int
mortonBitsPerAxis (const GridParams& p)
{
  int bits = 0;
  const std::int32_t most = p.dims[0] > p.dims[1] ? (p.dims[0] > p.dims[2] ? p.dims[0] : p.dims[2]) : (p.dims[1] > p.dims[2] ? p.dims[1] : p.dims[2]);
  while ((std::int32_t (1) << bits) < most) ++bits;
  return bits;
}

/** \brief Pick the grid for n_valid points in the box [bmin, bmax]: cubic cells whose edge gives about
 *  `points_per_cell` points per cell if the points filled the box (set cell_size > 0 to force an edge).
 *  Per-axis counts, so a flat or elongated box keeps cubic cells. See knn_index.h for the rule. */
GridParams makeGridParams (const float bmin[3], const float bmax[3], std::size_t n_valid, double points_per_cell,
                           double cell_size);

/** \brief Same grid, cell edge multiplied by factor (used when the points fill the box thinly). */
GridParams rescaleGrid (const GridParams& p, double factor);

/** \brief Factor for the cell edge when the occupied cells hold far more or far fewer than `target`
 *  points on average (more than 3x off): the points then lie on a surface rather than fill the box, so
 *  occupancy goes with the square of the edge. 1 when the grid is fine as it is. The same on every
 *  backend, from exact counts, so every replica makes the same choice. */
double refineFactor (const GridParams& p, std::size_t occupied_cells, double target);

/** \brief Default points per cell for a given k (see knn_index.h): the CPU backend's (measured), and with
 *  gpu set the CUDA warp kernel's (from the same argument with a higher ceiling; bench/NOTES-knn.md). */
double defaultPointsPerCell (int k, bool gpu = false);

/** \brief Read-only view of one device's grid, passed by value to kernels and CPU loops. */
struct GridView
{
  GridParams p;
  float inv_h = 1.f;
  const GridPoint* points = nullptr;     ///< n_valid points sorted by Morton key of their fine cell
  const std::uint64_t* cell_keys = nullptr; ///< sorted keys of the occupied fine cells
  const std::uint32_t* cell_start = nullptr; ///< n_cells + 1 offsets into points
  std::uint32_t n_cells = 0;
  const std::uint32_t* dense_start = nullptr; ///< optional: first point with key >= m, for m in [0, dense_size]
  std::uint64_t dense_size = 0;

  /** \brief The view of a built grid's arrays (either backend's): dense, dense_entries: its dense table
   *  (dense_entries 0: none). */
  static GridView
  of (const GridParams& params, const GridPoint* points, const std::uint64_t* keys, const std::uint32_t* start, std::size_t n_cells,
      const std::uint32_t* dense, std::size_t dense_entries)
  {
    GridView g;
    g.p = params;
    g.inv_h = 1.f / params.h;
    g.points = points;
    g.cell_keys = keys;
    g.cell_start = start;
    g.n_cells = static_cast<std::uint32_t> (n_cells);
    g.dense_start = dense_entries ? dense : nullptr;
    g.dense_size = dense_entries ? dense_entries - 1 : 0;
    return g;
  }

  /** \brief Fine-cell coordinate of a (finite) coordinate on an axis, clamped to [-1, dims]: queries
   *  outside the box start in the layer of cells just outside it. */
  PCL_MULTIGPU_HD std::int32_t
  cellCoord (float v, int axis) const
  {
    const float t = (v - p.lo[axis]) * inv_h;
    if (!(t >= 0.f)) return -1; // also NaN
    if (t >= static_cast<float> (p.dims[axis])) return p.dims[axis];
    return static_cast<std::int32_t> (t);
  }

  /** \brief Cell coordinate of a reference point (always inside the grid). */
  PCL_MULTIGPU_HD std::uint32_t
  pointCell (float v, int axis) const
  {
    const std::int32_t c = cellCoord (v, axis);
    return static_cast<std::uint32_t> (c < 0 ? 0 : (c >= p.dims[axis] ? p.dims[axis] - 1 : c));
  }

  /** \brief Morton key of the fine cell holding a reference point. */
  PCL_MULTIGPU_HD std::uint64_t
  pointKey (float x, float y, float z) const
  {
    return mortonEncode (pointCell (x, 0), pointCell (y, 1), pointCell (z, 2));
  }

  /** \brief First point whose cell key is >= key. */
  PCL_MULTIGPU_HD std::uint32_t
  firstPointAtOrAfter (std::uint64_t key) const
  {
    if (dense_start) return dense_start[key < dense_size ? key : dense_size];
    std::uint32_t a = 0, b = n_cells; // lower_bound over the occupied cells
    while (a < b) {
      const std::uint32_t m = (a + b) >> 1;
      if (cell_keys[m] < key) a = m + 1;
      else b = m;
    }
    return cell_start[a];
  }

  /** \brief Range of points [begin, end) of the cell (x, y, z) at `level` (coordinates inside the grid). */
  PCL_MULTIGPU_HD void
  cellRange (std::uint32_t x, std::uint32_t y, std::uint32_t z, int level, std::uint32_t& begin, std::uint32_t& end) const
  {
    const std::uint64_t k0 = mortonEncode (x, y, z) << (3 * level);
    begin = firstPointAtOrAfter (k0);
    end = firstPointAtOrAfter (k0 + (std::uint64_t (1) << (3 * level)));
  }

  /** \brief Gap between coordinate v and the interval [a, b] (0 inside). */
  PCL_MULTIGPU_HD static float
  gap (float v, float a, float b)
  {
    return v < a ? a - v : (v > b ? v - b : 0.f);
  }

  /** \brief Lower bound on the squared distance from q to any point of cell c at `level` (c inside the grid). */
  PCL_MULTIGPU_HD float
  cellLowerBound2 (const float q[3], const std::int32_t c[3], int level) const
  {
    // The cell's box (clipped to the points' box) grown by the margin on every side: the distance to it is
    // at most max(0, d - margin) (a cube holds the ball), so it is a lower bound under rounding too, and
    // costs no square root (this runs for every cell a query looks at).
    float s = 0.f;
    const float hl = p.h * static_cast<float> (std::uint32_t (1) << level);
    for (int a = 0; a < 3; ++a) {
      const float cell_lo = p.lo[a] + static_cast<float> (c[a]) * hl;
      const float cell_hi = p.lo[a] + static_cast<float> (c[a] + 1) * hl;
      const float lo_a = (cell_lo > p.bmin[a] ? cell_lo : p.bmin[a]) - p.margin;
      const float hi_a = (cell_hi < p.bmax[a] ? cell_hi : p.bmax[a]) + p.margin;
      const float g = gap (q[a], lo_a, hi_a);
      s += g * g;
    }
    return s;
  }

  /** \brief Shrink a squared distance by the margin (a lower bound stays a lower bound under rounding). */
  PCL_MULTIGPU_HD float
  shrink2 (float d2) const
  {
    const float d = sqrtf (d2) - p.margin;
    return d > 0.f ? d * d : 0.f;
  }

  /** \brief Lower bound on the squared distance from q to every grid point outside the fine-cell box
   *  [c0, c1] (inclusive); sets exhausted when no cell of the grid lies outside it. */
  PCL_MULTIGPU_HD float
  outsideLowerBound2 (const float q[3], const std::int32_t c0[3], const std::int32_t c1[3], bool& exhausted) const
  {
    float g[3];
    for (int a = 0; a < 3; ++a) g[a] = gap (q[a], p.bmin[a], p.bmax[a]);
    float best = INFINITY;
    exhausted = true;
    for (int a = 0; a < 3; ++a) {
      const float others = g[(a + 1) % 3] * g[(a + 1) % 3] + g[(a + 2) % 3] * g[(a + 2) % 3];
      if (c0[a] > 0) { // slab of cells below the box on axis a
        exhausted = false;
        const float hi = p.lo[a] + static_cast<float> (c0[a]) * p.h;
        const float ga = gap (q[a], p.bmin[a], hi < p.bmax[a] ? hi : p.bmax[a]);
        const float d = ga * ga + others;
        best = d < best ? d : best;
      }
      if (c1[a] < p.dims[a] - 1) { // slab above
        exhausted = false;
        const float lo = p.lo[a] + static_cast<float> (c1[a] + 1) * p.h;
        const float ga = gap (q[a], lo > p.bmin[a] ? lo : p.bmin[a], p.bmax[a]);
        const float d = ga * ga + others;
        best = d < best ? d : best;
      }
    }
    return exhausted ? INFINITY : shrink2 (best);
  }
};

} // namespace multigpu
} // namespace pcl
