// pcl_mg_segment: protrusion-oriented part segmentation of a raw point cloud (no normals, no mesh, no
// training): writes the cloud coloured by part, as a binary PLY with x y z rgb and a label field (0 the
// core, 1..P the protrusions, 4294967295 for points left out: NaN, or not connected to the main piece),
// and prints the parts and their sizes.
//
//   pcl_mg_segment input.{pcd,ply} parts.ply [-k 20] [-alpha 0.65] [-reps 60] [-threshold 0.1] [-rings 1]
//                  [-jump 2] [-rule first|largest|last] [-refine 0|1] [-levels 1]
//                  [--devices SPEC]
//   pcl_mg_segment --demo N parts.ply ...   (a built-in figure: torso, head, arms, legs; scored against its
//                                            primitives by the Rand index)
#include <cstdio>
#include <string>
#include <vector>

#include <pcl/console/parse.h>
#include <pcl/console/print.h>
#include <pcl/console/time.h>
#include <pcl/io/ply_io.h>
#include <pcl/point_types.h>

#include "synthetic_figure.h"
#include "tool_common.h"
#include "pcl/multigpu/protrusion_segmentation.h"

using namespace pcl::console;
namespace mg = pcl::multigpu;
using Cloud = pcl::PointCloud<pcl::PointXYZ>;
using pcl_multigpu_examples::endsWith;

