/** \file boruvka_kernel.h
 *  \brief The per-edge and per-node steps of consistent normal orientation by a minimum spanning forest
 *  (Hoppe et al. 1992; the paper's Section 4.3), written once for the host and the device.
 *
 *  Graph: the kNN graph (row u of `nbr` holds u's k neighbours), undirected; edge weight 1 - |n_u . n_v|,
 *  keys (weight bits << 32 | edge id) so that every edge has its own rank and the forest is unique.
 *  Borůvka rounds: every component takes its lightest outgoing edge (an atomic min per endpoint's
 *  component), hooks onto the component at its other end (of a mutual pair, the smaller id stays the
 *  root), and pointer jumping relabels the nodes. Orientation rides along as a parity: par[x] says whether
 *  x's normal must flip relative to its component's root, composed along the hooks
 *  (o(u) ^ o(v) = OrientGraph::disagree(u, v) across a tree edge: n_u . n_v < 0, or across a crease the
 *  reflected test), which is what a traversal of the tree from the
 *  root computes, without the traversal. At the end each component's sign is fixed at one anchor point
 *  (the largest z, its normal toward +z, as CGAL does; or the point nearest a viewpoint, its normal
 *  toward the viewpoint). */
#pragma once

#include <cmath>
#include <cstdint>

#include "pcl_multigpu/knn/knn_kernel.h"
#include "pcl_multigpu/runtime/hd.h"

namespace pcl {
namespace multigpu {

/** \brief Read-only view of the orientation graph. */
struct OrientGraph
{
  const std::int32_t* nbr = nullptr; ///< n x k neighbour rows (-1: none)
  const float* normals = nullptr;    ///< n rows of ns floats (nx ny nz first)
  const float* points = nullptr;     ///< n x 3
  std::int64_t n = 0;
  int k = 0;
  int ns = 3;          ///< floats a normal row (3, or 4 with the curvature)
  bool crease = false; ///< the crease-aware relation (OrientationOptions::crease_aware)

