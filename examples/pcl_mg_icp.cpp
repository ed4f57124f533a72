// pcl_mg_icp: register a source cloud to a target on the pcl_multigpu device pool, in the style of PCL's
// pcl_icp. Prints the transform, the fitness, the iterations and the time per iteration; writes the
// aligned source.
//
//   pcl_mg_icp source target aligned.{pcd,ply} (inputs .pcd, .ply, .xyz, .off) [-i 50] [-d 0.05] [--reciprocal |
//              --bidirectional] [--plane] [--init tx,ty,tz,rx,ry,rz (degrees)] [--devices SPEC]
//   pcl_mg_icp --demo N aligned.pcd ...   (two built-in synthetic views, the second moved by a known pose)
#include <cmath>
#include <cstdio>
#include <cstring>
#include <sstream>
#include <string>
#include <vector>

#include <pcl/common/point_tests.h>
#include <pcl/common/transforms.h>
#include <pcl/console/parse.h>
#include <pcl/console/print.h>
#include <pcl/console/time.h>
#include <pcl/filters/filter.h>
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>
#include <pcl/point_types.h>

#include "synthetic_scan.h"
#include "tool_common.h"
#include "tool_progress.h"
#include "pcl/multigpu/icp.h"

using namespace pcl::console;
namespace mg = pcl::multigpu;
namespace ex = pcl_multigpu_examples;
using Cloud = pcl::PointCloud<pcl::PointXYZ>;

