// Elliptic Gabriel Taubin smoothing benchmark: the paper's Table 2 setting (100.8M points, 500 iterations,
// alpha = 0.25) on a seeded noisy sphere, with the kNN + EGN, the passes and the exchange timed apart, and
// the achieved bandwidth of a pass; pcl::MovingLeastSquares and the filter side by side on a smaller input.
//
//   smoothing [--n 100827698] [--iterations 500] [--alpha 0.25] [--k 40] [--devices SPEC]...
//             [--mls-n 200000] [--no-mls] [--portable: SmoothArithmetic::Portable on CUDA]
//   smoothing --sigma-sweep [--devices SPEC]    (how the default sigma was chosen)
//
// Bytes of a pass (METHOD.md: count first): every point is read (16 B) and written (16 B), its row header
// read (8 B), each edge's index read (2 B as a 16-bit delta, 4 B in the rare wide rows) and its neighbour's
// point gathered (16 B; mostly from cache, the points being in cell order). "compulsory" counts what must come from DRAM at least (points, offsets,
// indices); "with gathers" adds one 16-B read per edge.
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/search/kdtree.h>
#include <pcl/surface/mls.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include "bench_common.h"
#include "bench_inputs.h"
#include "pcl/multigpu/gabriel_taubin_filter.h"
#include "pcl_multigpu/smoothing/taubin_smoother.h"

using namespace pcl::multigpu;

namespace {

double
nowMs ()
{
  return std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now ().time_since_epoch ()).count ();
}

double
sphereRms (const float* xyz, std::size_t n, std::size_t stride_floats)
{
  double s = 0;
#pragma omp parallel for reduction(+ : s) schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
    const float* p = xyz + static_cast<std::size_t> (i) * stride_floats;
    const double d = std::sqrt (double (p[0]) * p[0] + double (p[1]) * p[1] + double (p[2]) * p[2]) - 1.0;
    s += d * d;
  }
  return std::sqrt (s / static_cast<double> (n));
}

