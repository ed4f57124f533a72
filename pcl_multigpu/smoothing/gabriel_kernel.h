/** \file gabriel_kernel.h
 *  \brief The elliptic Gabriel test and the Taubin update, as functors shared by the CPU loops and the
 *  CUDA kernels (the same arithmetic on every backend and every split of devices).
 *
 *  Elliptic Gabriel neighbourhood (EGN), after Park, Lee, Lee & Varadhan (ref. [36] of the paper) and
 *  Agathos et al. [5]; the test below is the one of the authors' code (isEllipicGabrielNeighbor in
 *  agalex1974/MultiGPUEGTSmoothing, EGT_CUDA.cu), rewritten without a local frame:
 *
 *  Let c_1..c_m be the k nearest neighbours of p (p itself excluded), sorted by (distance, index). The
 *  candidate c_j stays in EGN(p) unless another candidate c_l lies strictly inside the ellipsoid E_j whose
 *  axis is the segment p c_j (centre o = (p + c_j)/2, semi-axis d = |c_j - p|/2 along it) and whose two
 *  other semi-axes are alpha * d. With a = c_j - p and u = c_l - o, c_l is inside when
 *
 *      |u x a|^2 + alpha^2 (u . a)^2  <  (alpha^2 / 4) |a|^4,
 *
 *  which is t^2/d^2 + r^2/(alpha d)^2 < 1 (t the axial, r the radial coordinate of u) multiplied by
 *  alpha^2 |a|^2 > 0: no square root, no division, no cancellation (|u x a| is the radial part directly).
 *  alpha is in (0, 1]: the ellipsoid then lies inside the ball of diameter p c_j, whose interior holds
 *  only points closer to p than c_j, so only c_1..c_(j-1) need testing (the authors' code also tests only
 *  those); alpha = 1 gives the Gabriel graph restricted to the kNN. Deviations from the authors' code, with
 *  reasons: a candidate coincident with p (a duplicate point) is left out of EGN(p), where the code keeps
 *  every candidate closer than 1e-6 (a unit-dependent threshold): a duplicate adds no displacement but
 *  would dilute the weights; and duplicates of p are never inside any E_j (they lie on its boundary), so p
 *  and its duplicates get the same neighbourhood and stay together.
 *
 *  Taubin update (the paper's Equation 1 with an explicit scale): p_i <- p_i + s * sum_j w_ij (p_j - p_i)
 *  / sum_j w_ij over EGN(p_i), w_ij = exp(-|p_j - p_i|^2 / sigma^2) (inv_sigma2 = 0: uniform weights),
 *  s = lambda on the first pass of an iteration and mu on the second. A point without neighbours stays. */
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>

#include "pcl_multigpu/runtime/hd.h"

