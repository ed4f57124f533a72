// pcl_mg_smooth: elliptic Gabriel Taubin smoothing of a cloud on the pcl_multigpu device pool, in the
// style of PCL's command-line tools. Every field of the input is kept; only x, y, z change.
//
//   pcl_mg_smooth input.{pcd,ply} output.{pcd,ply} [-k 40] [-alpha 0.65] [-iterations 100]
//                 [-lambda 0.63] [-mu -0.64] [-sigma 0] [--devices SPEC]
//   pcl_mg_smooth --demo N output.pcd [--noise S] ...   (the built-in synthetic scan, with noise S, and the
//                                                       RMS distance to its true surface before and after)
#include <cmath>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include <pcl/PCLPointCloud2.h>
#include <pcl/console/parse.h>
#include <pcl/console/print.h>
#include <pcl/console/time.h>
#include <pcl/conversions.h>
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>
#include <pcl/point_types.h>

#include "synthetic_scan.h"
#include "tool_common.h"
#include "pcl/multigpu/gabriel_taubin_filter.h"

using namespace pcl::console;
namespace mg = pcl::multigpu;
using pcl_multigpu_examples::endsWith;

namespace {

void
printHelp (const char* prog)
{
  print_info ("Elliptic Gabriel Taubin smoothing on the pcl_multigpu device pool.\n\n"
              "Usage: %s input.pcd|ply output.pcd|ply [options]\n"
              "       %s --demo N output.pcd|ply [--noise S] [options]\n\n"
              "Options:\n"
              "  -k K            nearest neighbours the elliptic Gabriel test picks from (default 40)\n"
              "  -alpha A        aspect ratio of the Gabriel ellipsoid, (0, 1] (default 0.65; the paper's runs: 0.25)\n"
              "  -iterations N   Taubin iterations, each a lambda and a mu pass (default 100)\n"
              "  -lambda L       (default 0.63)\n"
              "  -mu M           (default -0.64)\n"
              "  -sigma S        Gaussian weight scale in the cloud's unit; 0: 2 x the mean neighbour distance\n"
              "                  (default); inf: uniform weights\n"
              "  --devices SPEC  cpu, cpu:N, cuda, cuda:0,1, cuda:0xN\n"
              "  --noise S       demo only: noise standard deviation of the synthetic scan (default 0.004)\n",
              prog, prog);
}

double
rmsToScanSurface (const pcl::PointCloud<pcl::PointXYZ>& c)
{
  double s = 0;
#pragma omp parallel for reduction(+ : s) schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (c.size ()); ++i) {
    const double d = pcl_multigpu_examples::scanDistance (&c[static_cast<std::size_t> (i)].x);
    s += d * d;
  }
  return std::sqrt (s / static_cast<double> (c.size ()));
}

} // namespace

