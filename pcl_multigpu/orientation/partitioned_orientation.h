/** \file partitioned_orientation.h
 *  \brief Consistent orientation of normals over a PartitionedKnnIndex (issue 29): Borůvka across the
 *  ranks, the components merged across the cut edges.
 *
 *  The graph is orientNormals()' (normal_orientation.h): each point's k nearest others, by the
 *  partitioned index's exact rows (global indices), weights 1 - |relation| (OrientGraph), every edge ranked
 *  by (weight bits, global edge id = global row * (k + 1) + slot). Each rank holds its rows, and for the
 *  neighbours other ranks own their point, normal and, every round, their component and parity (a
 *  GhostExchange). A round: every node's lightest edge out of its component over the edges it is an end
 *  of here; the component's minimum at its home (the rank owning its root point); the hooks, of a mutual
 *  pair the smaller id left a root; pointer jumping across homes, composing the parities; every point
 *  relabelled. Each component's sign is fixed at its anchor, the largest anchor key over the ranks.
 *
 *  The forest is the unique minimum spanning forest of those ranks, and each flip is the parity along its
 *  tree path to the anchor: the flips, components, rounds and forest are orientNormals()' over all ranks'
 *  points, bit for bit, for any number of ranks and partitions (while the graph has fewer than 2^32
 *  edges, the single process's own limit; beyond it the ids are 64-bit and the result is still the same
 *  for every rank count). On one rank the forest is the backends' own (orientNormals'): on the pool's
 *  CUDA devices when the rows, weights and labels fit them, else on the host; across ranks it runs on the
 *  host (OpenMP), after each point has moved to the rank whose partition owns it (so that its neighbours
 *  are there too, whatever the shares). */
#pragma once

#include <cstddef>
#include <vector>

#include "pcl_multigpu/knn/partitioned_knn.h"
#include "pcl_multigpu/orientation/normal_orientation.h"

namespace pcl {
namespace multigpu {

/** \brief Collective: orient this rank's normals (index.localSize() rows of normal_stride floats, nx ny
 *  nz first, negated in place) of the points the index was built on (`xyz`, stride_bytes apart).
 *  OrientationResult's counts are over all ranks; with options.per_point its arrays are this rank's:
 *  flipped and component per local point (component: the root's global index), forest the edges whose
 *  component is rooted on this rank (the union over the ranks is the forest). Progress is told on every
 *  rank that has a callback. */
OrientationResult partitionedOrientNormals (PartitionedKnnIndex& index, const float* xyz, std::size_t stride_bytes, float* normals,
                                            std::size_t normal_stride, const OrientationOptions& options = OrientationOptions ());

/** \brief Collective: partitionedSelfNormals() (k neighbours, at most k within radius) and then their
 *  orientation: out gets 4 x index.localSize() floats (nx ny nz curvature), oriented. One search serves
 *  both when the radius is infinite (the graph's rows are the first options.k + 1 entries of the
 *  normals' when k > options.k). */
OrientationResult partitionedOrientedNormals (PartitionedKnnIndex& index, const float* xyz, std::size_t stride_bytes, int k, float radius,
                                              const float viewpoint[3], std::vector<float>& out,
                                              const OrientationOptions& options = OrientationOptions ());

} // namespace multigpu
} // namespace pcl