void
runEngine (const std::string& spec, std::size_t n, int k, float alpha, int iterations, bool portable)
{
  const float spacing = std::sqrt (4.f * 3.14159265f / static_cast<float> (n));
  const float noise = spacing; // noise of the order of the sample spacing, as in a scan
  std::vector<float> xyz = bench::noisySphere (n, noise, 42);
  const double rms0 = sphereRms (xyz.data (), n, 3);
  DevicePool::Ptr pool = DevicePool::create (spec);
  TaubinSmoother s (pool);
  if (portable) s.setArithmetic (pcl::multigpu::SmoothArithmetic::Portable); // the CPU backend's 2^x on CUDA
  double t0 = nowMs ();
  s.build (xyz.data (), n, 12, k, alpha);
  const double build_ms = nowMs () - t0;
  const SmoothTimings bt = s.timings ();
  // Each logical device's buffers (DevicePool::memoryUse): the most held during build(), and what stays
  // for the passes.
  std::vector<DevicePool::MemoryUse> built (pool->size ());
  for (std::size_t d = 0; d < pool->size (); ++d) built[d] = pool->memoryUse (d);
  // Warm-up: a few iterations (then back to the input), then the timed run.
  s.smooth (2, 0.63f, -0.64f);
  s.reset ();
  t0 = nowMs ();
  int last = -1;
  s.smooth (iterations, 0.63f, -0.64f, 0.0, [&] (int done, int total) {
    const int pct = static_cast<int> (100.0 * done / std::max (1, total));
    if (pct / 10 != last / 10) std::fprintf (stderr, "\r  smoothing %3d%%", pct);
    last = pct;
  });
  std::fprintf (stderr, "\n");
  const double smooth_wall = nowMs () - t0;
  const SmoothTimings& st = s.timings ();
  t0 = nowMs ();
  s.result (xyz.data (), 12);
  const double download_ms = nowMs () - t0;
  const double rms1 = sphereRms (xyz.data (), n, 3);
  const double passes = static_cast<double> (st.passes);
  const double pass_ms = passes ? st.smooth_ms / passes : 0.0;
  const double nv = static_cast<double> (s.validSize ()), e = static_cast<double> (s.edges ()), wide = static_cast<double> (s.wideEdges ());
  const double compulsory = nv * (16 + 16 + 8) + (e - wide) * 2 + wide * 4, gathers = compulsory + e * 16;
  std::printf ("smoothing %s n=%zu k=%d alpha=%.2f iterations=%d edges/pt=%.2f sigma=%.3g\n", pool->describe ().c_str (), n, k,
               alpha, iterations, e / std::max (1.0, nv), TaubinSmoother::kDefaultSigmaFactor * s.meanEdgeLength ());
  std::printf ("  neighbour lists: %.1f%% of the edges in 32-bit rows, the rest 16-bit deltas\n", 100.0 * wide / std::max (1.0, e));
  std::printf ("  build %.0f ms (grid %.0f, kNN+EGN %.0f, exchange plan %.0f); halo %zu points/pass%s\n", build_ms, bt.index_ms,
               bt.gabriel_ms, bt.plan_ms, st.halo_points, st.staged ? " (staged through host)" : "");
  std::printf ("  smoothing: %.0f ms device (%.3f ms/pass), %.0f ms wall, exchange %.1f ms (%.1f%% of the passes); "
               "result download %.0f ms\n",
               st.smooth_ms, pass_ms, smooth_wall, st.exchange_ms, st.smooth_ms > 0 ? 100.0 * st.exchange_ms / st.smooth_ms : 0.0,
               download_ms);
  std::printf ("  pass bytes: %.2f GB compulsory (%.0f GB/s), %.2f GB with gathers (%.0f GB/s)\n", compulsory * 1e-9,
               pass_ms > 0 ? compulsory / pass_ms * 1e-6 : 0.0, gathers * 1e-9, pass_ms > 0 ? gathers / pass_ms * 1e-6 : 0.0);
  std::printf ("  total (build + smoothing wall + download): %.0f ms; RMS distance to the sphere %.3g -> %.3g (%.2fx)\n",
               build_ms + smooth_wall + download_ms, rms0, rms1, rms0 / std::max (1e-30, rms1));
  double peak = 0, held = 0;
  std::string each;
  for (std::size_t d = 0; d < pool->size (); ++d) {
    peak = std::max (peak, built[d].peak * 1e-9);
    held = std::max (held, built[d].current * 1e-9);
    char b[64];
    std::snprintf (b, sizeof b, "%s%.2f/%.2f", d ? ", " : "", built[d].peak * 1e-9, built[d].current * 1e-9);
    each += b;
  }
  std::printf ("  memory a device (the library's buffers): peak %.2f GB in build(), %.2f GB held for the passes (devices, peak/held GB: %s)\n",
               peak, held, each.c_str ());
}

