/** \file icp_kernel.h
 *  \brief One ICP iteration's per-point work, as functors shared by the CPU loops and the CUDA kernels:
 *  the correspondence of a point (one-way, reciprocal, or the reverse half of bidirectional) and its
 *  contribution to the sums the rigid update is solved from, in double.
 *
 *  Coordinates are in the engine's recentred frame (both clouds minus one double-precision centre), so the
 *  sums keep their precision for scans far from the origin. Sums are accumulated per block of kIcpBlock
 *  consecutive points of a fixed order (the grid's cell order), in a fixed pattern inside a block, and the
 *  blocks are added on the host in block order: the same result for every split of devices. */
#pragma once

#include <cmath>
#include <cstdint>

#include "pcl_multigpu/knn/knn_kernel.h"

namespace pcl {
namespace multigpu {

/** \brief Points per reduction block; kIcpUnit consecutive blocks are summed in order into one unit, and
 *  device ranges are whole units. */
constexpr std::size_t kIcpBlock = 256;
constexpr std::size_t kIcpUnit = 64;
/** \brief Sums per block: point to point [count, sum d2, sum q (3), sum t (3), sum q t^T (9)]. */
constexpr int kIcpPointSums = 17;
/** \brief Sums per block: point to plane [count, sum d2, J J^T upper triangle (21), J r (6)]. */
constexpr int kIcpPlaneSums = 29;

/** \brief Correspondence modes. */
enum IcpMode : int
{
  kIcpOneWay = 0,     ///< every source point to its nearest target point (PCL's default)
  kIcpReciprocal = 1, ///< only pairs that are each other's nearest (PCL's reciprocal)
  kIcpBidirectional = 2 ///< the union of both directions (Scanalyze's)
};

/** \brief What a kernel needs for one iteration. T maps source to target (3x4 row-major, float); Ti is
 *  its inverse. */
struct IcpArgs
{
  GridView target, source;
  const std::uint32_t* target_where = nullptr; ///< input index -> sorted position in the target grid
  const std::uint32_t* source_where = nullptr;
  const float* target_normals = nullptr;       ///< 3 floats per target input index (point to plane)
  /** \brief Bidirectional on one device: the forward pass records each source point's match here (by
   *  source input index, -1: none) and the reverse pass reads it instead of searching again. Null: search. */
  std::int32_t* forward_match = nullptr;
  /** \brief Each source point's match of the previous iteration (by source input index, -1: none), read
   *  as the first bound of its search and overwritten with this iteration's (icpForward). Null: none. */
  std::int32_t* match = nullptr;
  /** \brief Bidirectional: each target point's reverse match of the previous iteration (by target input
   *  index, a source input index, -1: none), the first bound of its reverse search, overwritten. */
  std::int32_t* reverse_match = nullptr;
  float T[12], Ti[12];
  float cap2 = INFINITY;  ///< search cap (strictly above max_d2)
  float max_d2 = INFINITY; ///< pairs with d2 <= max_d2 count (PCL's test)
  int mode = kIcpOneWay;
  bool plane = false;
};

PCL_MULTIGPU_HD void
icpApply (const float* M, float x, float y, float z, float out[3])
{
  out[0] = M[0] * x + M[1] * y + M[2] * z + M[3];
  out[1] = M[4] * x + M[5] * y + M[6] * z + M[7];
  out[2] = M[8] * x + M[9] * y + M[10] * z + M[11];
}

/** \brief Nearest grid point to q with d2 < cap2: its input index (-1: none) and d2. */
PCL_MULTIGPU_HD std::int32_t
icpNearest (const GridView& g, const float q[3], float cap2, float& d2)
{
  std::uint64_t key;
  KnnList list{&key, 1, 0};
  knnSearch (g, q[0], q[1], q[2], cap2, list);
  if (list.count == 0) return -1;
  d2 = list.dist (0);
  return list.index (0);
}

/** \brief A correspondence: transformed source point q, target point t (and its normal), d2. */
struct IcpPair
{
  float q[3], t[3], n[3];
  float d2;
};

/** \brief Complete a pair with its target point (and, point to plane, its normal); false when that normal
 *  is not finite. */
PCL_MULTIGPU_HD bool
icpSetTarget (const IcpArgs& a, const GridPoint& tp, float d2, IcpPair& pair)
{
  pair.t[0] = tp.x;
  pair.t[1] = tp.y;
  pair.t[2] = tp.z;
  pair.d2 = d2;
  if (!a.plane) return true;
  const float* n = a.target_normals + 3 * static_cast<std::size_t> (tp.index);
  pair.n[0] = n[0];
  pair.n[1] = n[1];
  pair.n[2] = n[2];
  return finite3 (n[0], n[1], n[2]);
}

/** \brief A cap just above q's squared distance to grid point p: the nearest point to q is at most that
 *  far, so a search under it gives the same answer as under any larger cap (the factor and FLT_MIN cover
 *  any rounding of the same distance computed in the search). */
PCL_MULTIGPU_HD float
icpCapThrough (const float q[3], const GridPoint& p)
{
  return squaredDistance (q[0], q[1], q[2], p.x, p.y, p.z) * 1.0001f + 1.17549435e-38f;
}

/** \brief The search cap of a query q against grid g whose previous match was input index pm of g (-1:
 *  none): icpCapThrough that point when below `cap2`. The search starts with a tight bound: once the pose
 *  has settled, most queries look at their own cell and few of the cells around it. */
PCL_MULTIGPU_HD float
icpFirstBound (const GridView& g, const std::uint32_t* where, const float q[3], std::int32_t pm, float cap2)
{
  if (pm < 0) return cap2;
  const float c = icpCapThrough (q, g.points[where[pm]]);
  return c < cap2 ? c : cap2;
}

/** \brief The forward correspondence of the source point at sorted position j; false when it has none. */
PCL_MULTIGPU_HD bool
icpForward (const IcpArgs& a, std::size_t j, IcpPair& pair)
{
  const GridPoint s = a.source.points[j];
  icpApply (a.T, s.x, s.y, s.z, pair.q);
  float d2 = 0.f;
  const float cap2 = a.match ? icpFirstBound (a.target, a.target_where, pair.q, a.match[s.index], a.cap2) : a.cap2;
  const std::int32_t t = icpNearest (a.target, pair.q, cap2, d2);
  const bool found = t >= 0 && d2 <= a.max_d2;
  if (a.match) a.match[s.index] = t; // the nearest point even beyond max_d2: the next iteration's bound
  if (a.forward_match) a.forward_match[s.index] = found ? t : -1;
  if (!found) return false;
  const GridPoint tp = a.target.points[a.target_where[t]];
  if (a.mode == kIcpReciprocal) {
    // The target point's nearest source point must be this one (searched in the source's own frame; with
    // the first bounds on, under a cap through this source point: the nearest is at most that far).
    float u[3], e2 = 0.f;
    icpApply (a.Ti, tp.x, tp.y, tp.z, u);
    if (icpNearest (a.source, u, a.match ? icpCapThrough (u, s) : INFINITY, e2) != s.index) return false;
  }
  return icpSetTarget (a, tp, d2, pair);
}

/** \brief The reverse half of bidirectional: the target point at sorted position p to its nearest source
 *  point; false when it has none or when that pair is already the source point's forward pair. */
PCL_MULTIGPU_HD bool
icpReverse (const IcpArgs& a, std::size_t p, IcpPair& pair)
{
  const GridPoint tp = a.target.points[p];
  float u[3], e2 = 0.f;
  icpApply (a.Ti, tp.x, tp.y, tp.z, u);
  const float cap2 = a.reverse_match ? icpFirstBound (a.source, a.source_where, u, a.reverse_match[tp.index], a.cap2) : a.cap2;
  const std::int32_t s = icpNearest (a.source, u, cap2, e2);
  if (a.reverse_match) a.reverse_match[tp.index] = s;
  if (s < 0) return false;
  const GridPoint sp = a.source.points[a.source_where[s]];
  icpApply (a.T, sp.x, sp.y, sp.z, pair.q);
  const float d2 = squaredDistance (pair.q[0], pair.q[1], pair.q[2], tp.x, tp.y, tp.z);
  if (!(d2 <= a.max_d2)) return false;
  if (a.forward_match) {
    if (a.forward_match[s] == tp.index) return false; // counted forward
  } else {
    float f2 = 0.f;
    if (icpNearest (a.target, pair.q, a.cap2, f2) == tp.index && f2 <= a.max_d2) return false; // counted forward
  }
  return icpSetTarget (a, tp, d2, pair);
}

/** \brief The pair's terms (point to point: kIcpPointSums of them; point to plane: kIcpPlaneSums). */
PCL_MULTIGPU_HD void
icpTerms (const IcpPair& p, bool plane, double* v)
{
  v[0] = 1.0;
  v[1] = p.d2;
  const double q[3] = {p.q[0], p.q[1], p.q[2]}, t[3] = {p.t[0], p.t[1], p.t[2]};
  if (!plane) {
    for (int a = 0; a < 3; ++a) {
      v[2 + a] = q[a];
      v[5 + a] = t[a];
      for (int b = 0; b < 3; ++b) v[8 + 3 * a + b] = q[a] * t[b];
    }
    return;
  }
  // Linearised point to plane: r(x) = (q - t).n + w.(q x n) + tau.n, x = (w, tau).
  const double n[3] = {p.n[0], p.n[1], p.n[2]};
  const double J[6] = {q[1] * n[2] - q[2] * n[1], q[2] * n[0] - q[0] * n[2], q[0] * n[1] - q[1] * n[0], n[0], n[1], n[2]};
  const double r = (q[0] - t[0]) * n[0] + (q[1] - t[1]) * n[1] + (q[2] - t[2]) * n[2];
  int k = 2;
  for (int a = 0; a < 6; ++a)
    for (int b = a; b < 6; ++b) v[k++] = J[a] * J[b];
  for (int a = 0; a < 6; ++a) v[23 + a] = J[a] * r;
}

} // namespace multigpu
} // namespace pcl