int
main (int argc, char** argv)
{
  print_info ("pcl_mg_smooth: elliptic Gabriel Taubin smoothing on the pcl_multigpu device pool. For more information, use: %s -h\n",
              argv[0]);
  if (find_switch (argc, argv, "-h") || argc < 3) {
    printHelp (argv[0]);
    return argc < 3 ? 1 : 0;
  }
  int k = 40, iterations = 100, demo_n = 0;
  float alpha = 0.65f, lambda = 0.63f, mu = -0.64f, noise = 0.004f;
  double sigma = 0.0;
  std::string devices;
  parse_argument (argc, argv, "-k", k);
  parse_argument (argc, argv, "-alpha", alpha);
  parse_argument (argc, argv, "-iterations", iterations);
  parse_argument (argc, argv, "-lambda", lambda);
  parse_argument (argc, argv, "-mu", mu);
  parse_argument (argc, argv, "-sigma", sigma);
  parse_argument (argc, argv, "--demo", demo_n);
  parse_argument (argc, argv, "--noise", noise);
  parse_argument (argc, argv, "--devices", devices);
  const std::vector<std::string> files = pcl_multigpu_examples::cloudFiles (argc, argv);
  if (files.size () != (demo_n > 0 ? 1u : 2u)) {
    print_error ("Need %s and an output .pcd or .ply file\n", demo_n > 0 ? "--demo N" : "an input");
    return 1;
  }
  const std::string out_file = files.back ();

  // The input as a blob (every field), and its xyz as a PointXYZ cloud.
  pcl::PCLPointCloud2 blob;
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  if (demo_n > 0) {
    cloud = pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (demo_n), 42, noise);
    pcl::toPCLPointCloud2 (*cloud, blob);
    print_info ("Input: built-in synthetic scan, %zu points, noise %g (seed 42)\n", cloud->size (), noise);
  } else {
    const int rc = endsWith (files[0], ".ply") ? pcl::io::loadPLYFile (files[0], blob) : pcl::io::loadPCDFile (files[0], blob);
    if (rc < 0 || blob.width * blob.height == 0) {
      print_error ("Could not read %s\n", files[0].c_str ());
      return 1;
    }
    pcl::fromPCLPointCloud2 (blob, *cloud);
    print_info ("Input: %s, %zu points (%s)\n", files[0].c_str (), cloud->size (), pcl::getFieldsList (blob).c_str ());
  }
  try {
    mg::DevicePool::Ptr pool = devices.empty () ? mg::defaultDevicePool () : mg::DevicePool::create (devices);
    print_info ("Devices: %s\n", pool->describe ().c_str ());
    mg::GabrielTaubinFilter<pcl::PointXYZ> f;
    f.setDevicePool (pool);
    f.setInputCloud (cloud);
    f.setKSearch (k);
    f.setAlpha (alpha);
    f.setIterations (iterations);
    f.setLambda (lambda);
    f.setMu (mu);
    f.setSigma (sigma);
    f.setProgressCallback ([] (int done, int total) {
      const int width = 40, filled = total ? width * done / total : width;
      std::fprintf (stderr, "\r  [%s%s] %3d%%", std::string (static_cast<std::size_t> (filled), '=').c_str (),
                    std::string (static_cast<std::size_t> (width - filled), ' ').c_str (), total ? 100 * done / total : 100);
      if (done == total) std::fprintf (stderr, "\n");
    });
    pcl::PointCloud<pcl::PointXYZ> out;
    TicToc tt;
    tt.tic ();
    f.filter (out);
    const double ms = tt.toc ();
    const mg::SmoothTimings& t = f.getTimings ();
    print_info ("Smoothed in %.1f ms: grid %.1f, kNN + elliptic Gabriel %.1f, %d iterations %.1f (%.3f ms/pass), exchange %.1f ms\n", ms,
                t.index_ms, t.gabriel_ms, iterations, t.wall_ms, t.passes ? t.smooth_ms / static_cast<double> (t.passes) : 0.0,
                t.exchange_ms);
    print_info ("  %.2f neighbours per point, sigma %g\n", static_cast<double> (f.getEdges ()) / std::max<std::size_t> (1, cloud->size ()),
                f.getSigmaUsed ());
    if (demo_n > 0)
      print_info ("RMS distance to the true surface: %.6f before, %.6f after (%.2fx closer)\n", rmsToScanSurface (*cloud),
                  rmsToScanSurface (out), rmsToScanSurface (*cloud) / rmsToScanSurface (out));
    // Write xyz back into the blob: every other field as read.
    int fx = -1, fy = -1, fz = -1;
    for (std::size_t i = 0; i < blob.fields.size (); ++i) {
      const auto& fd = blob.fields[i];
      if (fd.datatype != pcl::PCLPointField::FLOAT32) continue;
      if (fd.name == "x") fx = static_cast<int> (fd.offset);
      if (fd.name == "y") fy = static_cast<int> (fd.offset);
      if (fd.name == "z") fz = static_cast<int> (fd.offset);
    }
    if (fx < 0 || fy < 0 || fz < 0) throw std::runtime_error ("the input has no float x, y, z fields");
    for (std::size_t i = 0; i < out.size (); ++i) {
      std::uint8_t* p = &blob.data[i * blob.point_step];
      std::memcpy (p + fx, &out[i].x, 4);
      std::memcpy (p + fy, &out[i].y, 4);
      std::memcpy (p + fz, &out[i].z, 4);
    }
    const int wrc = endsWith (out_file, ".ply") ? pcl::io::savePLYFile (out_file, blob, Eigen::Vector4f::Zero (),
                                                                       Eigen::Quaternionf::Identity (), true)
                                                : pcl::io::savePCDFile (out_file, blob, Eigen::Vector4f::Zero (),
                                                                       Eigen::Quaternionf::Identity (), true);
    if (wrc < 0) {
      print_error ("Could not write %s\n", out_file.c_str ());
      return 1;
    }
    print_info ("Wrote %s\n", out_file.c_str ());
  } catch (const std::exception& e) {
    print_error ("%s\n", e.what ());
    return 1;
  }
  return 0;
}
