// bench/normals: normals (k = 40) + consistent orientation (k = 12) on a seeded closed synthetic scan,
// side by side with pcl::NormalEstimationOMP (normals only) and CGAL's pca_estimate_normals +
// mst_orient_normals (parallel tag), on the same points; times and the share of outward normals.
//
//   normals [--devices SPEC] [--n N] [--cgal-n M] [--k 40] [--ko 12] [--repeat R] [--no-peers] [--morton] [--data DIR]
//
// Then, when DIR (default ../shared/data) has them, the scans with given normals (models/kitten.xyz,
// models/building.ply): the share of normals in sign with the given ones after estimation (k) and
// orientation (ko), pcl_multigpu and CGAL (pca_estimate_normals + mst_orient_normals) side by side.
// --no-peers: pcl_multigpu only (no NormalEstimationOMP, no CGAL): a quick re-measure on the device.
// --morton: the synthetic points in Morton order instead of the hash's random order (how much the input
// order's locality is worth: a scanner's order is spatially coherent).
//
// The scan: a sphere of radius 1 with bumps of amplitude 0.05 (r = 1 + 0.05 sin 6x sin 6y sin 6z),
// points from bench_common.h's hash (seed 77), radial noise 0.1%; "outward" is n . p > 0.
#include <omp.h>

#include <CGAL/Exact_predicates_inexact_constructions_kernel.h>
#include <CGAL/mst_orient_normals.h>
#include <CGAL/pca_estimate_normals.h>
#include <CGAL/property_map.h>
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <string>
#include <pcl/features/normal_3d_omp.h>
#include <pcl/search/kdtree.h>
#include <utility>

#include "../examples/scan_normals.h"
#include "bench_common.h"
#include "bench_inputs.h"
#include "pcl_multigpu/grid/morton.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/normals/normal_estimation.h"
#include "pcl_multigpu/orientation/normal_orientation.h"

namespace mg = pcl::multigpu;

