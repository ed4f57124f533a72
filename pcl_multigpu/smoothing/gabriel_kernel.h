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
 *  s = lambda on the first pass of an iteration and mu on the second. A point without neighbours stays.
 *  The weight is computed as 2^(-log2(e) d^2 / sigma^2) (exp2Weight). */
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>

#include "pcl_multigpu/grid/grid.h" // floatBits, bitsFloat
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
 *  A narrow row is stored in entry order (kRowNarrow: the CPU, and the CUDA pass's fallback) or, for the
 *  CUDA pass that reads a row 16 bytes a load by a thread a point (kRowStrided), in pieces of 8 entries
 *  (16 bytes) laid out by warps: the rows of 32 consecutive points (t / 32 within the device's range)
 *  take as many pieces as the longest of them needs, piece b of the row of lane l = t % 32 at piece
 *  32 b + l of the group, so that a warp's load of its rows' piece b reads 512 consecutive bytes; start
 *  then counts pieces (stridedSlot). */
struct alignas (8) RowHeader
{
  std::uint32_t start; ///< first entry in the 16-bit or the 32-bit list (kRowStrided: first piece of 8 entries)
  std::uint16_t count;
  std::uint16_t kind;  ///< kRowNarrow, kRowWide (entries in the 32-bit list) or kRowStrided
};

constexpr std::uint16_t kRowNarrow = 0, kRowWide = 1, kRowStrided = 3;

/** \brief How the CUDA backend lays out the narrow rows: Automatic, strided by warps (kRowStrided) where
 *  the 32-bit starts can count its pieces, else in entry order; Packed, in entry order always (the
 *  fallback's path, for its tests). Every layout gives the same bits. The CPU reads rows in entry order. */
enum class SmoothRowLayout
{
  Automatic,
  Packed
};

/** \brief Where entry c of a kRowStrided row starting at piece `start` is in the 16-bit list. */
PCL_MULTIGPU_HD std::size_t
stridedSlot (std::uint32_t start, int c)
{
  return (static_cast<std::size_t> (start) + 32 * static_cast<std::size_t> (c >> 3)) * 8 + static_cast<std::size_t> (c & 7);
}

/** \brief Largest |delta| a 16-bit entry holds. */
constexpr std::int64_t kMaxDelta16 = 32767;

/** \brief Where entry c of narrow row h (kRowNarrow or kRowStrided) is in the 16-bit list. */
PCL_MULTIGPU_HD std::size_t
narrowSlot (const RowHeader& h, int c)
{
  if (h.kind == kRowStrided) return stridedSlot (h.start, c);
  return h.start + static_cast<std::size_t> (c);
}

/** \brief Neighbour c of point i (sorted positions). */
PCL_MULTIGPU_HD std::size_t
rowNeighbour (const RowHeader& h, std::size_t i, const std::int16_t* n16, const std::int32_t* n32, int c)
{
  if (h.kind == kRowWide) return static_cast<std::size_t> (n32[h.start + c]);
  return static_cast<std::size_t> (static_cast<std::int64_t> (i) + n16[narrowSlot (h, c)]);
}

// The pass's arithmetic, one definition for every backend: the CPU loops and the CUDA kernels call these
// functions, each operation rounded as IEEE single precision says (a fused multiply-add rounded once, no
// other contraction: the CUDA build's --fmad=false, the host's plain x86-64 code), so that the CPU and
// every GPU kernel give the same bits.

/** \brief a * b + c rounded once. */
PCL_MULTIGPU_HD float
fmaRn (float a, float b, float c)
{
#if defined(__CUDA_ARCH__)
  return __fmaf_rn (a, b, c);
#else
  return std::fma (a, b, c);
#endif
}

/** \brief 2^e as a float, e in [-126, 127]. */
PCL_MULTIGPU_HD float
pow2 (int e)
{
  return bitsFloat (static_cast<std::uint32_t> (e + 127) << 23);
}

/** \brief 2^x for x <= 0 (the weights' range), the same bits on every backend: x = n + f with n the
 *  nearest integer (x + 1.5 * 2^23 rounds it into the low mantissa bits: no conversion instruction) and
 *  |f| <= 1/2 (exact), 2^f by Cephes' degree-6 polynomial in Horner form with fused multiply-adds
 *  (relative error under 2.5e-7), times 2^n exactly. Below -126 it is 0: a weight under 2^-126 (a
 *  neighbour more than ~9.3 sigma away) is none, never subnormal; x in [-126, 0] never makes one. */
PCL_MULTIGPU_HD float
exp2Weight (float x)
{
  if (!(x >= -126.f)) return 0.f;
  if (x > 0.f) x = 0.f;
  const float shifter = 12582912.f; // 1.5 * 2^23
  const float t = x + shifter;
  const float n = t - shifter;
  const float f = x - n;
  float p = 1.535336188319500e-4f;
  p = fmaRn (p, f, 1.339887440266574e-3f);
  p = fmaRn (p, f, 9.618437357674640e-3f);
  p = fmaRn (p, f, 5.550332471162809e-2f);
  p = fmaRn (p, f, 2.402264791363012e-1f);
  p = fmaRn (p, f, 6.931472028550421e-1f);
  p = fmaRn (p, f, 1.f);
  const int e = static_cast<int> (static_cast<std::int32_t> (floatBits (t) - floatBits (shifter)));
  return p * pow2 (e);
}

#if defined(__CUDACC__)
/** \brief 2^x by the SFU alone (ex2.approx.ftz: a weight under 2^-126 is 0 rather than subnormal), the
 *  CUDA pass's SmoothArithmetic::Fast. Its bits are the hardware's, with no documented definition to
 *  match on the host. */
__device__ __forceinline__ float
exp2Sfu (float x)
{
  float r;
  asm ("ex2.approx.ftz.f32 %0, %1;" : "=f"(r) : "f"(x));
  return r;
}
#endif

/** \brief Which 2^x the CUDA pass computes the weights with: Fast, the SFU's ex2.approx (the default:
 *  the pass about 1.6x faster, measured on an H200, bench/RESULTS.md "smoothing"; within 2 ulp of 2^x, not
 *  reproducible on the host); Portable, exp2Weight, which the CPU backend always runs: the same bits on
 *  every backend. */
enum class SmoothArithmetic
{
  Fast,
  Portable
};

/** \brief The exponent's factor of a pass: w = 2^(d^2 * weightScale), -log2(e) / sigma^2 (inv_sigma2 = 0:
 *  uniform weights, 2^-0 = 1 exactly). */
PCL_MULTIGPU_HD float
weightScale (float inv_sigma2)
{
  return -1.4426950408889634f * inv_sigma2;
}

/** \brief Running sums of a pass: the weighted differences and the weights. */
struct PassSums
{
  float x = 0.f, y = 0.f, z = 0.f, w = 0.f;
};

/** \brief Neighbour q's share of p's update, added to s: w = 2^(|q - p|^2 * neg_k), 2^x by exp2Weight or,
 *  Fast on CUDA, by the SFU. */
template <bool Fast = false>
PCL_MULTIGPU_HD void
addShare (PassSums& s, const SmoothPoint& p, const SmoothPoint& q, float neg_k)
{
  const float dx = q.x - p.x, dy = q.y - p.y, dz = q.z - p.z;
  const float d2 = fmaRn (dz, dz, fmaRn (dy, dy, dx * dx));
#if defined(__CUDA_ARCH__)
  const float w = Fast ? exp2Sfu (d2 * neg_k) : exp2Weight (d2 * neg_k);
#else
  const float w = exp2Weight (d2 * neg_k);
#endif
  s.x = fmaRn (w, dx, s.x);
  s.y = fmaRn (w, dy, s.y);
  s.z = fmaRn (w, dz, s.z);
  s.w += w;
}

/** \brief The four partial sums of a row (entry c in partial c % 4) added as (0 + 2) + (1 + 3): the order
 *  of the CUDA kernels' shuffles, and of their four registers. */
PCL_MULTIGPU_HD PassSums
combine (const PassSums* s)
{
  PassSums t;
  t.x = (s[0].x + s[2].x) + (s[1].x + s[3].x);
  t.y = (s[0].y + s[2].y) + (s[1].y + s[3].y);
  t.z = (s[0].z + s[2].z) + (s[1].z + s[3].z);
  t.w = (s[0].w + s[2].w) + (s[1].w + s[3].w);
  return t;
}

/** \brief The update from the sums (the point unchanged where it has no weight). */
PCL_MULTIGPU_HD SmoothPoint
updated (const SmoothPoint& p, const PassSums& s, float scale)
{
  if (!(s.w > 0.f)) return p;
  const float f = scale / s.w;
  return SmoothPoint{p.x + f * s.x, p.y + f * s.y, p.z + f * s.z, 0.f};
}

/** \brief One Taubin update of point p from its `count` neighbours, neighbour(c) the c-th in the row's
 *  order: entry c into partial sum c % 4, the partials combined, the update. neg_k = weightScale(1 /
 *  sigma^2). */
template <typename Neighbour>
PCL_MULTIGPU_HD SmoothPoint
taubinUpdateOf (const SmoothPoint& p, int count, Neighbour neighbour, float scale, float neg_k)
{
  PassSums s[4];
  for (int c = 0; c < count; ++c) addShare (s[c & 3], p, neighbour (c), neg_k);
  return updated (p, combine (s), scale);
}

/** \brief One Taubin update of point i: P holds the positions the neighbour indices refer to; neg_k =
 *  weightScale(1 / sigma^2). The CUDA kernels compute it with these same functions and sums (SmoothArithmetic::
 *  Portable; Fast differs in 2^x alone); the ranks' PartitionedSmoother with taubinUpdateOf. */
PCL_MULTIGPU_HD SmoothPoint
taubinUpdate (const SmoothPoint* P, std::size_t i, const RowHeader& h, const std::int16_t* n16, const std::int32_t* n32,
              float scale, float neg_k)
{
  return taubinUpdateOf (P[i], h.count, [&] (int c) { return P[rowNeighbour (h, i, n16, n32, c)]; }, scale, neg_k);
}

} // namespace multigpu
} // namespace pcl
