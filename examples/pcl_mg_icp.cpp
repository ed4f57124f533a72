// pcl_mg_icp: register a source cloud to a target on the pcl_multigpu device pool, in the style of PCL's
// pcl_icp. Prints the transform, the fitness, the iterations and the time per iteration; writes the
// aligned source.
//
//   pcl_mg_icp source.{pcd,ply} target.{pcd,ply} aligned.{pcd,ply} [-i 50] [-d 0.05] [--reciprocal |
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
#include "pcl/multigpu/icp.h"

using namespace pcl::console;
namespace mg = pcl::multigpu;
using Cloud = pcl::PointCloud<pcl::PointXYZ>;
using pcl_multigpu_examples::endsWith;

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

} // namespace

int
main (int argc, char** argv)
{
  print_info ("pcl_mg_icp: ICP on the pcl_multigpu device pool. For more information, use: %s -h\n", argv[0]);
  if (find_switch (argc, argv, "-h") || argc < 3) {
    print_info ("Usage: %s source target aligned [-i N] [-d D] [--reciprocal | --bidirectional] [--plane] [--init tx,ty,tz,rx,ry,rz]\n"
                "       %s --demo N aligned.pcd [options]\n"
                "  -i N             maximum iterations (default 50)\n"
                "  -d D             maximum correspondence distance (default 0.05)\n"
                "  --reciprocal     mutual nearest neighbours only\n"
                "  --bidirectional  both clouds in turn query and reference (the union of both directions)\n"
                "  --plane          point-to-plane (target normals estimated on the devices)\n"
                "  --init ...       initial pose of the source: translation, then rotations about x, y, z in degrees\n"
                "  --devices SPEC   cpu, cpu:N, cuda, cuda:0,1, cuda:0xN\n",
                argv[0], argv[0]);
    return argc < 3 ? 1 : 0;
  }
  int iterations = 50, demo_n = 0;
  double max_d = 0.05;
  std::string devices, init;
  parse_argument (argc, argv, "-i", iterations);
  parse_argument (argc, argv, "-d", max_d);
  parse_argument (argc, argv, "--demo", demo_n);
  parse_argument (argc, argv, "--devices", devices);
  parse_argument (argc, argv, "--init", init);
  const std::vector<std::string> files = pcl_multigpu_examples::cloudFiles (argc, argv);
  if (files.size () != (demo_n > 0 ? 1u : 3u)) {
    print_error ("Need %s and an output .pcd or .ply file\n", demo_n > 0 ? "--demo N" : "a source and a target");
    return 1;
  }
  Cloud::Ptr src, tgt;
  Eigen::Matrix4f truth = Eigen::Matrix4f::Identity ();
  if (demo_n > 0) {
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
    src = pcl_multigpu_examples::loadFinite (files[0]);
    tgt = pcl_multigpu_examples::loadFinite (files[1]);
    if (!src || !tgt || src->empty () || tgt->empty ()) {
      print_error ("Could not read %s or %s\n", files[0].c_str (), files[1].c_str ());
      return 1;
    }
    print_info ("Input: %s (%zu points) -> %s (%zu points)\n", files[0].c_str (), src->size (), files[1].c_str (), tgt->size ());
  }
  Eigen::Matrix4f guess = Eigen::Matrix4f::Identity ();
  if (!init.empty ()) {
    float v[6];
    char c;
    std::istringstream is (init);
    if (!(is >> v[0] >> c >> v[1] >> c >> v[2] >> c >> v[3] >> c >> v[4] >> c >> v[5])) {
      print_error ("--init wants tx,ty,tz,rx,ry,rz\n");
      return 1;
    }
    guess = pose (v);
  }
  try {
    mg::DevicePool::Ptr pool = devices.empty () ? mg::defaultDevicePool () : mg::DevicePool::create (devices);
    print_info ("Devices: %s\n", pool->describe ().c_str ());
    mg::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> icp;
    icp.setDevicePool (pool);
    icp.setMaximumIterations (iterations);
    icp.setMaxCorrespondenceDistance (max_d);
    icp.setTransformationEpsilon (1e-10);
    icp.setUseReciprocalCorrespondences (find_switch (argc, argv, "--reciprocal"));
    icp.setUseBidirectionalCorrespondences (find_switch (argc, argv, "--bidirectional"));
    icp.setUsePointToPlane (find_switch (argc, argv, "--plane"));
    TicToc tt;
    tt.tic ();
    icp.setInputTarget (tgt);
    icp.setInputSource (src);
    Cloud aligned;
    icp.align (aligned, guess);
    const double ms = tt.toc ();
    const Eigen::Matrix4f m = icp.getFinalTransformation ();
    double per = 0;
    for (double t : icp.iterationTimes ()) per += t;
    per /= std::max<std::size_t> (1, icp.iterationTimes ().size ());
    print_info ("%s after %d iterations in %.1f ms (%.2f ms per iteration, grids included in the total); fitness %g\n",
                icp.hasConverged () ? "Converged" : "Did not converge", icp.iterations (), ms, per, icp.getFitnessScoreFast (max_d * max_d));
    print_info ("Transform:\n");
    for (int r = 0; r < 4; ++r) print_info ("  %10.6f %10.6f %10.6f %10.6f\n", m (r, 0), m (r, 1), m (r, 2), m (r, 3));
    if (demo_n > 0) {
      const Eigen::Matrix4d d = m.cast<double> ().inverse () * truth.cast<double> ();
      const double deg = std::acos (std::min (1.0, std::max (-1.0, 0.5 * (d.topLeftCorner<3, 3> ().trace () - 1.0)))) * 180.0 / M_PI;
      print_info ("Error against the true pose: %.4f degrees, %.6f in translation\n", deg,
                  (m.block<3, 1> (0, 3) - truth.block<3, 1> (0, 3)).norm ());
    }
    const std::string out = files.back ();
    if ((endsWith (out, ".ply") ? pcl::io::savePLYFileBinary (out, aligned) : pcl::io::savePCDFileBinary (out, aligned)) < 0) {
      print_error ("Could not write %s\n", out.c_str ());
      return 1;
    }
    print_info ("Wrote %s\n", out.c_str ());
  } catch (const std::exception& e) {
    print_error ("%s\n", e.what ());
    return 1;
  }
  return 0;
}