namespace {

double
outward (const std::vector<float>& p, const std::vector<float>& n, std::size_t stride = 3)
{
  std::size_t ok = 0, total = 0;
  for (std::size_t i = 0; i < p.size () / 3; ++i) {
    const float d = p[3 * i] * n[stride * i] + p[3 * i + 1] * n[stride * i + 1] + p[3 * i + 2] * n[stride * i + 2];
    if (!std::isfinite (d)) continue;
    ++total;
    ok += d > 0.f;
  }
  return total ? static_cast<double> (ok) / total : 0.0;
}

struct Timing
{
  double normals = 0, orient = 0, graph = 0, forest = 0, out = 0;
  double up = 0, build = 0, search = 0; // inside normals: points upload, grid, kernel
};

/** \brief One pipeline run. out4: the caller's output rows, reused from run to run as a pipeline over
 *  many scans would (a fresh 480 MB vector at 30M points costs ~80 ms of first touch with huge pages,
 *  ~200 ms without: the warm-up run pays it; the first run's time is printed too). */
Timing
runEngine (const mg::DevicePool::Ptr& pool, const std::vector<float>& pts, int k, int ko, std::vector<float>& out4)
{
  Timing t;
  const std::size_t n = pts.size () / 3;
  double t0 = omp_get_wtime ();
  mg::KnnIndex index (pool);
  index.build (pts.data (), n, 12, k);
  const mg::KnnTimings tb = index.lastTimings ();
  // The pipeline: normals, then their orientation on the same grid, the normals kept on the devices in
  // between (orientedNormals); orient = what the orientation took of it (graph, forest, download, flips).
  const float vp[3] = {0.f, 0.f, 0.f};
  mg::OrientationOptions o;
  o.k = ko;
  const mg::OrientationResult r = mg::orientedNormals (index, pts.data (), k, 0.f, vp, out4, o);
  const double total = 1e3 * (omp_get_wtime () - t0);
  t.orient = r.knn_ms + r.mst_ms;
  t.normals = total - t.orient;
  t.up = tb.upload_ms;
  t.build = tb.build_ms;
  t.search = r.normals_ms;
  t.graph = r.knn_ms;
  t.forest = r.mst_ms;
  t.out = outward (pts, out4, 4);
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

void
scanQuality (const mg::DevicePool::Ptr& pool, const std::string& dir, int k, int ko)
{
  std::printf ("\nscans with given normals: share in sign with them (normals k=%d, orientation k=%d; the anchor as CGAL's,\n"
               "the largest z toward +z, so a closed scan may come out all inward for both)\n",
               k, ko);
  std::printf ("%-24s %8s %14s %14s %14s\n", "scan", "points", "pcl_multigpu", "crease-aware", "CGAL");
  for (const char* name : {"models/kitten.xyz", "models/cube.pwn", "models/building.ply"}) {
    std::vector<float> pts, truth;
    std::vector<int> segment;
    if (!pcl_multigpu_examples::readScanWithNormals (dir + "/" + name, pts, truth, &segment)) {
      std::printf ("%-24s (not found under %s)\n", name, dir.c_str ());
      continue;
    }
    const std::size_t n = pts.size () / 3;
    mg::KnnIndex index (pool);
    index.build (pts.data (), n, 12, k);
    std::vector<float> out4;
    const float vp[3] = {0.f, 0.f, 0.f};
    mg::selfNormals (index, k, 0.f, vp, out4);
    std::vector<float> nrm (3 * n);
    for (std::size_t i = 0; i < n; ++i)
      for (int a = 0; a < 3; ++a) nrm[3 * i + a] = out4[4 * i + a];
    mg::OrientationOptions o;
    o.k = ko;
    std::vector<float> crease = nrm;
    mg::orientNormals (pool, pts.data (), n, nrm.data (), o);
    const double ours = pcl_multigpu_examples::signAgreement (nrm, truth);
    o.crease_aware = true;
    mg::orientNormals (pool, pts.data (), n, crease.data (), o);
    const double ours_crease = pcl_multigpu_examples::signAgreement (crease, truth);
    using K = CGAL::Exact_predicates_inexact_constructions_kernel;
    using PN = std::pair<K::Point_3, K::Vector_3>;
    std::vector<PN> v (n);
    for (std::size_t i = 0; i < n; ++i) v[i].first = K::Point_3 (pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]);
    const auto params = CGAL::parameters::point_map (CGAL::First_of_pair_property_map<PN> ())
                            .normal_map (CGAL::Second_of_pair_property_map<PN> ());
    CGAL::pca_estimate_normals<CGAL::Parallel_if_available_tag> (v, static_cast<unsigned> (k), params);
    const auto unoriented = CGAL::mst_orient_normals (v, static_cast<unsigned> (ko), params);
    // mst_orient_normals reorders the points: compare each with the truth of its own coordinates.
    std::vector<float> cn, ct;
    std::vector<std::pair<std::array<float, 3>, std::size_t>> key (n);
    for (std::size_t i = 0; i < n; ++i) key[i] = {{pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]}, i};
    std::sort (key.begin (), key.end ());
    std::size_t ok = 0, total = 0;
    for (auto it = v.begin (); it != unoriented; ++it) {
      const std::array<float, 3> c = {static_cast<float> (it->first.x ()), static_cast<float> (it->first.y ()), static_cast<float> (it->first.z ())};
      const auto f = std::lower_bound (key.begin (), key.end (), std::make_pair (c, std::size_t (0)));
      if (f == key.end () || f->first != c) continue;
      const std::size_t i = f->second;
      ++total;
      ok += it->second.x () * truth[3 * i] + it->second.y () * truth[3 * i + 1] + it->second.z () * truth[3 * i + 2] > 0.0;
    }
    std::printf ("%-24s %8zu %13.2f%% %13.2f%% %13.2f%%   (CGAL oriented %zu of %zu)\n", name, n, 100 * ours, 100 * ours_crease,
                 total ? 100.0 * static_cast<double> (ok) / static_cast<double> (n) : 0.0, static_cast<std::size_t> (unoriented - v.begin ()), n);
    // How consistent the given normals are among themselves: the kNN pairs (the orientation's graph)
    // whose given normals point opposite ways (dot < -0.5), and the points opposite to most of their
    // neighbours (a thin two-sided wall, or a flip in the data): an orientation that makes neighbours
    // agree cannot agree with those, whatever its method.
    {
      mg::KnnResult graph;
      index.selfKnn (ko + 1, graph);
      std::size_t pairs = 0, opposite = 0, lonely = 0;
      for (std::size_t i = 0; i < n; ++i) {
        int bad = 0, all = 0;
        for (int j = 0; j < graph.k; ++j) {
          const std::int32_t u = graph.row (i)[j];
          if (u < 0 || static_cast<std::size_t> (u) == i) continue;
          const float d = truth[3 * i] * truth[3 * u] + truth[3 * i + 1] * truth[3 * u + 1] + truth[3 * i + 2] * truth[3 * u + 2];
          ++all;
          bad += d < -0.5f;
        }
        pairs += static_cast<std::size_t> (all);
        opposite += static_cast<std::size_t> (bad);
        lonely += 2 * bad > all;
      }
      std::printf ("%-24s given normals: %.2f%% of the %d-NN pairs opposite (dot < -0.5); %.2f%% of the points opposite to most of their neighbours\n",
                   "", pairs ? 100.0 * opposite / pairs : 0.0, ko, 100.0 * lonely / n);
      // Whether the given normals are an orientation at all: their own axes oriented (the result does not
      // depend on the signs it is given: the relations and the anchor flip with them), where a consistent
      // reference comes back whole (kitten 100%); and, where the file labels planar segments, the most any
      // orientation constant over each plane can agree with them.
      std::vector<float> axes = truth, axes_crease = truth;
      mg::OrientationOptions oa;
      oa.k = ko;
      mg::orientNormals (pool, pts.data (), n, axes.data (), oa);
      oa.crease_aware = true;
      mg::orientNormals (pool, pts.data (), n, axes_crease.data (), oa);
      std::printf ("%-24s the given normals' own axes oriented: %.2f%% (crease-aware %.2f%%) in sign with them\n", "",
                   100 * pcl_multigpu_examples::signAgreement (axes, truth), 100 * pcl_multigpu_examples::signAgreement (axes_crease, truth));
      if (!segment.empty ())
        std::printf ("%-24s planar segments: at most %.2f%% in sign for any orientation constant over each plane (unlabelled points counted as right)\n",
                     "", 100 * pcl_multigpu_examples::planarSignBound (truth, segment));
    }
    std::fflush (stdout);
  }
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
  const bool morton = bench::flag (argc, argv, "--morton");
  std::printf ("pcl_multigpu bench/normals: devices %s, %d host threads, k=%d (normals), %d (orientation), median of %d after a warm-up%s\n",
               pool->describe ().c_str (), omp_get_max_threads (), k, ko, repeat, morton ? "; points in Morton order" : "");
  std::printf ("\n%-36s %10s %10s %10s %9s\n", "tool (points)", "normals", "orient", "total_ms", "outward");
  std::printf ("(pcl_multigpu: normals = grid + kNN + covariance/eigen; orient = the kNN graph on the same grid + minimum spanning forest + the normals' download + flips)\n");
  for (std::size_t size : {n, cgal_n}) {
    std::vector<float> pts = bench::bumpySphere (size, 77);
    if (morton) { // the points in Morton order (a scanner's order is spatially coherent; the hash's is not)
      std::vector<std::pair<std::uint64_t, std::size_t>> key (size);
      for (std::size_t i = 0; i < size; ++i) {
        auto q = [&] (float v) { return static_cast<std::uint32_t> (std::min (2097151.f, std::max (0.f, (v + 1.2f) / 2.4f * 2097151.f))); };
        key[i] = {pcl::multigpu::mortonEncode (q (pts[3 * i]), q (pts[3 * i + 1]), q (pts[3 * i + 2])), i};
      }
      std::sort (key.begin (), key.end ());
      std::vector<float> s2 (3 * size);
      for (std::size_t i = 0; i < size; ++i)
        for (int a = 0; a < 3; ++a) s2[3 * i + a] = pts[3 * key[i].second + a];
      pts.swap (s2);
    }
    std::vector<float> out4;
    const Timing cold = runEngine (pool, pts, k, ko, out4);
    std::vector<double> a, b, g, f, nu, ngrid, ns;
    Timing last;
    for (int r = 0; r < repeat; ++r) {
      last = runEngine (pool, pts, k, ko, out4);
      a.push_back (last.normals);
      b.push_back (last.orient);
      g.push_back (last.graph);
      f.push_back (last.forest);
      nu.push_back (last.up);
      ngrid.push_back (last.build);
      ns.push_back (last.search);
    }
    const double na = bench::median (a), nb = bench::median (b);
    std::printf ("pcl_multigpu (%zuk)%*s %10.1f %10.1f %10.1f %8.4f%%\n", size / 1000, static_cast<int> (20 - std::to_string (size / 1000).size ()), "",
                 na, nb, na + nb, 100 * last.out);
    std::printf ("  normals medians: points upload %.1f ms, grid %.1f ms, kNN + covariance + eigen %.1f ms, rest %.1f ms\n",
                 bench::median (nu), bench::median (ngrid), bench::median (ns),
                 na - bench::median (nu) - bench::median (ngrid) - bench::median (ns));
    std::printf ("  orientation medians: kNN graph %.1f ms, forest + traversal %.1f ms, rest %.1f ms\n",
                 bench::median (g), bench::median (f), nb - bench::median (g) - bench::median (f));
    std::printf ("  first run (a fresh output vector): %.1f ms (normals %.1f, orientation %.1f)\n", cold.normals + cold.orient, cold.normals,
                 cold.orient);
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
  scanQuality (pool, bench::arg (argc, argv, "--data", "../shared/data"), k, ko);
  return 0;
}