namespace {

Eigen::Matrix4f
pose (const float v[6])
{
  Eigen::Matrix4f m = Eigen::Matrix4f::Identity ();
  const float d = 3.14159265f / 180.f;
  m.topLeftCorner<3, 3> () = (Eigen::AngleAxisf (v[5] * d, Eigen::Vector3f::UnitZ ()) * Eigen::AngleAxisf (v[4] * d, Eigen::Vector3f::UnitY ()) *
                              Eigen::AngleAxisf (v[3] * d, Eigen::Vector3f::UnitX ()))
                                 .toRotationMatrix ();
  m.block<3, 1> (0, 3) = Eigen::Vector3f (v[0], v[1], v[2]);
  return m;
}

std::string
helpText (const std::string& prog)
{
  return "ICP on the pcl_multigpu device pool: registers a source cloud to a target, prints the transform, the\n"
         "fitness, the iterations and the time per iteration, and writes the aligned source (its finite points).\n\n"
         "Usage: " + prog + " source target aligned.pcd|ply [options]\n"
         "       " + prog + " --demo N aligned.pcd|ply [options]   (two built-in synthetic views of N points)\n\n"
         "Options:\n"
         "  -i N             maximum iterations, 0 <= N <= 1000000 (default 50)\n"
         "  -d D             maximum correspondence distance, D > 0 (default 0.05)\n"
         "  --reciprocal     mutual nearest neighbours only: the rule for scans that overlap in part (two views)\n"
         "  --bidirectional  both clouds in turn query and reference (the union of both directions): for clouds\n"
         "                   that each lie within the other's coverage; on partial overlaps it pulls toward the\n"
         "                   edges (bench/icp_modes: 1.4 degrees off on the bunny's views, reciprocal 0.06)\n"
         "  --plane          point-to-plane (target normals estimated on the devices)\n"
         "  --init tx,ty,tz,rx,ry,rz  initial pose of the source: translation, then rotations about x, y, z in\n"
         "                   degrees\n"
         "  --devices SPEC   cpu, cpu:N, cuda, cuda:0,1, cuda:0xN\n"
         "  --demo N         no input files: two views of a synthetic scan of N points, 100 <= N <= 100000000\n"
         "  -h, --help       this help\n"
         "Each cloud needs at least 3 distinct finite points; a run where fewer than 3 pairs lie within -d is an\n"
         "error (exit 1), as PCL's ICP reports no correspondences.\n" +
         ex::helpFooter ();
}

/** \brief Whether the cloud holds at least 3 distinct points: fewer give no rigid solve (ICP needs 3
 *  correspondences), and PCL's ICP would report "did not converge after 0 iterations" with exit 0. */
bool
hasThreeDistinct (const Cloud& c)
{
  if (c.empty ()) return false;
  const pcl::PointXYZ& a = c[0];
  const pcl::PointXYZ* b = nullptr;
  auto same = [] (const pcl::PointXYZ& p, const pcl::PointXYZ& q) { return p.x == q.x && p.y == q.y && p.z == q.z; };
  for (const auto& p : c) {
    if (same (p, a)) continue;
    if (!b) b = &p;
    else if (!same (p, *b)) return true;
  }
  return false;
}

int
run (int argc, char** argv)
{
  ex::ArgParser args (argc, argv, helpText (ex::toolName ()));
  int iterations = 50, demo_n = 0;
  double max_d = 0.05;
  std::string devices, init;
  bool reciprocal = false, bidirectional = false, plane = false;
  args.addInt ("-i", iterations, 0, 1000000);
  args.addReal ("-d", max_d, 0.0, false);
  args.addInt ("--demo", demo_n, 100, 100000000);
  args.addString ("--devices", devices);
  args.addString ("--init", init, [] (const std::string& v) {
    std::vector<double> t;
    return ex::parseRealList (v, 6, t) ? std::string () : "wants tx,ty,tz,rx,ry,rz (six finite numbers), got '" + v + "'";
  });
  args.addSwitch ("--reciprocal", reciprocal);
  args.addSwitch ("--bidirectional", bidirectional);
  args.addSwitch ("--plane", plane);
  if (!ex::parseToolArgs (args, {"the source file", "the target file", "the output file"}, {"the output file"})) return 0;
  const bool demo = args.given ("--demo");
  if (reciprocal && bidirectional) throw ex::UsageError ("give --reciprocal or --bidirectional, not both");
  const std::string out = args.positional ().back ();
  ex::checkOutputPath (out, {".pcd", ".ply"});
  print_info ("pcl_mg_icp: ICP on the pcl_multigpu device pool. For more information, use: %s -h\n", argv[0]);
  mg::DevicePool::Ptr pool = ex::makePool (devices);
  Cloud::Ptr src, tgt;
  Eigen::Matrix4f truth = Eigen::Matrix4f::Identity ();
  if (demo) {
    // Two views of the synthetic scan, 60% overlap, the source moved by a known pose.
    Cloud::Ptr a = pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (demo_n), 1), b = pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (demo_n), 2);
    tgt.reset (new Cloud);
    Cloud::Ptr s (new Cloud);
    for (const auto& p : *a)
      if (p.x > -0.4f) tgt->push_back (p);
    for (const auto& p : *b)
      if (p.x < 0.4f) s->push_back (p);
    const float v[6] = {0.02f, -0.01f, 0.015f, 2.f, -3.f, 4.f};
    truth = pose (v);
    src.reset (new Cloud);
    pcl::transformPointCloud (*s, *src, Eigen::Matrix4f (truth.inverse ()));
    print_info ("Input: two views of the built-in synthetic scan, %zu and %zu points; true pose: 2, -3, 4 degrees, (0.02, -0.01, 0.015)\n",
                src->size (), tgt->size ());
  } else {
    const auto& files = args.positional ();
    src = ex::loadCloud (files[0]).finite;
    tgt = ex::loadCloud (files[1]).finite;
    for (int i = 0; i < 2; ++i) {
      const Cloud& c = i ? *tgt : *src;
      if (hasThreeDistinct (c)) continue;
      const std::size_t m = c.size ();
      throw ex::ToolError (files[static_cast<std::size_t> (i)] + ": ICP needs at least 3 distinct finite points, the " + (i ? "target" : "source") +
                           " has " + (m < 3 ? std::to_string (m) + (m == 1 ? " point" : " points") : "fewer than 3 distinct ones") +
                           ": fewer than 3 correspondences are possible, no pose");
    }
    print_info ("Input: %s (%zu points) -> %s (%zu points)\n", files[0].c_str (), src->size (), files[1].c_str (), tgt->size ());
  }
  Eigen::Matrix4f guess = Eigen::Matrix4f::Identity ();
  if (!init.empty ()) {
    std::vector<double> t;
    ex::parseRealList (init, 6, t);
    float v[6];
    for (int i = 0; i < 6; ++i) v[i] = static_cast<float> (t[static_cast<std::size_t> (i)]);
    guess = pose (v);
  }
  {
    print_info ("Devices: %s\n", pool->describe ().c_str ());
    mg::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> icp;
    icp.setDevicePool (pool);
    icp.setMaximumIterations (iterations);
    icp.setMaxCorrespondenceDistance (max_d);
    icp.setTransformationEpsilon (1e-10);
    icp.setUseReciprocalCorrespondences (reciprocal);
    icp.setUseBidirectionalCorrespondences (bidirectional);
    icp.setUsePointToPlane (plane);
    TicToc tt;
    tt.tic ();
    icp.setInputTarget (tgt);
    icp.setInputSource (src);
    Cloud aligned;
    // A bar of the iterations on a terminal once ICP has run two seconds (tool_progress.h).
    ex::Stage stage ("ICP");
    icp.setIterationCallback (stage.intCallback ());
    // The class reports too few pairs with PCL_ERROR: held, so that the tool says it in its own one line.
    ex::CapturedStderr said;
    icp.align (aligned, guess);
    icp.setIterationCallback (nullptr);
    const double ms = tt.toc ();
    if (icp.getConvergeCriteria ()->getConvergenceState () ==
        pcl::registration::DefaultConvergenceCriteria<float>::CONVERGENCE_CRITERIA_NO_CORRESPONDENCES) {
      said.text ();
      char d[32];
      std::snprintf (d, sizeof (d), "%g", max_d);
      const auto& f = args.positional ();
      const std::string between = demo ? "the two demo views" : f[0] + " and " + f[1];
      const int it = icp.iterations ();
      throw ex::ToolError ("ICP found fewer than 3 correspondences between " + between + " within -d " + d +
                           (it == 0 ? std::string (" at the first iteration") : " after " + std::to_string (it) + (it == 1 ? " iteration" : " iterations")) +
                           ": no pose; try a larger -d or a better --init");
    }
    said.release ();
    stage.end (ex::formatted ("ICP: %d iterations in %.1f ms", icp.iterations (), ms));
    const Eigen::Matrix4f m = icp.getFinalTransformation ();
    double per = 0;
    for (double t : icp.iterationTimes ()) per += t;
    per /= std::max<std::size_t> (1, icp.iterationTimes ().size ());
    print_info ("%s after %d iterations in %.1f ms (%.2f ms per iteration, grids included in the total)\n",
                icp.hasConverged () ? "Converged" : "Did not converge", icp.iterations (), ms, per);
    // PCL's getFitnessScore() (its default max_range: every source point), then the same over the pairs
    // within -d, which leaves out the points outside the overlap.
    print_info ("Fitness (pcl::Registration::getFitnessScore(): mean squared distance from the aligned source to its "
                "nearest target point): %g; over the pairs within -d: %g\n",
                icp.getFitnessScoreFast (), icp.getFitnessScoreFast (max_d * max_d));
    print_info ("Transform:\n");
    for (int r = 0; r < 4; ++r) print_info ("  %10.6f %10.6f %10.6f %10.6f\n", m (r, 0), m (r, 1), m (r, 2), m (r, 3));
    if (demo) {
      const Eigen::Matrix4d d = m.cast<double> ().inverse () * truth.cast<double> ();
      const double deg = std::acos (std::min (1.0, std::max (-1.0, 0.5 * (d.topLeftCorner<3, 3> ().trace () - 1.0)))) * 180.0 / M_PI;
      print_info ("Error against the true pose: %.4f degrees, %.6f in translation\n", deg,
                  (m.block<3, 1> (0, 3) - truth.block<3, 1> (0, 3)).norm ());
    }
    ex::saveCloud (out, aligned);
    print_info ("Wrote %s\n", out.c_str ());
  }
  return 0;
}

} // namespace

int
main (int argc, char** argv)
{
  return pcl_multigpu_examples::runTool (argc, argv, [&] { return run (argc, argv); });
}
