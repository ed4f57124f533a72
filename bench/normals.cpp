// bench/normals: normals (k = 40) + consistent orientation (k = 12) on a seeded closed synthetic scan,
// side by side with pcl::NormalEstimationOMP (normals only) and CGAL's pca_estimate_normals +
// mst_orient_normals (parallel tag), on the same points; times and the share of outward normals.
//
//   normals [--devices SPEC] [--n N] [--cgal-n M] [--k 40] [--ko 12] [--repeat R] [--no-peers]
//
// --no-peers: pcl_multigpu only (no NormalEstimationOMP, no CGAL): a quick re-measure on the device.
//
// The scan: a sphere of radius 1 with bumps of amplitude 0.05 (r = 1 + 0.05 sin 6x sin 6y sin 6z),
// points from bench_common.h's hash (seed 77), radial noise 0.1%; "outward" is n . p > 0.
#include <omp.h>

#include <CGAL/Exact_predicates_inexact_constructions_kernel.h>
#include <CGAL/mst_orient_normals.h>
#include <CGAL/pca_estimate_normals.h>
#include <CGAL/property_map.h>
#include <cmath>
#include <cstdio>
#include <pcl/features/normal_3d_omp.h>
#include <pcl/search/kdtree.h>
#include <utility>

#include "bench_common.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/orientation/normal_orientation.h"

namespace mg = pcl::multigpu;

namespace {

std::vector<float>
bumpySphere (std::size_t n, std::uint64_t seed)
{
  std::vector<float> p (3 * n);
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
    // Uniform direction: z uniform in [-1, 1], angle uniform.
    const float z = bench::hashUniform (seed, 3 * i, -1.f, 1.f), a = bench::hashUniform (seed, 3 * i + 1, 0.f, 6.2831853f);
    const float s = std::sqrt (std::max (0.f, 1.f - z * z));
    const float d[3] = {s * std::cos (a), s * std::sin (a), z};
    const float r = 1.f + 0.05f * std::sin (6 * d[0]) * std::sin (6 * d[1]) * std::sin (6 * d[2]) +
                    bench::hashUniform (seed, 3 * i + 2, -0.001f, 0.001f);
    for (int k = 0; k < 3; ++k) p[3 * i + k] = r * d[k];
  }
  return p;
}

double
outward (const std::vector<float>& p, const std::vector<float>& n)
{
  std::size_t ok = 0, total = 0;
  for (std::size_t i = 0; i < p.size () / 3; ++i) {
    const float d = p[3 * i] * n[3 * i] + p[3 * i + 1] * n[3 * i + 1] + p[3 * i + 2] * n[3 * i + 2];
    if (!std::isfinite (d)) continue;
    ++total;
    ok += d > 0.f;
  }
  return total ? static_cast<double> (ok) / total : 0.0;
}

struct Timing
{
  double normals = 0, orient = 0, graph = 0, forest = 0, out = 0;
  double up = 0, build = 0, search = 0, down = 0; // inside normals: points upload, grid, kernel, result download
};

Timing
runEngine (const mg::DevicePool::Ptr& pool, const std::vector<float>& pts, int k, int ko)
{
  Timing t;
  const std::size_t n = pts.size () / 3;
  double t0 = omp_get_wtime ();
  mg::KnnIndex index (pool);
  index.build (pts.data (), n, 12, k);
  const mg::KnnTimings tb = index.lastTimings ();
  std::vector<float> out4;
  const float vp[3] = {0.f, 0.f, 0.f};
  index.selfNormals (k, 0.f, vp, out4);
  const mg::KnnTimings tn = index.lastTimings ();
  t.normals = 1e3 * (omp_get_wtime () - t0);
  t.up = tb.upload_ms + tn.upload_ms;
  t.build = tb.build_ms;
  t.search = tn.search_ms;
  t.down = tn.download_ms;
  std::vector<float> nrm (3 * n);
  for (std::size_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) nrm[3 * i + a] = out4[4 * i + a] * ((i % 3) ? 1.f : -1.f); // scramble the signs
  t0 = omp_get_wtime ();
  mg::OrientationOptions o;
  o.k = ko;
  const mg::OrientationResult r = mg::orientNormals (pool, pts.data (), n, nrm.data (), o);
  t.orient = 1e3 * (omp_get_wtime () - t0);
  t.graph = r.knn_ms;
  t.forest = r.mst_ms;
  t.out = outward (pts, nrm);
  return t;
}

double
runPclOmp (const std::vector<float>& pts, int k)
{
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  cloud->resize (pts.size () / 3);
  for (std::size_t i = 0; i < cloud->size (); ++i) (*cloud)[i] = pcl::PointXYZ (pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]);
  const double t0 = omp_get_wtime ();
  pcl::NormalEstimationOMP<pcl::PointXYZ, pcl::Normal> ne (omp_get_max_threads ());
  ne.setInputCloud (cloud);
  ne.setSearchMethod (std::make_shared<pcl::search::KdTree<pcl::PointXYZ>> ());
  ne.setKSearch (k);
  pcl::PointCloud<pcl::Normal> out;
  ne.compute (out);
  return 1e3 * (omp_get_wtime () - t0);
}