void
runMls (std::size_t n)
{
  const float spacing = std::sqrt (4.f * 3.14159265f / static_cast<float> (n));
  const std::vector<float> xyz = bench::noisySphere (n, spacing, 7);
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  cloud->resize (n);
  for (std::size_t i = 0; i < n; ++i) (*cloud)[i] = pcl::PointXYZ (xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]);
  const double rms0 = sphereRms (&(*cloud)[0].x, n, 4);
  // MovingLeastSquares: order-2 projection, radius covering about 40 neighbours (as k = 40 here).
  pcl::MovingLeastSquares<pcl::PointXYZ, pcl::PointXYZ> mls;
  mls.setInputCloud (cloud);
  mls.setSearchMethod (pcl::search::KdTree<pcl::PointXYZ>::Ptr (new pcl::search::KdTree<pcl::PointXYZ>));
  mls.setSearchRadius (spacing * std::sqrt (40.f / 3.14159265f));
  mls.setPolynomialOrder (2);
  mls.setNumberOfThreads (0);
  pcl::PointCloud<pcl::PointXYZ> out_mls;
  double t0 = nowMs ();
  mls.process (out_mls);
  const double mls_ms = nowMs () - t0;
  const double rms_mls = sphereRms (&out_mls[0].x, out_mls.size (), 4);
  GabrielTaubinFilter<pcl::PointXYZ> f;
  f.setInputCloud (cloud);
  pcl::PointCloud<pcl::PointXYZ> out_egt;
  t0 = nowMs ();
  f.filter (out_egt);
  const double egt_ms = nowMs () - t0;
  const double rms_egt = sphereRms (&out_egt[0].x, out_egt.size (), 4);
  std::printf ("peers n=%zu noisy sphere, RMS distance %.3g:\n", n, rms0);
  std::printf ("  pcl::MovingLeastSquares (order 2, radius %.3g, all threads): %.0f ms, RMS %.3g (%.2fx)\n", mls.getSearchRadius (),
               mls_ms, rms_mls, rms0 / rms_mls);
  std::printf ("  GabrielTaubinFilter (k 40, alpha %.2f, %d iterations, %s): %.0f ms, RMS %.3g (%.2fx); %.1fx faster than MLS\n",
               f.getAlpha (), f.getIterations (), defaultDevicePool ()->describe ().c_str (), egt_ms, rms_egt, rms0 / rms_egt,
               mls_ms / egt_ms);
}

/** \brief The default sigma: RMS after 100 iterations on noisy spheres for several sigma factors. */
void
sigmaSweep (const std::string& spec)
{
  const std::size_t n = 50000;
  DevicePool::Ptr pool = DevicePool::create (spec);
  std::printf ("sigma sweep: %zu-point unit sphere, k 40, 100 iterations, RMS distance after (before -> after, x)\n", n);
  for (float alpha : {0.65f, 0.25f})
    for (float noise : {0.01f, 0.04f}) { // 0.5% and 2% of the diameter
      const std::vector<float> xyz = bench::noisySphere (n, noise, 5);
      const double rms0 = sphereRms (xyz.data (), n, 3);
      TaubinSmoother s (pool);
      s.build (xyz.data (), n, 12, 40, alpha);
      std::printf ("  alpha %.2f noise %.1f%% (RMS %.4f):", alpha, 100 * noise / 2, rms0);
      for (double factor : {1.0, 1.5, 2.0, 3.0, double (INFINITY)}) {
        s.reset ();
        s.smooth (100, 0.63f, -0.64f, factor * s.meanEdgeLength ());
        std::vector<float> out = xyz;
        s.result (out.data (), 12);
        std::printf ("  %gx: %.2fx", factor, rms0 / sphereRms (out.data (), n, 3));
      }
      std::printf ("\n");
    }
}

} // namespace

int
main (int argc, char** argv)
{
  const std::size_t n = std::stoull (bench::arg (argc, argv, "--n", "100827698"));
  const int iterations = std::stoi (bench::arg (argc, argv, "--iterations", "500"));
  const float alpha = std::stof (bench::arg (argc, argv, "--alpha", "0.25"));
  const int k = std::stoi (bench::arg (argc, argv, "--k", "40"));
  std::vector<std::string> specs;
  for (int i = 1; i + 1 < argc; ++i)
    if (std::string (argv[i]) == "--devices") specs.push_back (argv[i + 1]);
  if (specs.empty ()) specs.push_back (defaultDevicePool ()->describe ().rfind ("cuda", 0) == 0 ? "cuda:0" : "cpu");
  try {
    if (bench::flag (argc, argv, "--sigma-sweep")) {
      sigmaSweep (specs[0]);
      return 0;
    }
    for (const std::string& spec : specs) runEngine (spec, n, k, alpha, iterations, bench::flag (argc, argv, "--portable"));
    if (!bench::flag (argc, argv, "--no-mls")) runMls (std::stoull (bench::arg (argc, argv, "--mls-n", "200000")));
  } catch (const std::exception& e) {
    std::fprintf (stderr, "smoothing: %s\n", e.what ());
    return 1;
  }
  return 0;
}
