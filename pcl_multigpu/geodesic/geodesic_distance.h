/** \file geodesic_distance.h
 *  \brief Shortest-path (discrete geodesic) distances over the elliptic Gabriel graph of a point cloud
 *  (the paper's Section 6.1): no triangulation. The graph is built on the devices (smoothing/: the same
 *  neighbourhoods as GabrielTaubinFilter), symmetrised (i ~ j when either is in the other's EGN), edge
 *  length = Euclidean distance.
 *
 *  Distances: multi-source Dijkstra, one call for many sources: every point gets the distance to its
 *  nearest source, that source (the geodesic Voronoi labelling) and its predecessor on the shortest path
 *  (the shortest-path forest). Distances are summed in double along the path and stored as double; ties
 *  between equal distances go to the smaller source index, then the smaller predecessor, so the result is
 *  deterministic. The free functions run on the host; GeodesicSearch runs them on a device pool: the host
 *  Dijkstra / A* for the CPU backend, near-far rounds on CUDA (sssp_backend.h) with the same distances bit
 *  for bit, the same sources and the same predecessors (but where zero-length edges tie). */
#pragma once

#include <atomic>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <memory>
#include <utility>
#include <vector>

#include "pcl_multigpu/geodesic/sssp_options.h"
#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/runtime/hd.h"

