/** \file geodesic_path.h
 *  \brief Locally shortest point-to-point paths on a raw point cloud (the paper's Section 6.1, Equations
 *  4-9): a Dijkstra path over the elliptic Gabriel graph, then repeated (1) a Newton step on
 *  Q(p) = 1/2 |M p|^2, M = (I - N N^T) K, endpoints fixed; (2) the path normals re-estimated as weighted
 *  averages of the cloud's normals around each path point; (3) each point projected back onto the cloud
 *  along its normal; (4) one Taubin pass on the path; until the length stabilises.
 *
 *  Choices where the paper leaves room (each with its reason):
 *  - K is the second difference p_{i-1} - 2 p_i + p_{i+1} on a path resampled to uniform arc-length
 *    spacing 3h (h the mean Gabriel edge length of the cloud) before every iteration, and to h for the
 *    final projection: uniform spacing makes the second difference proportional to the curvature, and
 *    resampling is the rule for spacing drift (the 3h: geodesic_path.cpp's kSpacing).
 *  - The Newton system (I - N N^T) K has the normal displacements in its null space; it is solved with a
 *    small proximal term, (M^T M + eps I) x = eps p (eps = 1e-6 of the diagonal's mean), so the step is
 *    the minimiser of Q nearest to the current path. M^T M is banded (half-bandwidth 8 in the stacked
 *    coordinates of the interior points): a banded Cholesky factorisation, O(m).
 *  - Normals (Equation 7): the cloud's normals (the caller's, or estimated once on the devices, k = 16) of the k nearest
 *    cloud points of p_i, signs aligned with the path point's previous normal, weights exp(-d / h) (the
 *    paper's exp(-d) with the unit made explicit).
 *  - Projection (Equation 8): t = sum w_j (s_j - p_i) . n_i / sum w_j over those neighbours, weights
 *    exp(-d^2 / h^2): the minimiser of sum w_j |p_i + t n_i - s_j|^2.
 *  - The initial Dijkstra path uses the Euclidean edge length only (no curvature blend): the refinement
 *    removes its zig-zag anyway; the measured improvement is in the tests. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <utility>
#include <vector>

#include "pcl_multigpu/geodesic/geodesic_distance.h"
#include "pcl_multigpu/grid/host_grid.h"
#include "pcl_multigpu/knn/host_knn.h"

namespace pcl {
namespace multigpu {

/** \brief A refined path. */
struct GeodesicPathResult
{
  std::vector<float> points;        ///< path points, packed xyz, from the first endpoint to the second
  double length = 0.0;              ///< polyline length
  double dijkstra_length = 0.0;     ///< the initial graph path's length
  double mean_curvature = 0.0;      ///< mean discrete geodesic curvature |(I - n n^T) K p| / h^2 (interior points)
  double max_curvature = 0.0;
  double dijkstra_mean_curvature = 0.0; ///< the same for the initial path (resampled)
  int iterations = 0;
  bool reachable = false;           ///< false when the endpoints are in different components
  /** \brief false when the refinement came out longer than the graph path (it did not converge, e.g.
   *  across sharp creases): then points, length and curvatures are the graph path's (resampled to the
   *  cloud's spacing), never a longer curve than the graph already gives. */
  bool refined = true;
};

/** \brief Progress of a GeodesicPathSolver (optional: none by default, and then nothing is done for it; the
 *  same results with or without it): (step, done, total), each step begun with done == 0 and ended with
 *  done == total. The constructor's steps: "graph" (the Gabriel graph and its search: (0, 1), (1, 1)), then,
 *  when the normals are not given, "normals" (the queries done of all, from the pool's threads, one call
 *  at a time: NormalsProgress). paths(): "paths", the paths done of the batch, on the caller's thread.
 *  Must not throw. */
using GeodesicProgress = std::function<void (const char* step, std::size_t done, std::size_t total)>;

/** \brief Paths on one cloud: the graph, the grid and the normals are built once. */
class GeodesicPathSolver
{
public:
  /** \brief The cloud (n points, stride bytes apart), its Gabriel graph from k nearest and alpha. The
   *  cloud's normals (normal_stride bytes apart; signs free, NaN where unknown) when given, else estimated
   *  on the devices (k = 16). */
  GeodesicPathSolver (const DevicePool::Ptr& pool, const float* xyz, std::size_t n, std::size_t stride, int k = 30, float alpha = 0.65f,
                      const float* normals = nullptr, std::size_t normal_stride = 12, const GeodesicProgress& progress = {});

  /** \brief The path between two cloud points. */
  GeodesicPathResult path (std::int32_t from, std::int32_t to, int max_iterations = 100) const;