  PCL_MULTIGPU_HD bool
  valid (std::int64_t x) const
  {
    return finite3 (normals[ns * x], normals[ns * x + 1], normals[ns * x + 2]) && finite3 (points[3 * x], points[3 * x + 1], points[3 * x + 2]);
  }
  PCL_MULTIGPU_HD float
  dot (std::int64_t u, std::int64_t v) const
  {
    return normals[ns * u] * normals[ns * v] + normals[ns * u + 1] * normals[ns * v + 1] + normals[ns * u + 2] * normals[ns * v + 2];
  }
  /** \brief The relation of n_u and n_v across edge uv: its sign says whether they disagree (so one of
   *  them flips), 1 - |relation| is the edge's weight. Hoppe's n_u . n_v, unless `crease` is set: then
   *  where the normals are within 60 degrees (|n_u . n_v| >= 0.5) still n_u . n_v, and where they are
   *  not (a crease: the tree had to cross it) n_u . R n_v, R the reflection across the plane
   *  bisecting the segment uv, n_u . n_v - 2 (n_u . e)(n_v . e) / |e|^2 with e = p_v - p_u: across a sharp
   *  edge between two planes, and along any circular arc, consistent normals give a positive value where
   *  n_u . n_v gives about 0 at a right angle, and so no sign to pass on (the idea of König and Gumhold
   *  2009, "Consistent propagation of normal orientations in point clouds"). Not used for near-parallel
   *  normals: two noisy neighbours stacked along the normal would give a confident wrong sign there. Sign
   *  and weight both: a confident reflected relation is what makes the tree cross a crease there (with
   *  Hoppe's weights and the reflected sign building.ply stays at 43%). Off by default: on smooth noisy
   *  surfaces it costs a little (genus 2, 0.5% noise, k = 80 normals: under 99.9% outward in 2 to 3 of 30
   *  random draws, lowest 99.83%; Hoppe's: in none of 60). Symmetric in u and v, bit for bit. */
  static constexpr float kCrease = 0.5f; ///< |n_u . n_v| below this: a crease, the reflected test
  static constexpr float kStack = 0.6f;  ///< (n . e)^2 / |e|^2 above this for either normal: no reflection
  PCL_MULTIGPU_HD float
  relation (std::int64_t u, std::int64_t v) const
  {
    const float d = dot (u, v);
    if (!crease || !(fabsf (d) < kCrease)) return d;
    const float* a = normals + ns * u;
    const float* b = normals + ns * v;
    const float ex = points[3 * v] - points[3 * u], ey = points[3 * v + 1] - points[3 * u + 1], ez = points[3 * v + 2] - points[3 * u + 2];
    const float l2 = ex * ex + ey * ey + ez * ez;
    if (!(l2 > 0.f)) return d;
    const float ae = a[0] * ex + a[1] * ey + a[2] * ez, be = b[0] * ex + b[1] * ey + b[2] * ez;
    if (ae * ae > kStack * l2 || be * be > kStack * l2) return d; // e along a normal: stacked noise, no crease
    const float r = d - 2.f * (ae * be) / l2;
    return r > 1.f ? 1.f : (r < -1.f ? -1.f : r);
  }
  PCL_MULTIGPU_HD bool disagree (std::int64_t u, std::int64_t v) const { return relation (u, v) < 0.f; }
  /** \brief Endpoints of edge e, false when it is no edge (no neighbour, a self loop, an invalid end). */
  PCL_MULTIGPU_HD bool
  edge (std::int64_t e, std::int64_t& u, std::int64_t& v) const
  {
    u = e / k;
    v = nbr[e];
    return isEdge (u, v);
  }
  /** \brief Whether u -> v (v a row entry of u, -1: none) is an edge: a neighbour, not u, both valid. */
  PCL_MULTIGPU_HD bool isEdge (std::int64_t u, std::int64_t v) const { return v >= 0 && v != u && valid (u) && valid (v); }
  /** \brief The bits of an edge's weight 1 - |relation| (clamped at 0), which rank it. */
  PCL_MULTIGPU_HD static std::uint32_t
  weightBits (float relation)
  {
    const float w = 1.f - fabsf (relation);
    return floatBits (w > 0.f ? w : 0.f);
  }
  /** \brief Rank key of edge e (weight bits above, edge id below). */
  PCL_MULTIGPU_HD std::uint64_t
  key (std::int64_t e, std::int64_t u, std::int64_t v) const
  {
    return (static_cast<std::uint64_t> (weightBits (relation (u, v))) << 32) | static_cast<std::uint32_t> (e);
  }
};

constexpr std::uint64_t kNoEdge = ~std::uint64_t (0);

/** \brief Anchor key of node x: largest z (no viewpoint) or nearest to the viewpoint; ties to the smaller
 *  index. The component's anchor is the node with the largest key. */
PCL_MULTIGPU_HD std::uint64_t
anchorKey (const OrientGraph& g, std::int64_t x, const float* vp)
{
  float score;
  if (vp) {
    const float dx = g.points[3 * x] - vp[0], dy = g.points[3 * x + 1] - vp[1], dz = g.points[3 * x + 2] - vp[2];
    score = -(dx * dx + dy * dy + dz * dz);
  } else {
    score = g.points[3 * x + 2];
  }
  return (static_cast<std::uint64_t> (orderedBits (score)) << 32) | static_cast<std::uint32_t> (~static_cast<std::uint32_t> (x));
}

/** \brief Node of an anchor key. */
PCL_MULTIGPU_HD std::int64_t
anchorNode (std::uint64_t key)
{
  return static_cast<std::int64_t> (~static_cast<std::uint32_t> (key));
}

/** \brief Whether the anchor's normal, as it stands, points the wrong way (away from +z or the viewpoint). */
PCL_MULTIGPU_HD bool
anchorWrong (const OrientGraph& g, std::int64_t a, const float* vp)
{
  if (vp)
    return (vp[0] - g.points[3 * a]) * g.normals[g.ns * a] + (vp[1] - g.points[3 * a + 1]) * g.normals[g.ns * a + 1] +
               (vp[2] - g.points[3 * a + 2]) * g.normals[g.ns * a + 2] < 0.f;
  return g.normals[g.ns * a + 2] < 0.f;
}

} // namespace multigpu
} // namespace pcl