namespace pcl {
namespace multigpu {

/** \brief An undirected graph in CSR form over n points (input indices), with edge lengths. */
struct GeodesicGraph
{
  std::size_t n = 0;
  std::vector<std::int64_t> offsets; ///< n + 1
  std::vector<std::int32_t> nbr;     ///< neighbours of i: nbr[offsets[i], offsets[i+1]), ascending
  std::vector<float> length;         ///< Euclidean length of each edge entry
};

/** \brief The symmetrised elliptic Gabriel graph of n points (stride bytes apart) from their k nearest
 *  and aspect ratio alpha (see smoothing/gabriel_kernel.h), built on the pool's devices. NaN points have
 *  no edges. */
GeodesicGraph gabrielGraph (const DevicePool::Ptr& pool, const float* xyz, std::size_t n, std::size_t stride, int k, float alpha);

/** \brief Mean edge length of the graph (0 without edges). */
double meanEdgeLength (const GeodesicGraph& g);

/** \brief The points in breadth-first order over the graph: from the first point of each component in
 *  g's order, the neighbours in their rows' order. Neighbours in the graph are then near in the order
 *  (where g's own order, the cloud's, may be random): the host searches' renumbering, per-point loops
 *  over neighbourhoods. */
std::vector<std::int32_t> breadthFirstOrder (const GeodesicGraph& g);

/** \brief g's rows laid out in the order of a permutation `order` of its points (e.g. breadthFirstOrder()):
 *  rank[order[j]] = j, and offsets (n + 1 entries) with row j, point order[j]'s row, at [offsets[j],
 *  offsets[j + 1]); computed in parallel. The caller fills row j from g's row order[j] in its edge order, the
 *  neighbours renamed by rank (the host searches' renumbering, the jet fits'). */
void permutedRowOffsets (const GeodesicGraph& g, const std::vector<std::int32_t>& order, std::vector<std::int32_t>& rank,
                         std::vector<std::int64_t>& offsets);

/** \brief Per point, the area pi r^2 of the disk whose radius r is its mean edge length (its one-ring
 *  radius); 0 for a point without edges. */
std::vector<double> oneRingDiskAreas (const GeodesicGraph& g);

/** \brief What geodesicDistances() computes. */
struct GeodesicField
{
  std::vector<double> distance;         ///< to the nearest source; +inf where unreachable
  std::vector<std::int32_t> source;     ///< which source (its position in the sources array); -1: unreachable
  std::vector<std::int32_t> predecessor; ///< previous point on the shortest path; -1 at sources and unreachable points
};

/** \brief Multi-source Dijkstra over the graph from the given point indices (duplicates and invalid
 *  indices are rejected with InvalidArgument). With stop_at >= 0 the search ends once that point is
 *  settled: its distance and path are final, farther points are left unreached (+inf). With a finite
 *  max_distance it ends once every point within that distance is settled (exact there); farther points
 *  are +inf or hold an upper bound above max_distance. */
void geodesicDistances (const GeodesicGraph& g, const std::int32_t* sources, std::size_t n_sources, GeodesicField& out,
                        std::int32_t stop_at = -1, double max_distance = std::numeric_limits<double>::infinity ());

/** \brief Geodesic distances from one source to the given targets only (+inf where unreachable): Dijkstra
 *  stopped once every target is settled; the same values as geodesicDistances() gives there. */
std::vector<double> geodesicDistancesTo (const GeodesicGraph& g, std::int32_t source, const std::vector<std::int32_t>& targets);

class GeodesicSearch;

/** \brief Landmarks for A* (ALT: Goldberg and Harrelson, "Computing the shortest path: A* search meets
 *  graph theory", SODA 2005): with the graph distances D_l from a few landmarks l, the triangle inequality
 *  gives |D_l(t) - D_l(v)| <= d(v, t), a lower bound that follows the surface where the straight line cuts
 *  through it (on a sphere, the chord of a long arc is far shorter than the arc: the Euclidean A* then
 *  settles much of the cloud). Both bounds are used, the larger one winning. */
struct GeodesicLandmarks
{
  std::size_t count = 0;            ///< L
  std::vector<std::int32_t> points; ///< the landmarks
  /** \brief n x L: D_l(v) in units of `unit`, rounded down, row v contiguous (65535: unreachable). 16 bits
   *  an entry, so that a point's row of 32 landmarks is one 64-byte cache line: the bound's reads are what
   *  a search spends most on, and the unit (the largest distance / 65534, about 1% of an edge on a
   *  million-point scan) is far below what the search tells apart. */
  std::vector<std::uint16_t> table;
  double unit = 1.0;
  static constexpr std::uint16_t kUnreachable = 65535;
  /** \brief The lower bound on d(u, v) (>= 0) from their rows (landmarkBound below). */
  double bound (std::size_t u, std::size_t v) const;
};

/** \brief The landmarks' lower bound on d(u, v) from the two points' table rows (count entries in units of
 *  `unit`, 65535 unreachable): (max_l |q_l(u) - q_l(v)| - 1) x unit, the factor covering the floor's
 *  rounding (D in [q unit, (q + 1) unit) at both ends). The host A* and the CUDA searches' key both. */
PCL_MULTIGPU_HD double
landmarkBound (const std::uint16_t* a, const std::uint16_t* b, std::size_t count, double unit)
{
  int best = 0;
  for (std::size_t l = 0; l < count; ++l) {
    if (a[l] == 65535 || b[l] == 65535) continue; // a landmark that does not reach both
    const int x = a[l] > b[l] ? a[l] - b[l] : b[l] - a[l];
    best = x > best ? x : best;
  }
  return best > 1 ? static_cast<double> (best - 1) * unit * (1.0 - 1e-12) : 0.0;
}

/** \brief `count` landmarks (at most the points with edges): farthest-point sampling in Euclidean
 *  distance from the point farthest from the centroid, each next one the farthest from those chosen
 *  (landmarks on the shape's periphery, as the ALT papers advise); their fields computed together on the
 *  search's devices (search given) or by host threads. */
GeodesicLandmarks makeLandmarks (const GeodesicGraph& g, const float* xyz, std::size_t count, const GeodesicSearch* search = nullptr);

/** \brief The shortest path from `from` to `to` by A* (the Euclidean distance to `to` as the heuristic:
 *  admissible and consistent because every edge is as long as the straight line between its ends, so the
 *  path is a shortest one, found after settling far fewer points than Dijkstra). xyz: the graph's points
 *  (packed). Returns the indices, `from` first, and the length in `length`; empty when unreachable. With
 *  landmarks the heuristic is the larger of that and the landmarks' bound (GeodesicLandmarks::bound: a
 *  lower bound; a point is settled again if a shorter way to it turns up, so the length stays the exact
 *  one where the quantisation makes the bound inconsistent by a unit): the same path and length, bit for bit, after
 *  settling fewer points (on a noisy sphere of 300k points: 2.3x fewer with 8 landmarks, 6x with 32,
 *  12x with 64). settled: the count of
 *  points settled, when given. */
std::vector<std::int32_t> shortestPathAStar (const GeodesicGraph& g, const float* xyz, std::int32_t from, std::int32_t to, double& length,
                                            const GeodesicLandmarks* landmarks = nullptr, std::int64_t* settled = nullptr);

/** \brief The point indices of the shortest path from the field's source to point `to`, source first;
 *  empty when `to` is unreachable. */
std::vector<std::int32_t> shortestPath (const GeodesicField& field, std::int32_t to);

/** \brief Shortest paths over one graph on a device pool: the graph (and its points, for A*) copied to a
 *  CUDA device once, on its first use there; the host functions above for CPU devices. Thread-safe: on
 *  CUDA each call takes one of the device's search lanes (up to 16, as memory allows: each has its own
 *  work arrays and stream), so calls from several host threads run at once. */
class GeodesicSearch
{
public:
  /** \brief graph: shared, not copied on the host; xyz: its points, packed (3 floats a point, copied),
   *  needed by path() and paths() (null: distances only). pool null: the default pool. */
  GeodesicSearch (DevicePool::Ptr pool, std::shared_ptr<const GeodesicGraph> graph, const float* xyz = nullptr);
  ~GeodesicSearch ();
  GeodesicSearch (const GeodesicSearch&) = delete;
  GeodesicSearch& operator= (const GeodesicSearch&) = delete;