  /** \brief Paths [begin, end) of a batch into out[begin, end), on `threads` host threads (each path is
   *  independent: the solver is only read). progress (optional): ("paths", done, end - begin) as they
   *  are done, on the caller's thread (see GeodesicProgress). */
  void paths (const std::vector<std::pair<std::int32_t, std::int32_t>>& pairs, std::size_t begin, std::size_t end,
              std::vector<GeodesicPathResult>& out, int max_iterations, int threads, const GeodesicProgress& progress = {}) const;

  /** \brief Landmarks for the graph paths (GeodesicSearch::useLandmarks: `count` fields once, then A*
   *  with them, on the devices or the host threads): for large batches (thousands of paths). 0: the
   *  default. The same paths either way. Not to be called while paths are being computed. */
  void useLandmarks (std::size_t count = 32) { search_->useLandmarks (count); }

  /** \brief Whether the refinement takes its neighbourhoods from the last iteration's lists where they
   *  are provably the same (on by default: the same paths bit for bit; 60-93% of the queries answered
   *  from the lists on a 300k sphere, the most on long paths); off:
   *  a grid query every time (for comparisons). Not to be called while paths are being computed. */
  void setNeighbourReuse (bool on) { reuse_neighbours_ = on; }

  /** \brief The cloud point nearest to (x, y, z). */
  std::int32_t nearest (float x, float y, float z) const;

  const GeodesicGraph& graph () const { return *graph_; }
  /** \brief The shortest-path search over the graph (on the pool's devices). */
  const GeodesicSearch& search () const { return *search_; }
  double spacing () const { return h_; }

private:
  /** \brief The refinement of an initial graph path (point indices, `from` first). */
  GeodesicPathResult refine (const std::vector<std::int32_t>& ids, int max_iterations) const;
  /** \brief Resample to uniform spacing (about h), endpoints kept; nrm (one normal a point), when given,
   *  interpolated along with the points and renormalised. */
  struct Workspace; ///< (geodesic_path.cpp) the refinement's buffers, one set a host thread
  void resample (std::vector<double>& p, double h, std::vector<double>* nrm, Workspace& ws) const;
  /** \brief Equation 7 at one point from its cloud neighbours (their cloud normals, 3 floats each, and
   *  squared distances, sorted): the cloud normals' signs aligned with the first, weights exp(-d / h);
   *  false when none is finite. */
  bool blendNormals (const float* nrm, const float* d2, int count, double* out) const;
  struct NeighbourCache; ///< (geodesic_path.cpp) the refinement's neighbour lists from one iteration to the next
  /** \brief The k <= 64 nearest cloud points of q (point i of the path, the cache laid out for it by
   *  keepNeighbours), sorted, with their coordinates (pts) and cloud normals (nrm), 3 floats each: from
   *  the cache where provably the same (see NeighbourCache), else by a grid query that refills entry i.
   *  cache null: a plain query. */
  int neighbours (NeighbourCache* cache, std::size_t i, const double q[3], int k, std::int32_t* idx, float* d2, float* pts, float* nrm) const;
  /** \brief paths() on CUDA devices: graph paths by chunks on a producer thread, refinements overlapping. */
  void pathsPipelined (const std::vector<std::pair<std::int32_t, std::int32_t>>& pairs, std::int64_t b, std::int64_t e,
                       std::vector<GeodesicPathResult>& out, int max_iterations, int threads, const GeodesicProgress& progress) const;
  /** \brief paths() elsewhere: a graph path and its refinement a host thread. */
  void pathsPerThread (const std::vector<std::pair<std::int32_t, std::int32_t>>& pairs, std::int64_t b, std::int64_t e,
                       std::vector<GeodesicPathResult>& out, int max_iterations, int threads, const GeodesicProgress& progress) const;
  /** \brief The cache laid out for a path of m points (the kept lists mapped by arc fraction). */
  void keepNeighbours (NeighbourCache* cache, std::size_t m) const;
  void normalsAt (const std::vector<double>& p, std::vector<double>& n, NeighbourCache* cache = nullptr) const;
  /** \brief One neighbourhood query a point: its normal (Equation 7) into n, then (interior points) the
   *  projection along it (Equation 8). */
  void normalsAndProject (std::vector<double>& p, std::vector<double>& n, NeighbourCache* cache = nullptr) const;
  double curvature (const std::vector<double>& p, const std::vector<double>& n, double* max_out) const;

  bool reuse_neighbours_ = true;
  std::vector<float> xyz_;     ///< packed copy of the cloud
  std::vector<float> normals_; ///< unoriented cloud normals (NaN where undefined)
  std::shared_ptr<const GeodesicGraph> graph_;
  std::unique_ptr<GeodesicSearch> search_;
  HostGrid grid_;
  double h_ = 0.0;
};

} // namespace multigpu
} // namespace pcl
