/** \file boundary_cut.h
 *  \brief The last part of protrusion segmentation's step (v) (the paper's Section 6.2): each protrusion's
 *  boundary with the core moved by a minimum graph cut on the elliptic Gabriel graph, with capacities from
 *  the Gaussian curvature estimated by jet fitting, so that it snaps to the concave (saddle) ring where a
 *  limb meets the body. Host-side; the max-flow is Boost.Graph's boykov_kolmogorov_max_flow. */
#pragma once

#include <cstdint>
#include <vector>

#include "pcl_multigpu/geodesic/geodesic_distance.h"

namespace pcl {
namespace multigpu {

/** \brief Gaussian curvature of every point by a degree-2 jet fit (z = a x^2 + b x y + c y^2 + d x + e y + f
 *  by least squares in the frame of the neighbourhood's principal axes, K = (4ac - b^2) / (1 + d^2 + e^2)^2
 *  at the point): the neighbourhood is the point's graph rings, the nearest `size` of them by hops (at
 *  least 6 points, else K = 0). xyz: the graph's points (packed). NaN for points without edges. `order`:
 *  breadthFirstOrder (g) when the caller has it (the points are visited in it; the values do not depend on
 *  it), else computed here. */
std::vector<double> jetGaussianCurvature (const GeodesicGraph& g, const float* xyz, int size = 30,
                                         const std::vector<std::int32_t>* order = nullptr);

/** \brief Move the boundary between each protrusion (label p > 0) and the core (label 0) by a minimum cut:
 *  the points within `width` (geodesic) of the current boundary, on either side, are free; the protrusion's
 *  points beyond it are tied to the source, the core's to the sink; an edge (u, v) of the graph costs
 *  1 / (1 + max(0, -(K_u + K_v) / 2 / K_0))^2, K_0 the median |K| over the cloud, so that cuts through
 *  saddles (K < 0, the ring where a limb meets the body) are cheap. The free points on the source side
 *  become the protrusion's, the others the core's; other protrusions' points are never touched. width <=
 *  0: five mean edge lengths. `curvature` from jetGaussianCurvature(). */
void refineProtrusionBoundaries (const GeodesicGraph& g, const std::vector<double>& curvature, std::vector<std::int32_t>& labels,
                                 double width = 0.0);

} // namespace multigpu
} // namespace pcl
