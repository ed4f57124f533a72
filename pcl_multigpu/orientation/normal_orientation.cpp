#include "pcl_multigpu/orientation/normal_orientation.h"

#include <algorithm>
#include <limits>
#include <string>

#include "pcl_multigpu/knn/grid_replica.h"
#include "pcl_multigpu/orientation/boruvka_backend.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {

OrientationResult
orientNormals (const DevicePool::Ptr& pool_in, const float* points, std::size_t n, float* normals, const OrientationOptions& options)
{
  if (options.k < 1) throw InvalidArgument ("pcl_multigpu: orientNormals needs k >= 1, got " + std::to_string (options.k));
  if (n > 0 && (!points || !normals)) throw InvalidArgument ("pcl_multigpu: orientNormals given a null array");
  const std::size_t edges = n * static_cast<std::size_t> (options.k + 1);
  if (edges >= (std::size_t (1) << 32))
    throw InvalidArgument ("pcl_multigpu: orientNormals supports fewer than 2^32 graph edges (n * (k + 1))");
  const DevicePool::Ptr pool = pool_in ? pool_in : defaultDevicePool ();
  OrientationResult result;
  if (n == 0) return result;

  // The graph: each point's k nearest others (k + 1 with itself, which the edges skip). On CUDA devices
  // the rows stay where the kNN wrote them (nothing downloaded, nothing uploaded again).
  double t0 = detail::nowMs ();
  KnnIndex index (pool);
  index.build (points, n, 3 * sizeof (float), options.k + 1);
  const bool cuda = pool->device (0).isCuda ();
  KnnResult graph;
  DeviceKnnResult dgraph;
  if (cuda) index.selfKnnOnDevices (options.k + 1, dgraph);
  else index.selfKnn (options.k + 1, graph);
  result.knn_ms = detail::nowMs () - t0;

  t0 = detail::nowMs ();
  OrientGraph g;
  g.nbr = cuda ? nullptr : graph.indices.data ();
  g.normals = normals;
  g.points = points;
  g.n = static_cast<std::int64_t> (n);
  g.k = cuda ? dgraph.k : graph.k;
  g.crease = options.crease_aware;
  detail::BoruvkaOutput out;
  const float* vp = options.use_viewpoint ? options.viewpoint : nullptr;
  if (g.k > 0) {
    if (cuda) detail::boruvkaCuda (*pool, g, dgraph, vp, out);
    else detail::boruvkaCpu (*pool, g, vp, out);
  } else { // no valid point
    out.comp.assign (n, -1);
    out.flip.assign (n, 0);
  }
  for (std::size_t x = 0; x < n; ++x)
    if (out.flip[x])
      for (int a = 0; a < 3; ++a) normals[3 * x + a] = -normals[3 * x + a];
  result.mst_ms = detail::nowMs () - t0;
  result.rounds = out.rounds;
  result.tree_edges = out.forest.size ();
  std::size_t valid = 0;
  for (std::int32_t c : out.comp) valid += c >= 0;
  result.components = valid - result.tree_edges;
  result.flipped = std::move (out.flip);
  result.component = std::move (out.comp);
  result.forest = std::move (out.forest);
  return result;
}

} // namespace multigpu
} // namespace pcl