Timing
runCgal (const std::vector<float>& pts, int k, int ko)
{
  using K = CGAL::Exact_predicates_inexact_constructions_kernel;
  using PN = std::pair<K::Point_3, K::Vector_3>;
  std::vector<PN> v (pts.size () / 3);
  for (std::size_t i = 0; i < v.size (); ++i) v[i].first = K::Point_3 (pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]);
  Timing t;
  double t0 = omp_get_wtime ();
  const auto params = CGAL::parameters::point_map (CGAL::First_of_pair_property_map<PN> ())
                          .normal_map (CGAL::Second_of_pair_property_map<PN> ());
  CGAL::pca_estimate_normals<CGAL::Parallel_if_available_tag> (v, static_cast<unsigned> (k), params);
  t.normals = 1e3 * (omp_get_wtime () - t0);
  t0 = omp_get_wtime ();
  const auto unoriented = CGAL::mst_orient_normals (v, static_cast<unsigned> (ko), params);
  t.orient = 1e3 * (omp_get_wtime () - t0);
  std::vector<float> p, n;
  for (auto it = v.begin (); it != v.end (); ++it) {
    p.insert (p.end (), {static_cast<float> (it->first.x ()), static_cast<float> (it->first.y ()), static_cast<float> (it->first.z ())});
    const bool oriented = it < unoriented;
    const float s = oriented ? 1.f : NAN;
    n.insert (n.end (), {s * static_cast<float> (it->second.x ()), s * static_cast<float> (it->second.y ()), s * static_cast<float> (it->second.z ())});
  }
  t.out = outward (p, n) * static_cast<double> (unoriented - v.begin ()) / v.size ();
  return t;
}

} // namespace

int
main (int argc, char** argv)
{
  const std::string spec = bench::arg (argc, argv, "--devices", "");
  mg::DevicePool::Ptr pool = spec.empty () ? mg::defaultDevicePool () : mg::DevicePool::create (spec);
  const bool gpu = pool->allCuda ();
  const std::size_t n = std::stoull (bench::arg (argc, argv, "--n", gpu ? "30000000" : "1000000"));
  const std::size_t cgal_n = std::stoull (bench::arg (argc, argv, "--cgal-n", gpu ? "3000000" : "200000"));
  const int k = std::stoi (bench::arg (argc, argv, "--k", "40")), ko = std::stoi (bench::arg (argc, argv, "--ko", "12"));
  const int repeat = std::stoi (bench::arg (argc, argv, "--repeat", "3"));
  const bool peers = !bench::flag (argc, argv, "--no-peers");
  std::printf ("pcl_multigpu bench/normals: devices %s, %d host threads, k=%d (normals), %d (orientation), median of %d after a warm-up\n",
               pool->describe ().c_str (), omp_get_max_threads (), k, ko, repeat);
  std::printf ("\n%-36s %10s %10s %10s %9s\n", "tool (points)", "normals", "orient", "total_ms", "outward");
  std::printf ("(pcl_multigpu: normals = grid + kNN + covariance/eigen; orient = its kNN graph + minimum spanning forest + traversal)\n");
  for (std::size_t size : {n, cgal_n}) {
    const std::vector<float> pts = bumpySphere (size, 77);
    runEngine (pool, pts, k, ko);
    std::vector<double> a, b, g, f, nu, ngrid, ns, nd;
    Timing last;
    for (int r = 0; r < repeat; ++r) {
      last = runEngine (pool, pts, k, ko);
      a.push_back (last.normals);
      b.push_back (last.orient);
      g.push_back (last.graph);
      f.push_back (last.forest);
      nu.push_back (last.up);
      ngrid.push_back (last.build);
      ns.push_back (last.search);
      nd.push_back (last.down);
    }
    const double na = bench::median (a), nb = bench::median (b);
    std::printf ("pcl_multigpu (%zuk)%*s %10.1f %10.1f %10.1f %8.4f%%\n", size / 1000, static_cast<int> (20 - std::to_string (size / 1000).size ()), "",
                 na, nb, na + nb, 100 * last.out);
    std::printf ("  normals medians: points upload %.1f ms, grid %.1f ms, kNN + covariance + eigen %.1f ms, download %.1f ms, rest %.1f ms\n",
                 bench::median (nu), bench::median (ngrid), bench::median (ns), bench::median (nd),
                 na - bench::median (nu) - bench::median (ngrid) - bench::median (ns) - bench::median (nd));
    std::printf ("  orientation medians: kNN graph %.1f ms, forest + traversal %.1f ms, rest %.1f ms\n",
                 bench::median (g), bench::median (f), nb - bench::median (g) - bench::median (f));
    if (!peers) {
      std::fflush (stdout);
      if (n == cgal_n) break;
      continue;
    }
    const double omp = runPclOmp (pts, k);
    std::printf ("pcl::NormalEstimationOMP (%zuk)%*s %10.1f %10s %10.1f %9s   (%.1fx slower, normals only)\n", size / 1000,
                 static_cast<int> (8 - std::to_string (size / 1000).size ()), "", omp, "-", omp, "-", omp / na);
    if (size == cgal_n) {
      const Timing c = runCgal (pts, k, ko);
      std::printf ("CGAL pca + mst_orient_normals (%zuk)%*s %10.1f %10.1f %10.1f %8.4f%%   (%.1fx slower end to end)\n", size / 1000,
                   static_cast<int> (3 - std::to_string (size / 1000).size ()), "", c.normals, c.orient, c.normals + c.orient, 100 * c.out,
                   (c.normals + c.orient) / (na + nb));
    }
    std::fflush (stdout);
    if (n == cgal_n) break;
  }
  return 0;
}
