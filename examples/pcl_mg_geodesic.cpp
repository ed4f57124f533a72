// pcl_mg_geodesic: the locally shortest path between two points of a raw cloud (no triangulation), written
// as a PLY polyline (vertices + edges), with its length and geodesic curvature.
//
//   pcl_mg_geodesic input.{pcd,ply} path.ply -from I|x,y,z -to J|x,y,z [-k 30] [-alpha 0.65] [--devices SPEC]
//   pcl_mg_geodesic --demo N path.ply ...     (the built-in synthetic scan, corner to corner)
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include <pcl/console/parse.h>
#include <pcl/console/print.h>
#include <pcl/console/time.h>
#include <pcl/filters/filter.h>
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>
#include <pcl/point_types.h>

#include "synthetic_scan.h"
#include "tool_common.h"
#include "pcl/multigpu/geodesic_path.h"

using namespace pcl::console;
namespace mg = pcl::multigpu;
using Cloud = pcl::PointCloud<pcl::PointXYZ>;
using pcl_multigpu_examples::endsWith;

namespace {

/** \brief An index, or x,y,z (then the nearest cloud point). */
bool
parseEnd (const std::string& s, const Cloud& c, int& index)
{
  float v[3];
  char c1, c2;
  std::istringstream is (s);
  if ((is >> v[0] >> c1 >> v[1] >> c2 >> v[2]) && c1 == ',' && c2 == ',') {
    float best = INFINITY;
    for (std::size_t i = 0; i < c.size (); ++i) {
      const float d = (c[i].x - v[0]) * (c[i].x - v[0]) + (c[i].y - v[1]) * (c[i].y - v[1]) + (c[i].z - v[2]) * (c[i].z - v[2]);
      if (d < best) {
        best = d;
        index = static_cast<int> (i);
      }
    }
    return std::isfinite (best);
  }
  std::istringstream is2 (s);
  return static_cast<bool> (is2 >> index) && index >= 0 && static_cast<std::size_t> (index) < c.size ();
}

} // namespace

int
main (int argc, char** argv)
{
  print_info ("pcl_mg_geodesic: geodesic paths on raw point clouds. For more information, use: %s -h\n", argv[0]);
  if (find_switch (argc, argv, "-h") || argc < 3) {
    print_info ("Usage: %s input.pcd|ply path.ply -from I|x,y,z -to J|x,y,z [-k 30] [-alpha 0.65] [--devices SPEC]\n"
                "       (the input's normals are used when it has normal_x/y/z fields, else estimated)\n"
                "       %s --demo N path.ply\n",
                argv[0], argv[0]);
    return argc < 3 ? 1 : 0;
  }
  int k = 30, demo_n = 0;
  float alpha = 0.65f;
  std::string from, to, devices;
  parse_argument (argc, argv, "-k", k);
  parse_argument (argc, argv, "-alpha", alpha);
  parse_argument (argc, argv, "-from", from);
  parse_argument (argc, argv, "-to", to);
  parse_argument (argc, argv, "--demo", demo_n);
  parse_argument (argc, argv, "--devices", devices);
  const std::vector<std::string> files = pcl_multigpu_examples::cloudFiles (argc, argv);
  if (files.size () != (demo_n > 0 ? 1u : 2u)) {
    print_error ("Need %s and an output .ply file\n", demo_n > 0 ? "--demo N" : "an input");
    return 1;
  }
  Cloud::Ptr cloud (new Cloud);
  pcl::PointCloud<pcl::Normal>::Ptr normals; // the file's, when it has some (else estimated)
  if (demo_n > 0) {
    cloud = pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (demo_n), 42);
    if (from.empty ()) from = "-0.9,-0.5,0";
    if (to.empty ()) to = "0.9,0.5,0";
    print_info ("Input: built-in synthetic scan, %zu points (seed 42)\n", cloud->size ());
  } else {
    cloud = pcl_multigpu_examples::loadFinite (files[0], &normals);
    if (!cloud || cloud->empty ()) {
      print_error ("Could not read %s\n", files[0].c_str ());
      return 1;
    }
    print_info ("Input: %s, %zu finite points%s\n", files[0].c_str (), cloud->size (), normals ? ", with normals" : "");
  }
  int a = -1, b = -1;
  if (!parseEnd (from, *cloud, a) || !parseEnd (to, *cloud, b)) {
    print_error ("-from and -to want a point index or x,y,z\n");
    return 1;
  }
  try {
    mg::DevicePool::Ptr pool = devices.empty () ? mg::defaultDevicePool () : mg::DevicePool::create (devices);
    print_info ("Devices: %s\n", pool->describe ().c_str ());
    mg::GeodesicPath<pcl::PointXYZ> gp;
    gp.setDevicePool (pool);
    gp.setInputCloud (cloud);
    if (normals) gp.setInputNormals (normals);
    gp.setKSearch (k);
    gp.setAlpha (alpha);
    TicToc tt;
    tt.tic ();
    mg::GeodesicPathResult r;
    if (!gp.compute (a, b, r)) return 1;
    const double ms = tt.toc ();
    if (!r.reachable) {
      print_error ("The two points are in different pieces of the cloud: no path\n");
      return 1;
    }
    const std::size_t m = r.points.size () / 3;
    print_info ("Path %d -> %d: %zu points, length %.6f (Dijkstra %.6f), mean geodesic curvature %.4g (Dijkstra %.4g), max %.4g, "
                "%d iterations, %.1f ms (graph and normals included)\n",
                a, b, m, r.length, r.dijkstra_length, r.mean_curvature, r.dijkstra_mean_curvature, r.max_curvature, r.iterations, ms);
    if (!r.refined) print_warn ("The refinement came out longer than the graph path (it did not converge): the graph path is written\n");
    std::ofstream out (files.back ());
    out << "ply\nformat ascii 1.0\ncomment pcl_mg_geodesic path\nelement vertex " << m << "\nproperty float x\nproperty float y\nproperty float z\n"
        << "element edge " << (m ? m - 1 : 0) << "\nproperty int vertex1\nproperty int vertex2\nend_header\n";
    for (std::size_t i = 0; i < m; ++i) out << r.points[3 * i] << " " << r.points[3 * i + 1] << " " << r.points[3 * i + 2] << "\n";
    for (std::size_t i = 0; i + 1 < m; ++i) out << i << " " << i + 1 << "\n";
    if (!out) {
      print_error ("Could not write %s\n", files.back ().c_str ());
      return 1;
    }
    print_info ("Wrote %s\n", files.back ().c_str ());
  } catch (const std::exception& e) {
    print_error ("%s\n", e.what ());
    return 1;
  }
  return 0;
}