namespace pcl {
namespace multigpu {

/** \brief A point as the smoothing stores it: 16 bytes, one aligned load (w unused, kept 0). */
struct alignas (16) SmoothPoint
{
  float x, y, z, w;
};

/** \brief Whether candidate j of a sorted candidate list (coordinates relative to p: cx/cy/cz[0..m)) is
 *  an elliptic Gabriel neighbour of p. alpha2 = alpha^2, alpha in (0, 1]. */
PCL_MULTIGPU_HD bool
ellipticGabriel (const float* cx, const float* cy, const float* cz, int j, float alpha2)
{
  const float ax = cx[j], ay = cy[j], az = cz[j];
  const float a2 = ax * ax + ay * ay + az * az;
  if (!(a2 > 0.f)) return false; // coincident with p
  const float limit = 0.25f * alpha2 * a2 * a2;
  const float ox = 0.5f * ax, oy = 0.5f * ay, oz = 0.5f * az;
  for (int l = 0; l < j; ++l) {
    // Points on the ellipsoid's surface are not inside; its two poles, p and c_j, are tested exactly
    // (duplicates of either), where the rounding of the general test could go either way.
    if ((cx[l] == 0.f && cy[l] == 0.f && cz[l] == 0.f) || (cx[l] == ax && cy[l] == ay && cz[l] == az)) continue;
    const float ux = cx[l] - ox, uy = cy[l] - oy, uz = cz[l] - oz;
    const float vx = uy * az - uz * ay, vy = uz * ax - ux * az, vz = ux * ay - uy * ax;
    const float t = ux * ax + uy * ay + uz * az;
    if (vx * vx + vy * vy + vz * vz + alpha2 * t * t < limit) return false;
  }
  return true;
}

/** \brief Where a point's neighbours are in the compressed neighbour lists. A pass is memory-bound and
 *  the neighbour indices are most of its bytes, so a row whose neighbours all lie within +-32767 sorted
 *  positions of the point (most rows: the points are in cell order) stores them as 16-bit deltas; the
 *  other rows store 32-bit positions. 8 bytes per point. A row's entries are in ascending position (not
 *  the kNN order): the c-th entries of neighbouring points are then near each other in memory, so a
 *  warp's gathers touch fewer cache lines, and the sums' order is fixed by the graph alone.
 *  A narrow row is stored in entry order (kRowNarrow) or, for the CUDA pass that reads a row by four
 *  lanes 8 bytes a load (kRowInterleaved), each 16 entries transposed as a 4 x 4 block: lane l's
 *  consecutive 8-byte pieces then hold entries l, l + 4, l + 8, ... (rowSlot), or, for the CUDA pass that
 *  reads a row 16 bytes a load by a thread a point (kRowStrided), in pieces of 8 entries (16 bytes) laid
 *  out by warps: the rows of 32 consecutive points (t / 32 within the device's range) take as many pieces
 *  as the longest of them needs, piece b of the row of lane l = t % 32 at piece 32 b + l of the group, so
 *  that a warp's load of its rows' piece b reads 512 consecutive bytes (the same rows padded one after
 *  another, kRowNarrow with 8-entry pieces, touch ~17 cache lines a load); start then counts pieces (stridedSlot). */
struct alignas (8) RowHeader
{
  std::uint32_t start; ///< first entry in the 16-bit or the 32-bit list (kRowStrided: first piece of 8 entries)
  std::uint16_t count;
  std::uint16_t kind;  ///< kRowNarrow, kRowWide (entries in the 32-bit list), kRowInterleaved or kRowStrided
};

constexpr std::uint16_t kRowNarrow = 0, kRowWide = 1, kRowInterleaved = 2, kRowStrided = 3;

/** \brief Where entry c of a kRowStrided row starting at piece `start` is in the 16-bit list. */
PCL_MULTIGPU_HD std::size_t
stridedSlot (std::uint32_t start, int c)
{
  return (static_cast<std::size_t> (start) + 32 * static_cast<std::size_t> (c >> 3)) * 8 + static_cast<std::size_t> (c & 7);
}

/** \brief Largest |delta| a 16-bit entry holds. */
constexpr std::int64_t kMaxDelta16 = 32767;

/** \brief Where entry c of an interleaved row is, from its start: within each block of 16 entries, entry
 *  4m + l at 4l + m (m, l < 4). A row of c entries takes interleavedRoom(c) slots (the last block holds
 *  min(c % 16, 4) pieces of 4: the slots of lanes without an entry there are not stored). */
PCL_MULTIGPU_HD int
rowSlot (int c)
{
  return (c & ~15) + 4 * (c & 3) + ((c >> 2) & 3);
}

PCL_MULTIGPU_HD int
interleavedRoom (int c)
{
  const int tail = c & 15;
  return (c & ~15) + 4 * (tail < 4 ? tail : 4);
}

/** \brief Where entry c of narrow row h (kRowNarrow, kRowInterleaved or kRowStrided) is in the 16-bit list. */
PCL_MULTIGPU_HD std::size_t
narrowSlot (const RowHeader& h, int c)
{
  if (h.kind == kRowStrided) return stridedSlot (h.start, c);
  return h.start + static_cast<std::size_t> (h.kind == kRowInterleaved ? rowSlot (c) : c);
}

/** \brief Neighbour c of point i (sorted positions). */
PCL_MULTIGPU_HD std::size_t
rowNeighbour (const RowHeader& h, std::size_t i, const std::int16_t* n16, const std::int32_t* n32, int c)
{
  if (h.kind == kRowWide) return static_cast<std::size_t> (n32[h.start + c]);
  return static_cast<std::size_t> (static_cast<std::int64_t> (i) + n16[narrowSlot (h, c)]);
}

/** \brief One Taubin update of point i: P holds the positions the neighbour indices refer to. */
PCL_MULTIGPU_HD SmoothPoint
taubinUpdate (const SmoothPoint* P, std::size_t i, const RowHeader& h, const std::int16_t* n16, const std::int32_t* n32,
              float scale, float inv_sigma2)
{
  const SmoothPoint p = P[i];
  float sx = 0.f, sy = 0.f, sz = 0.f, sw = 0.f;
  for (int c = 0; c < h.count; ++c) {
    const SmoothPoint q = P[rowNeighbour (h, i, n16, n32, c)];
    const float dx = q.x - p.x, dy = q.y - p.y, dz = q.z - p.z;
    const float w = inv_sigma2 > 0.f ? expf (-(dx * dx + dy * dy + dz * dz) * inv_sigma2) : 1.f;
    sx += w * dx;
    sy += w * dy;
    sz += w * dz;
    sw += w;
  }
  if (!(sw > 0.f)) return p;
  const float f = scale / sw;
  return SmoothPoint{p.x + f * sx, p.y + f * sy, p.z + f * sz, 0.f};
}

} // namespace multigpu
} // namespace pcl
