#include "pcl_multigpu/orientation/normal_orientation.h"

#include <algorithm>
#include <limits>
#include <string>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/normals/normal_estimation.h"
#include "pcl_multigpu/orientation/boruvka_backend.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/trace.h"

namespace pcl {
namespace multigpu {

namespace {

void
checkShape (std::size_t n, int k, const float* points, const float* normals, bool need_normals = true)
{
  if (k < 1) throw InvalidArgument ("pcl_multigpu: orientNormals needs k >= 1, got " + std::to_string (k));
  if (n > 0 && (!points || (need_normals && !normals))) throw InvalidArgument ("pcl_multigpu: orientNormals given a null array");
  if (n * static_cast<std::size_t> (k + 1) >= (std::size_t (1) << 32))
    throw InvalidArgument ("pcl_multigpu: orientNormals supports fewer than 2^32 graph edges (n * (k + 1))");
}

/** \brief The orientation over an index built on the n points: its kNN graph, the forest, the flips. The
 *  normals: host rows of ns floats, or (CUDA, dn given) those left on the devices, downloaded into *out
 *  (rows of four) before the flips; index given (built on the points), CUDA reads the points from its grid. */
OrientationResult
orientOnIndex (const KnnIndex& index, const float* points, std::size_t n, float* normals, std::size_t ns, const OrientationOptions& options,
               double graph_ms, DeviceNormals* dn = nullptr, std::vector<float>* out4 = nullptr)
{
  const DevicePool& pool = *index.getDevicePool ();
  OrientationResult result;
  // The graph: each point's k nearest others (k + 1 with itself, which the edges skip). On CUDA devices
  // the rows stay where the kNN wrote them (nothing downloaded, nothing uploaded again).
  double t0 = detail::nowMs ();
  const bool cuda = pool.device (0).isCuda ();
  const OrientationProgress& progress = options.progress;
  if (progress) progress ("graph", 0, 1);
  KnnResult graph;
  DeviceKnnResult dgraph;
  if (cuda) index.selfKnnOnDevices (options.k + 1, dgraph);
  else index.selfKnn (options.k + 1, graph);
  result.knn_ms = graph_ms + detail::nowMs () - t0;
  if (progress) progress ("graph", 1, 1);

  t0 = detail::nowMs ();
  OrientGraph g;
  g.nbr = cuda ? nullptr : graph.indices.data ();
  g.normals = normals;
  g.ns = static_cast<int> (ns);
  g.points = points;
  g.n = static_cast<std::int64_t> (n);
  g.k = cuda ? dgraph.k : graph.k;
  g.crease = options.crease_aware;
  detail::BoruvkaOutput out;
  out.per_point = options.per_point;
  const float* vp = options.use_viewpoint ? options.viewpoint : nullptr;
  const std::size_t most_edges = n - 1; // n >= 1 here
  detail::BoruvkaRoundDone round_done;
  if (progress) {
    progress ("forest", 0, most_edges);
    round_done = [&progress, most_edges] (std::int64_t edges) { progress ("forest", std::min (static_cast<std::size_t> (edges), most_edges), most_edges); };
  }
  if (g.k > 0) {
    if (cuda) detail::boruvkaCuda (pool, g, dgraph, vp, out, dn, &index, round_done);
    else detail::boruvkaCpu (pool, g, vp, out, round_done);
  } else { // no valid point
    if (options.per_point) out.comp.assign (n, -1);
    out.flip.assign (n, 0);
  }
  if (dn) { // the normals to the host, then the flips there (on one GPU they are applied already)
    const double t_down = detail::nowMs ();
    dn->toHost (*out4);
    normals = out4->data ();
    detail::trace ("orientedNormals: normals downloaded in %.1f ms", detail::nowMs () - t_down);
  }
  const double t_flip = detail::nowMs ();
  detail::trace ("orientNormals: kNN graph %.1f ms, forest %.1f ms", result.knn_ms, t_flip - t0);
  const std::int64_t count = out.flips_applied ? 0 : static_cast<std::int64_t> (n);
#pragma omp parallel for schedule(static)
  for (std::int64_t x = 0; x < count; ++x)
    if (out.flip[static_cast<std::size_t> (x)])
      for (std::size_t a = 0; a < 3; ++a) normals[ns * static_cast<std::size_t> (x) + a] = -normals[ns * static_cast<std::size_t> (x) + a];
  result.mst_ms = detail::nowMs () - t0;
  detail::trace ("orientNormals: flips applied on the host in %.1f ms", detail::nowMs () - t_flip);
  if (progress) progress ("forest", most_edges, most_edges);
  result.rounds = out.rounds;
  result.tree_edges = static_cast<std::size_t> (out.tree_edges);
  result.valid = static_cast<std::size_t> (out.valid);
  result.flipped_count = static_cast<std::size_t> (out.flipped);
  result.components = result.valid - result.tree_edges;
  if (options.per_point) {
    result.flipped = std::move (out.flip);
    result.component = std::move (out.comp);
    result.forest = std::move (out.forest);
  }
  return result;
}

} // namespace

OrientationResult
orientNormals (const DevicePool::Ptr& pool_in, const float* points, std::size_t n, float* normals, const OrientationOptions& options)
{
  checkShape (n, options.k, points, normals);
  const DevicePool::Ptr pool = pool_in ? pool_in : defaultDevicePool ();
  if (n == 0) return OrientationResult ();
  const double t0 = detail::nowMs ();
  if (options.progress) options.progress ("index", 0, 1);
  KnnIndex index (pool);
  index.build (points, n, 3 * sizeof (float), options.k + 1);
  if (options.progress) options.progress ("index", 1, 1);
  detail::trace ("orientNormals: graph's index built in %.1f ms", detail::nowMs () - t0);
  return orientOnIndex (index, points, n, normals, 3, options, detail::nowMs () - t0);
}

OrientationResult
orientNormals (const KnnIndex& index, const float* points, float* normals, std::size_t normal_stride, const OrientationOptions& options)
{
  const std::size_t n = index.size ();
  checkShape (n, options.k, points, normals);
  if (normal_stride < 3) throw InvalidArgument ("pcl_multigpu: orientNormals needs normal rows of at least 3 floats");
  if (n == 0) return OrientationResult ();
  return orientOnIndex (index, points, n, normals, normal_stride, options, 0.0);
}

OrientationResult
orientedNormals (const KnnIndex& index, const float* points, int k, float radius, const float viewpoint[3], std::vector<float>& out,
                 const OrientationOptions& options)
{
  const std::size_t n = index.size ();
  checkShape (n, options.k, points, nullptr, false);
  const DevicePool& pool = *index.getDevicePool ();
  NormalsProgress normals_progress;
  if (options.progress) {
    options.progress ("normals", 0, n);
    normals_progress = [&options] (std::size_t done, std::size_t total) { options.progress ("normals", done, total); };
  }
  if (n == 0 || !pool.device (0).isCuda ()) { // host memory already: the two steps as they are
    const double t0 = detail::nowMs ();
    ::pcl::multigpu::selfNormals (index, k, radius, viewpoint, out, normals_progress);
    if (n == 0) return OrientationResult ();
    const double normals_ms = detail::nowMs () - t0;
    OrientationResult r = orientOnIndex (index, points, n, out.data (), 4, options, 0.0);
    r.normals_ms = normals_ms;
    return r;
  }
  const double t0 = detail::nowMs ();
  DeviceNormals dn;
  ::pcl::multigpu::selfNormalsOnDevices (index, k, radius, viewpoint, dn, normals_progress);
  const double normals_ms = detail::nowMs () - t0;
  OrientationResult r = orientOnIndex (index, points, n, nullptr, 4, options, 0.0, &dn, &out);
  r.normals_ms = normals_ms;
  return r;
}

} // namespace multigpu
} // namespace pcl