  /** \brief The CUDA searches' settings (sssp_options.h); before the first search (throws after it, or
   *  on a width <= 0). The CPU backend ignores them. */
  void setOptions (const SsspOptions& options);
  const SsspOptions& getOptions () const { return options_; }

  /** \brief geodesicDistances() on the pool's first device. On CUDA, with stop_at or a finite
   *  max_distance the points not settled when it stops are +inf (source and predecessor -1). */
  void distances (const std::int32_t* sources, std::size_t n_sources, GeodesicField& out, std::int32_t stop_at = -1,
                  double max_distance = std::numeric_limits<double>::infinity ()) const;

  /** \brief shortestPathAStar() on logical device `device`: the same length bit for bit. */
  std::vector<std::int32_t> path (std::int32_t from, std::int32_t to, double& length, std::size_t device = 0) const;

  /** \brief Many paths at once, round robin over the pool's logical devices, several at once on each
   *  (its lanes, or its host threads). out[i] / lengths[i] as path() gives for pairs[i]. */
  void paths (const std::vector<std::pair<std::int32_t, std::int32_t>>& pairs, std::vector<std::vector<std::int32_t>>& out,
              std::vector<double>& lengths) const;

  /** \brief The distances from each of sources[0, m) to each of targets[0, t): out[s * t + j], +inf
   *  where unreachable; geodesicDistancesTo()'s values bit for bit (every search stops once its targets
   *  are settled). On CUDA a block a search, hundreds at once (the batch engine of paths()); on CPU
   *  devices one host Dijkstra a source on the pool's threads. For many-to-many distances (salient
   *  points, landmarks' rows), where a full field a source would copy n distances back for t of them.
   *  upper: the pairwise distances of one list (sources[s] = targets[s], m <= t): source s wants only the
   *  targets after it, j > s, and its search stops once those are settled (out[s * t + j], j <= s, +inf):
   *  the rest by symmetry, in about half the work or less when the list is ordered so that the later
   *  entries gather (e.g. by decreasing distance from one of them). */
  void distancesBetween (const std::int32_t* sources, std::size_t m, const std::int32_t* targets, std::size_t t, std::vector<double>& out,
                         bool upper = false) const;

  /** \brief From now on, path() and paths() run A* with `count` landmarks (makeLandmarks: their fields
   *  computed once, here, on the pool): on the CPU backend on the host's threads, on CUDA in the device
   *  searches (the table copied to each device, 2 bytes a landmark a point): for large batches of paths,
   *  where a few fields pay for themselves many times over. count 0: back to the default (Euclidean A*).
   *  The same paths either way. Not to be called while other threads use the search. */
  void useLandmarks (std::size_t count = 32);
  /** \brief The landmarks in use (null: none). */
  const GeodesicLandmarks* landmarks () const { return landmarks_.get (); }
  /** \brief Points settled by the host A* searches of the last path() / paths() call (not counted for
   *  the device ones). */
  std::int64_t lastSettled () const { return last_settled_.load (); }

  /** \brief Near-far rounds and buckets of the last CUDA call to finish on device 0 (0 on the CPU). */
  void lastCounts (std::int64_t& rounds, std::int64_t& buckets) const;

  const GeodesicGraph& graph () const { return *graph_; }
  const DevicePool::Ptr& pool () const { return pool_; }

  struct Impl; ///< per device: the graph's copy and the search lanes (geodesic_distance.cpp)

private:
  DevicePool::Ptr pool_;
  std::shared_ptr<const GeodesicGraph> graph_;
  std::vector<float> xyz_;
  std::unique_ptr<Impl> impl_;
  std::unique_ptr<GeodesicLandmarks> landmarks_;
  SsspOptions options_;
  mutable std::atomic<std::int64_t> last_settled_{0};
};

} // namespace multigpu
} // namespace pcl
