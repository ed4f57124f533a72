/** \file sssp_backend.h
 *  \brief Internal: shortest paths over a GeodesicGraph on one CUDA logical device (sssp_cuda.cu).
 *
 *  The algorithm is near-far (a two-bucket delta-stepping, Davidson et al. 2014): the vertices whose
 *  tentative key (distance, plus the Euclidean distance to the target for a point-to-point search) is
 *  below a moving threshold T are relaxed in parallel rounds until none is left, the others wait in a far
 *  set; then T grows by delta and the far set is filtered. Relaxation is an atomicMin on the bits of a
 *  double (non-negative doubles order as their bits), the sum d(u) + (double) length(u, v) the same fold
 *  as the host Dijkstra's, so the fixed point is the host's distance bit for bit: both compute, for every
 *  point, the least left fold over its paths of x -> fl(x + l), a monotone map (Dijkstra's correctness
 *  needs no more). Predecessors are then read off the fixed point: the smallest u with
 *  fl(d(u) + l(u, v)) == d(v) that the host Dijkstra settles before v ((distance, index) order, its
 *  heap's), and with several sources the smallest (source, u), the host's tie rule (a label fixed point
 *  on the tie graph): the same forest as the host's. A* paths walk the same rule back from the target, as
 *  the host's shortestPathAStar does after its search (which settles every point whose key is within
 *  1e-6 of the path's length, as the device's margin does): the same point list. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <utility>
#include <vector>

#include "pcl_multigpu/geodesic/sssp_options.h"
#include "pcl_multigpu/geodesic/geodesic_distance.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief The graph (and the points, for the A* key) on one CUDA device, shared by its search lanes. */
class SsspGraph
{
public:
  virtual ~SsspGraph () = default;
  /** \brief Device memory one lane needs (its work arrays). */
  virtual std::size_t laneBytes () const = 0;
  /** \brief A* with landmarks from now on (their table copied to the device; null: without). The caller
   *  keeps *lm alive while set, and sets it while no search runs. */
  virtual void setLandmarks (const GeodesicLandmarks* lm) = 0;
};

/** \brief One search lane: work arrays and its own stream on the graph's device, so that lanes run
 *  concurrently from any host threads (the searches are latency-bound: a round relaxes a few thousand
 *  edges). One call at a time per lane. */
class SsspDevice
{
public:
  virtual ~SsspDevice () = default;
  /** \brief As geodesicDistances(): the settled points get their exact distance, source and predecessor;
   *  with stop_at / max_distance the points beyond are +inf (source and predecessor -1). */
  virtual void field (const std::int32_t* sources, std::size_t n_sources, GeodesicField& out, std::int32_t stop_at, double max_distance) = 0;
  /** \brief As shortestPathAStar(): the path from `from` to `to` (from first), its length; empty when
   *  unreachable. */
  virtual std::vector<std::int32_t> path (std::int32_t from, std::int32_t to, double& length) = 0;
  /** \brief Relaxation rounds and buckets of the last call (for the benchmark). */
  virtual void lastCounts (std::int64_t& rounds, std::int64_t& buckets) const = 0;
};

/** \brief Many A* searches at once on one device: persistent blocks, one search a block at a time, the
 *  block's barrier as the round's (for batches of paths, where a grid-wide round per search would be
 *  bound by the rounds). The same paths as SsspDevice::path. */
class SsspBatch
{
public:
  virtual ~SsspBatch () = default;
  /** \brief The most searches one paths() call takes. */
  virtual int capacity () const = 0;
  /** \brief The paths of pairs[0, m), m <= capacity(): out[s] from first (empty when unreachable),
   *  lengths[s] (+inf when unreachable). */
  virtual void paths (const std::pair<std::int32_t, std::int32_t>* pairs, int m, std::vector<std::vector<std::int32_t>>& out, double* lengths) = 0;
  /** \brief The distances from sources[s] (s < m <= capacity()) to targets[j] into out[s * t + j] (+inf
   *  where unreachable), each search stopped once its targets are final: geodesicDistancesTo's values.
   *  upper_from >= 0: search s wants only the targets j > upper_from + s (the pairwise distances of one
   *  list, sources[s] being its entry upper_from + s) and stops once those are final; out for the others
   *  +inf. */
  virtual void distancesTo (const std::int32_t* sources, int m, const std::int32_t* targets, int t, double* out, int upper_from = -1) = 0;
  /** \brief Relaxation rounds and buckets of the last call, summed over its searches. */
  virtual void lastCounts (std::int64_t& rounds, std::int64_t& buckets) const = 0;
};

/** \brief The graph (and packed xyz, 3 floats a point; may be null) copied to logical device i's GPU,
 *  bucket width options.bucket_edges mean edge lengths. Throws InvalidArgument in a CPU-only build. */
std::shared_ptr<SsspGraph> makeCudaSsspGraph (const DevicePool& pool, std::size_t i, const GeodesicGraph& g, const float* xyz,
                                              const SsspOptions& options);
/** \brief A new lane on the graph's device. */
std::unique_ptr<SsspDevice> makeCudaSsspLane (const std::shared_ptr<SsspGraph>& graph);
/** \brief A batch engine on the graph's device (needs the points): up to `slots` searches at once (fewer
 *  when fewer blocks fit the device). Device memory: slots x n x ~37 bytes. */
std::unique_ptr<SsspBatch> makeCudaSsspBatch (const std::shared_ptr<SsspGraph>& graph, int slots, const SsspOptions& options);
/** \brief Free memory of the graph's device (bytes). */
std::size_t cudaSsspFreeMemory (const SsspGraph& graph);

} // namespace detail
} // namespace multigpu
} // namespace pcl
