// pcl_mg_normals: surface normals of a cloud on the pcl_multigpu device pool, optionally oriented
// consistently (minimum spanning forest), in the style of PCL's pcl_normal_estimation.
//
//   pcl_mg_normals input.{pcd,ply} output.{pcd,ply} [-k K | -radius R] [--orient [-ko K]] [--viewpoint x,y,z]
//   pcl_mg_normals --demo N output.pcd ...     (the built-in synthetic scan of pcl_mg_knn)
#include <cmath>
#include <cstdio>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include <pcl/common/point_tests.h>
#include <pcl/console/parse.h>
#include <pcl/console/print.h>
#include <pcl/console/time.h>
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>
#include <pcl/point_types.h>

#include "synthetic_scan.h"
#include "pcl/multigpu/normal_estimation.h"
#include "pcl_multigpu/orientation/normal_orientation.h"

using namespace pcl::console;
namespace mg = pcl::multigpu;

namespace {

void
printHelp (const char* prog)
{
  print_info ("Surface normals on the pcl_multigpu device pool.\n\n"
              "Usage: %s input.pcd|ply output.pcd|ply [options]\n"
              "       %s --demo N output.pcd|ply [options]\n\n"
              "Options:\n"
              "  -k K              neighbours for the normals (default 16)\n"
              "  -radius R         all neighbours within R instead of -k\n"
              "  --orient          orient the normals consistently (minimum spanning forest of the kNN graph)\n"
              "  -ko K             neighbours of the orientation graph (default 12)\n"
              "  --crease          across sharp edges (normals > 60 degrees apart) orient by the reflected\n"
              "                    relation (scans of buildings, machined parts); default: Hoppe's weights\n"
              "  --viewpoint x,y,z flip toward this point (normals) and anchor each piece there (orientation);\n"
              "                    without it the orientation anchors each piece at its highest point, toward +z\n"
              "  --devices SPEC    cpu, cpu:N, cuda, cuda:0,1, cuda:0xN\n",
              prog, prog);
}


} // namespace

int
main (int argc, char** argv)
{
  print_info ("pcl_mg_normals: normals on the pcl_multigpu device pool. For more information, use: %s -h\n", argv[0]);
  if (find_switch (argc, argv, "-h") || argc < 3) {
    printHelp (argv[0]);
    return argc < 3 ? 1 : 0;
  }
  int k = 16, ko = 12, demo_n = 0;
  double radius = 0.0;
  std::string devices, viewpoint;
  parse_argument (argc, argv, "-k", k);
  parse_argument (argc, argv, "-radius", radius);
  parse_argument (argc, argv, "-ko", ko);
  parse_argument (argc, argv, "--demo", demo_n);
  parse_argument (argc, argv, "--devices", devices);
  parse_argument (argc, argv, "--viewpoint", viewpoint);
  const bool orient = find_switch (argc, argv, "--orient");
  const bool crease = find_switch (argc, argv, "--crease");
  std::vector<int> pcd = parse_file_extension_argument (argc, argv, ".pcd"), ply = parse_file_extension_argument (argc, argv, ".ply");
  std::vector<std::string> files;
  for (int i = 1; i < argc; ++i)
    for (const auto& v : {pcd, ply})
      for (int j : v)
        if (j == i) files.push_back (argv[i]);
  if (files.size () != (demo_n > 0 ? 1u : 2u)) {
    print_error ("Need %s and an output .pcd or .ply file\n", demo_n > 0 ? "--demo N" : "an input");
    return 1;
  }
  const std::string out_file = files.back ();
  float vp[3] = {0.f, 0.f, 0.f};
  bool have_vp = false;
  if (!viewpoint.empty ()) {
    char c1, c2;
    std::istringstream vs (viewpoint);
    if (!(vs >> vp[0] >> c1 >> vp[1] >> c2 >> vp[2])) {
      print_error ("--viewpoint wants x,y,z\n");
      return 1;
    }
    have_vp = true;
  }

  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  TicToc tt;
  if (demo_n > 0) {
    cloud = pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (demo_n), 42);
    print_info ("Input: built-in synthetic scan, %zu points (seed 42)\n", cloud->size ());
  } else {
    const int rc = pcd.size () + ply.size () && files[0].substr (files[0].size () - 4) == ".ply" ? pcl::io::loadPLYFile (files[0], *cloud)
                                                                                                  : pcl::io::loadPCDFile (files[0], *cloud);
    if (rc < 0 || cloud->empty ()) {
      print_error ("Could not read %s\n", files[0].c_str ());
      return 1;
    }
    cloud->is_dense = std::all_of (cloud->begin (), cloud->end (), [] (const pcl::PointXYZ& p) { return pcl::isFinite (p); });
    print_info ("Input: %s, %zu points\n", files[0].c_str (), cloud->size ());
  }
  try {
    mg::DevicePool::Ptr pool = devices.empty () ? mg::defaultDevicePool () : mg::DevicePool::create (devices);
    print_info ("Devices: %s\n", pool->describe ().c_str ());
    mg::MultiGpuNormalEstimation<pcl::PointXYZ, pcl::PointNormal> ne;
    ne.setDevicePool (pool);
    ne.setInputCloud (cloud);
    if (radius > 0.0) ne.setRadiusSearch (radius);
    else ne.setKSearch (k);
    if (have_vp) ne.setViewPoint (vp[0], vp[1], vp[2]);
    pcl::PointCloud<pcl::PointNormal> out;
    print_info ("[1/%d] normals (%s) ... ", orient ? 2 : 1, radius > 0.0 ? ("radius " + std::to_string (radius)).c_str () : ("k=" + std::to_string (k)).c_str ());
    tt.tic ();
    ne.compute (out);
    print_info ("%.1f ms\n", tt.toc ());
    for (std::size_t i = 0; i < out.size (); ++i) {
      out[i].x = (*cloud)[i].x;
      out[i].y = (*cloud)[i].y;
      out[i].z = (*cloud)[i].z;
    }
    if (orient) {
      std::vector<float> pts (3 * out.size ()), nrm (3 * out.size ());
      for (std::size_t i = 0; i < out.size (); ++i)
        for (int a = 0; a < 3; ++a) {
          pts[3 * i + a] = out[i].data[a];
          nrm[3 * i + a] = out[i].normal[a];
        }
      mg::OrientationOptions o;
      o.k = ko;
      o.use_viewpoint = have_vp;
      o.crease_aware = crease;
      std::copy (vp, vp + 3, o.viewpoint);
      print_info ("[2/2] orientation (k=%d) ... ", ko);
      const mg::OrientationResult r = mg::orientNormals (pool, pts.data (), out.size (), nrm.data (), o);
      print_info ("%.1f ms (graph %.1f ms, forest %.1f ms, %d rounds, %zu components, %zu flipped)\n", r.knn_ms + r.mst_ms, r.knn_ms,
                  r.mst_ms, r.rounds, r.components, r.flipped_count);
      for (std::size_t i = 0; i < out.size (); ++i)
        for (int a = 0; a < 3; ++a) out[i].normal[a] = nrm[3 * i + a];
    }
    const bool write_ply = out_file.substr (out_file.size () - 4) == ".ply";
    if ((write_ply ? pcl::io::savePLYFileBinary (out_file, out) : pcl::io::savePCDFileBinary (out_file, out)) < 0) {
      print_error ("Could not write %s\n", out_file.c_str ());
      return 1;
    }
    print_info ("Wrote %s (%zu points with normals)\n", out_file.c_str (), out.size ());
  } catch (const std::exception& e) {
    print_error ("%s\n", e.what ());
    return 1;
  }
  return 0;
}
