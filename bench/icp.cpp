// ICP benchmark: the paper's Table 3 setting (two range images of 14.35M and 8.80M points, bidirectional,
// eight iterations) on a seeded synthetic pair (two overlapping partial views of one relief surface, the
// second moved by a known pose), then pcl::IterativeClosestPoint side by side on smaller pairs.
//
//   icp [--source 14351437] [--target 8796817] [--iterations 8] [--devices SPEC]... [--peer-sizes 1000000,4000000]
//       [--no-peers]
//
// Count first (METHOD.md): an iteration is one 1-NN query per source point against the target grid and,
// bidirectional, one per target point against the source grid plus a check query each, then a reduction
// of 17 doubles per pair; no cloud is transformed or copied.
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/registration/icp.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <sstream>
#include <string>
#include <vector>

#include "bench_common.h"
#include "bench_inputs.h"
#include "pcl/multigpu/icp.h"

using namespace pcl::multigpu;
using Cloud = pcl::PointCloud<pcl::PointXYZ>;

namespace {

double
nowMs ()
{
  return std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now ().time_since_epoch ()).count ();
}

double
poseErrorDeg (const Eigen::Matrix4f& a)
{
  const Eigen::Matrix4d d = a.cast<double> ().inverse () * bench::reliefPose ().cast<double> ();
  return std::acos (std::min (1.0, std::max (-1.0, 0.5 * (d.topLeftCorner<3, 3> ().trace () - 1.0)))) * 180.0 / M_PI;
}

void
runEngine (const std::string& spec, std::size_t ns, std::size_t nt, int iterations)
{
  Cloud::Ptr src, tgt;
  bench::reliefPair (ns, nt, src, tgt);
  DevicePool::Ptr pool = DevicePool::create (spec);
  MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> icp;
  icp.setDevicePool (pool);
  icp.setUseBidirectionalCorrespondences (true);
  icp.setMaximumIterations (iterations);
  icp.setMaxCorrespondenceDistance (0.02);
  icp.setTransformationEpsilon (1e-12);
  icp.setEuclideanFitnessEpsilon (-1.0); // run every iteration
  double t0 = nowMs ();
  icp.setInputTarget (tgt);
  icp.setInputSource (src);
  Cloud out;
  icp.align (out); // first align: builds the device grids (and warms up)
  const double first = nowMs () - t0;
  t0 = nowMs ();
  icp.align (out);
  const double second = nowMs () - t0;
  const std::vector<double>& it = icp.iterationTimes ();
  const std::vector<double>& its = icp.iterationSearchTimes ();
  std::ostringstream per, split;
  for (double m : it) per << " " << static_cast<int> (std::lround (m));
  double solve_max = 0.0;
  for (std::size_t i = 0; i < it.size () && i < its.size (); ++i) {
    split << " " << static_cast<int> (std::lround (its[i]));
    solve_max = std::max (solve_max, it[i] - its[i]);
  }
  std::printf ("icp %s source %zu target %zu bidirectional, %d iterations: first align %.0f ms (grids included), second %.0f ms\n",
               pool->describe ().c_str (), ns, nt, iterations, first, second);
  std::printf ("  per iteration (ms):%s; median %.1f ms; %zu pairs at the end; pose error %.4f deg; converged %d\n",
               per.str ().c_str (), bench::median (it), icp.lastCorrespondenceCount (), poseErrorDeg (icp.getFinalTransformation ()),
               icp.hasConverged () ? 1 : 0);
  std::printf ("  per iteration, kNN + sums on the devices (ms):%s; solve on the host at most %.3f ms\n", split.str ().c_str (), solve_max);
}

void
runPeers (const std::vector<std::size_t>& sizes, int iterations)
{
  for (std::size_t n : sizes) {
    Cloud::Ptr src, tgt;
    bench::reliefPair (n, n, src, tgt);
    double ms[2];
    Eigen::Matrix4f m[2];
    for (int k = 0; k < 2; ++k) {
      std::unique_ptr<pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ>> icp;
      if (k == 0) icp.reset (new pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ>);
      else icp.reset (new MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ>);
      icp->setMaximumIterations (iterations);
      icp->setMaxCorrespondenceDistance (0.02);
      icp->setTransformationEpsilon (1e-12);
      icp->setEuclideanFitnessEpsilon (-1.0);
      const double t0 = nowMs ();
      icp->setInputTarget (tgt);
      icp->setInputSource (src);
      Cloud out;
      icp->align (out);
      ms[k] = nowMs () - t0;
      m[k] = icp->getFinalTransformation ();
    }
    std::printf ("peers %zu / %zu one-way, %d iterations (target indexing included): pcl::IterativeClosestPoint %.0f ms, "
                 "MultiGpuIcp %.0f ms (%s): %.1fx; max matrix difference %.2e; pose errors %.4f / %.4f deg\n",
                 n, n, iterations, ms[0], ms[1], defaultDevicePool ()->describe ().c_str (), ms[0] / ms[1],
                 (m[0] - m[1]).cwiseAbs ().maxCoeff (), poseErrorDeg (m[0]), poseErrorDeg (m[1]));
  }
}

} // namespace

int
main (int argc, char** argv)
{
  const std::size_t ns = std::stoull (bench::arg (argc, argv, "--source", "14351437"));
  const std::size_t nt = std::stoull (bench::arg (argc, argv, "--target", "8796817"));
  const int iterations = std::stoi (bench::arg (argc, argv, "--iterations", "8"));
  std::vector<std::string> specs;
  for (int i = 1; i + 1 < argc; ++i)
    if (std::string (argv[i]) == "--devices") specs.push_back (argv[i + 1]);
  if (specs.empty ()) specs.push_back (defaultDevicePool ()->describe ().rfind ("cuda", 0) == 0 ? "cuda:0" : "cpu");
  std::vector<std::size_t> sizes;
  std::stringstream ss (bench::arg (argc, argv, "--peer-sizes", "1000000,4000000"));
  for (std::string item; std::getline (ss, item, ',');) sizes.push_back (std::stoull (item));
  try {
    for (const std::string& spec : specs) runEngine (spec, ns, nt, iterations);
    if (!bench::flag (argc, argv, "--no-peers")) runPeers (sizes, iterations);
  } catch (const std::exception& e) {
    std::fprintf (stderr, "icp: %s\n", e.what ());
    return 1;
  }
  return 0;
}