int
main (int argc, char** argv)
{
  print_info ("pcl_mg_segment: part segmentation of raw point clouds by protrusions. For more information, use: %s -h\n", argv[0]);
  if (find_switch (argc, argv, "-h") || argc < 3) {
    print_info ("Usage: %s input.pcd|ply parts.ply [-k 20] [-alpha 0.65] [-reps 60] [-threshold 0.1] [-rings 1] [-jump 2] [-rule largest] [-refine 1] [-levels 1]\n"
                "          [--devices SPEC]\n"
                "       %s --demo N parts.ply   (a built-in figure of about N points)\n"
                "  -k, -alpha    the elliptic Gabriel graph: kNN candidates and the ellipse's alpha\n"
                "  -reps         geodesic regions for the protrusion function (more: finer protrusions, slower)\n"
                "  -threshold    salient points: local maxima above this share of the function's range\n"
                "  -rings        ... over this many graph rings\n"
                "  -jump         a protrusion ends where its geodesic bands widen past jump x their plateau\n"
                "  -rule         which widening: first, largest (default) or last\n"
                "  -refine 0|1   move the boundaries by a minimum cut with curvature capacities (default 1)\n"
                "  -levels L     2: segment every part again (limbs into their segments; default 1)\n",
                argv[0], argv[0]);
    return argc < 3 ? 1 : 0;
  }
  int k = 20, demo_n = 0, reps = 60, rings = 1, refine = 1, levels = 1;
  float alpha = 0.65f;
  double threshold = 0.1, jump = 2.0;
  std::string devices, rule = "largest";
  parse_argument (argc, argv, "-rule", rule);
  parse_argument (argc, argv, "-refine", refine);
  parse_argument (argc, argv, "-levels", levels);
  parse_argument (argc, argv, "-k", k);
  parse_argument (argc, argv, "-alpha", alpha);
  parse_argument (argc, argv, "-reps", reps);
  parse_argument (argc, argv, "-threshold", threshold);
  parse_argument (argc, argv, "-rings", rings);
  parse_argument (argc, argv, "-jump", jump);
  parse_argument (argc, argv, "--demo", demo_n);
  parse_argument (argc, argv, "--devices", devices);
  const std::vector<std::string> files = pcl_multigpu_examples::cloudFiles (argc, argv);
  if (files.size () != (demo_n > 0 ? 1u : 2u)) {
    print_error ("Need %s and an output .ply file\n", demo_n > 0 ? "--demo N" : "an input");
    return 1;
  }
  if (k < 3 || reps < 1 || rings < 1 || levels < 1 || !(alpha > 0.f) || !(jump > 1.0) || (rule != "first" && rule != "largest" && rule != "last")) {
    print_error ("Want -k >= 3, -reps >= 1, -rings >= 1, -levels >= 1, -alpha > 0, -jump > 1 and -rule first|largest|last\n");
    return 1;
  }
  Cloud::Ptr cloud;
  std::vector<std::int32_t> truth;
  if (demo_n > 0) {
    cloud = pcl_multigpu_examples::syntheticFigure (static_cast<std::size_t> (demo_n), 7, truth);
    print_info ("Input: built-in figure (torso, head, two arms, two legs), %zu points (seed 7)\n", cloud->size ());
  } else {
    cloud = pcl_multigpu_examples::loadFinite (files[0]);
    if (!cloud || cloud->empty ()) {
      print_error ("Could not read %s\n", files[0].c_str ());
      return 1;
    }
    print_info ("Input: %s, %zu finite points\n", files[0].c_str (), cloud->size ());
  }
  try {
    mg::DevicePool::Ptr pool = devices.empty () ? mg::defaultDevicePool () : mg::DevicePool::create (devices);
    print_info ("Devices: %s\n", pool->describe ().c_str ());
    mg::ProtrusionSegmentation<pcl::PointXYZ> seg;
    seg.setDevicePool (pool);
    seg.setInputCloud (cloud);
    seg.setKSearch (k);
    seg.setAlpha (alpha);
    seg.setRepresentatives (static_cast<std::size_t> (reps));
    seg.setSalientThreshold (threshold);
    seg.setSalientRings (rings);
    seg.setJump (jump);
    seg.setCutRule (rule == "first" ? mg::ProtrusionCut::kFirstJump : (rule == "last" ? mg::ProtrusionCut::kLastJump : mg::ProtrusionCut::kLargestJump));
    seg.setBoundaryRefinement (refine != 0);
    seg.setLevels (levels);
    TicToc tt;
    tt.tic ();
    std::vector<pcl::PointIndices> parts;
    seg.segment (parts);
    const double ms = tt.toc ();
    if (parts.empty ()) {
      print_error ("Segmentation failed (see the message above)\n");
      return 1;
    }
    print_info ("%zu parts in %.1f ms (graph included):\n", parts.size (), ms);
    for (std::size_t p = 0; p < parts.size (); ++p) {
      const std::int32_t rep = p ? seg.getRepresentatives ()[p - 1] : -1;
      if (p == 0) print_info ("  part 0 (the core): %zu points\n", parts[p].indices.size ());
      else
        print_info ("  part %zu: %zu points, tip at (%.4g, %.4g, %.4g)\n", p, parts[p].indices.size (), (*cloud)[static_cast<std::size_t> (rep)].x,
                    (*cloud)[static_cast<std::size_t> (rep)].y, (*cloud)[static_cast<std::size_t> (rep)].z);
    }
    if (!truth.empty ()) {
      const mg::ConsistencyError ce = mg::consistencyError (seg.getLabels (), truth);
      print_info ("Against the figure's primitives: Rand index %.4f, GCE %.4f, LCE %.4f\n", mg::randIndex (seg.getLabels (), truth), ce.gce,
                  ce.lce);
    }
    const pcl::PointCloud<pcl::PointXYZRGB>::Ptr coloured = seg.getColoredCloud ();
    pcl::PointCloud<pcl::PointXYZRGBL> out;
    out.resize (coloured->size ());
    for (std::size_t i = 0; i < out.size (); ++i) {
      const pcl::PointXYZRGB& c = (*coloured)[i];
      pcl::PointXYZRGBL& o = out[i];
      o.x = c.x;
      o.y = c.y;
      o.z = c.z;
      o.rgba = c.rgba;
      o.label = static_cast<std::uint32_t> (seg.getLabels ()[i]); // -1 -> 4294967295
    }
    if (pcl::io::savePLYFileBinary (files.back (), out) < 0) {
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
