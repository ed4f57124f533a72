/** \file boruvka_backend.h
 *  \brief Internal: the Borůvka forest + orientation parities on one backend. Inputs are host arrays;
 *  outputs: per node its component root (comp), its flip (0/1), and the forest's edge keys. */
#pragma once

#include <cstdint>
#include <functional>
#include <vector>

#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/normals/normal_estimation.h"
#include "pcl_multigpu/orientation/boruvka_kernel.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {
namespace detail {

struct BoruvkaOutput
{
  bool per_point = true;             ///< in: also return comp and forest (flip always)
  std::vector<std::int32_t> comp;    ///< with per_point
  std::vector<std::uint8_t> flip;
  std::vector<std::uint64_t> forest; ///< with per_point
  int rounds = 0;
  std::int64_t tree_edges = 0, valid = 0, flipped = 0;
  bool flips_applied = false; ///< CUDA, device normals on one device: negated there already (flip empty unless per_point)
};

/** \brief Called after every Borůvka round that added edges, with the forest's edges so far, on the
 *  caller's thread (optional; orientNormals' progress). */
using BoruvkaRoundDone = std::function<void (std::int64_t tree_edges)>;

/** \brief On the CPU: every round's edge pass split over the pool's logical devices (all CPU), over every
 *  edge (the CUDA backend's lists of the edges left between components measured slower here). */
void boruvkaCpu (const DevicePool& pool, const OrientGraph& g, const float* vp, BoruvkaOutput& out, const BoruvkaRoundDone& round_done = {});
/** \brief On the pool's CUDA devices, the graph's rows where the kNN left them (graph.parts[d] on device d,
 *  g.nbr unused): each device finds the minima over the edges of its rows, device 0 (holding every row:
 *  the others' copied to it once) merges them and contracts; the same forest for every split, sorted on
 *  device 0. Normals: g.normals (host) uploaded, or with `normals` those left on the devices by
 *  selfNormalsOnDevices (g.ns 4; on one device the flips are applied to them there). Points: g.points (host) uploaded, or with `index` (built on
 *  those points) its device-resident grid's. Throws InvalidArgument in a CPU-only build. */
void boruvkaCuda (const DevicePool& pool, const OrientGraph& g, const DeviceKnnResult& graph, const float* vp, BoruvkaOutput& out,
                  DeviceNormals* normals = nullptr, const KnnIndex* index = nullptr, const BoruvkaRoundDone& round_done = {});

} // namespace detail
} // namespace multigpu
} // namespace pcl
