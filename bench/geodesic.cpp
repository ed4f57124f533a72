// Geodesic path benchmark: per-path time and paths per second on seeded noisy spheres, batches of pairs,
// the Dijkstra-only path as the baseline (its time and its length error), the refined path's length error
// against the great circle.
//
//   geodesic [--n 1000000] [--batches 1,100,10000] [--devices SPEC]
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <sstream>
#include <string>
#include <vector>

#include "bench_common.h"
#include "pcl/multigpu/geodesic_path.h"

using namespace pcl::multigpu;

namespace {

double
nowMs ()
{
  return std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now ().time_since_epoch ()).count ();
}

} // namespace

int
main (int argc, char** argv)
{
  const std::size_t n = std::stoull (bench::arg (argc, argv, "--n", "1000000"));
  const std::string spec = bench::arg (argc, argv, "--devices", defaultDevicePool ()->describe ().rfind ("cuda", 0) == 0 ? "cuda:0" : "cpu");
  std::vector<std::size_t> batches;
  std::stringstream ss (bench::arg (argc, argv, "--batches", "1,100,10000"));
  for (std::string item; std::getline (ss, item, ',');) batches.push_back (std::stoull (item));
  // A unit sphere, area-uniform from hashed uniforms, radial noise 0.1% of the diameter.
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  cloud->resize (n);
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
    const std::uint64_t s = static_cast<std::uint64_t> (i);
    const float z = bench::hashUniform (3, 3 * s, -1.f, 1.f), phi = bench::hashUniform (3, 3 * s + 1, 0.f, 6.2831853f);
    const float r = 1.f + 0.002f * bench::hashUniform (3, 3 * s + 2, -1.f, 1.f), rho = std::sqrt (std::max (0.f, 1.f - z * z));
    (*cloud)[static_cast<std::size_t> (i)] = pcl::PointXYZ (r * rho * std::cos (phi), r * rho * std::sin (phi), r * z);
  }
  DevicePool::Ptr pool = DevicePool::create (spec);
  GeodesicPath<pcl::PointXYZ> gp;
  gp.setDevicePool (pool);
  gp.setInputCloud (cloud);
  double t0 = nowMs ();
  GeodesicPathResult warm;
  gp.compute (0, 1, warm); // builds the graph, the grid and the normals
  const double setup = nowMs () - t0;
  std::printf ("geodesic %s: %zu-point noisy sphere; graph + grid + normals and a first path %.0f ms\n", pool->describe ().c_str (), n, setup);
  for (std::size_t b : batches) {
    std::vector<std::pair<int, int>> pairs (b);
    for (std::size_t i = 0; i < b; ++i)
      pairs[i] = {static_cast<int> (bench::hash64 (2 * i) % n), static_cast<int> (bench::hash64 (2 * i + 1) % n)};
    std::vector<GeodesicPathResult> out;
    t0 = nowMs ();
    gp.compute (pairs, out);
    const double ms = nowMs () - t0;
    double err = 0, derr = 0, kg = 0, dkg = 0;
    std::size_t m = 0;
    for (std::size_t i = 0; i < b; ++i) {
      const auto& p = (*cloud)[static_cast<std::size_t> (pairs[i].first)];
      const auto& q = (*cloud)[static_cast<std::size_t> (pairs[i].second)];
      const double c = (double (p.x) * q.x + double (p.y) * q.y + double (p.z) * q.z) /
                       std::sqrt ((double (p.x) * p.x + double (p.y) * p.y + double (p.z) * p.z) * (double (q.x) * q.x + double (q.y) * q.y + double (q.z) * q.z));
      const double arc = std::acos (std::max (-1.0, std::min (1.0, c)));
      if (arc < 0.2 || arc > 3.0 || !out[i].reachable) continue; // short arcs: spacing-dominated; near-antipodal: not unique
      err += std::abs (out[i].length / arc - 1);
      derr += std::abs (out[i].dijkstra_length / arc - 1);
      kg += out[i].mean_curvature;
      dkg += out[i].dijkstra_mean_curvature;
      ++m;
    }
    std::printf ("  batch %6zu: %.1f ms, %.2f ms per path, %.0f paths/s; mean |length error| %.3f%% (Dijkstra %.3f%%), mean curvature %.3g "
                 "(Dijkstra %.3g, %.0fx)\n",
                 b, ms, ms / b, 1000.0 * b / ms, m ? 100 * err / m : 0.0, m ? 100 * derr / m : 0.0, m ? kg / m : 0.0, m ? dkg / m : 0.0,
                 kg > 0 ? dkg / kg : 0.0);
  }
  return 0;
}
