/** \file normal_search.h
 *  \brief One query's normal: its neighbourhood from the grid (kNN, hybrid or radius) and the functors of
 *  normal_kernel.h, fused so that the neighbours never leave the device. Host and device. */
#pragma once

#include <cmath>
#include <cstdint>

#include "pcl_multigpu/knn/knn_kernel.h"
#include "pcl_multigpu/normals/normal_kernel.h"

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief Accumulates every point strictly within the radius, shifted by the query. */
struct CovarianceVisitor
{
  float q[3];
  float r2;
  CovarianceSums* sums;
  PCL_MULTIGPU_HD float bound () const { return r2; }
  /** \brief Every point of a cell counts (true: go on). */
  PCL_MULTIGPU_HD bool
  point (const GridPoint& p)
  {
    if (squaredDistance (q[0], q[1], q[2], p.x, p.y, p.z) < r2)
      sums->add (static_cast<double> (p.x) - q[0], static_cast<double> (p.y) - q[1], static_cast<double> (p.z) - q[2]);
    return true;
  }
};

} // namespace detail

/** \brief Normal (nx, ny, nz, curvature) of query q: neighbourhood = the k nearest (k > 0; capped by the
 *  radius when it is finite) or every point within the radius (k == 0), exactly the points the kNN and
 *  radius searches return. `where` maps an input index to its position in the grid's points. */
PCL_MULTIGPU_HD void
normalOfQuery (const GridView& g, const std::uint32_t* where, float qx, float qy, float qz, int k, float radius,
               const float vp[3], KnnList& list, float out[4])
{
  CovarianceSums s;
  const float q[3] = {qx, qy, qz};
  if (finite3 (qx, qy, qz) && g.p.n_valid > 0) {
    if (k > 0) {
      const float cap2 = radius < INFINITY ? radius * radius : INFINITY;
      knnSearch (g, qx, qy, qz, cap2, list);
      for (int j = 0; j < list.count; ++j) {
        const GridPoint& p = g.points[where[list.index (j)]];
        s.add (static_cast<double> (p.x) - qx, static_cast<double> (p.y) - qy, static_cast<double> (p.z) - qz);
      }
    } else if (radius > 0.f) {
      detail::CovarianceVisitor v{{qx, qy, qz}, radius * radius, &s};
      detail::radiusVisit (g, radius, v);
    }
  }
  normalFromSums (s, q, vp, out);
}

} // namespace multigpu
} // namespace pcl
