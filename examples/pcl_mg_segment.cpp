// pcl_mg_segment: protrusion-oriented part segmentation of a raw point cloud (no normals, no mesh, no
// training): writes the cloud coloured by part, as a binary PLY with x y z rgb and a label field (0 the
// core, 1..P the protrusions, 4294967295 for points left out: NaN, or not connected to the main piece),
// and prints the parts and their sizes.
//
//   pcl_mg_segment input.{pcd,ply,xyz,off} parts.{ply,pcd} [-k 20] [-alpha 0.65] [-reps 60] [-threshold 0.1] [-rings 1]
//                  [-jump 2] [-rule first|largest|last] [-refine 0|1] [-levels 1]
//                  [--devices SPEC]
//   pcl_mg_segment --demo N parts.ply ...   (a built-in figure: torso, head, arms, legs; scored against its
//                                            primitives by the Rand index)
#include <cstdio>
#include <limits>
#include <string>
#include <vector>

#include <pcl/console/parse.h>
#include <pcl/console/print.h>
#include <pcl/console/time.h>
#include <pcl/io/ply_io.h>
#include <pcl/point_types.h>

#include "synthetic_figure.h"
#include "tool_common.h"
#include "tool_progress.h"
#include "pcl/multigpu/protrusion_segmentation.h"

using namespace pcl::console;
namespace mg = pcl::multigpu;
using Cloud = pcl::PointCloud<pcl::PointXYZ>;

namespace {

namespace ex = pcl_multigpu_examples;

std::string
helpText (const std::string& prog)
{
  return "Part segmentation of a raw point cloud by protrusions (no normals, no mesh, no training). Writes the\n"
         "cloud coloured by part with x y z rgb and a label (0 the core, 1..P the protrusions, 4294967295 for\n"
         "points left out: NaN, or not connected to the main piece), and prints the parts and their sizes.\n\n"
         "Usage: " + prog + " input parts.ply|pcd [options]\n"
         "       " + prog + " --demo N parts.ply [options]   (a built-in figure of about N points, scored)\n\n"
         "Options:\n"
         "  -k K           kNN candidates of the elliptic Gabriel graph, 3 <= K <= 127 (default 20)\n"
         "  -alpha A       the ellipse's aspect ratio, (0, 1] (default 0.65)\n"
         "  -reps R        geodesic regions for the protrusion function, 1 <= R <= 100000 (more: finer\n"
         "                 protrusions, slower; default 60)\n"
         "  -threshold T   salient points: local maxima above this share of the function's range, [0, 1]\n"
         "                 (default 0.1)\n"
         "  -rings N       ... over this many graph rings, 1 <= N <= 1000 (default 1)\n"
         "  -jump J        a protrusion ends where its geodesic bands widen past J x their plateau, J > 1\n"
         "                 (default 2)\n"
         "  -rule R        which widening: first, largest (default) or last\n"
         "  -refine 0|1    move the boundaries by a minimum cut with curvature capacities (default 1)\n"
         "  -levels L      1 <= L <= 8; 2: segment every part again (limbs into their segments; default 1)\n"
         "  -deeper_jump J the levels below the first cut where bands widen past J x their plateau (0: -jump;\n"
         "                 else J > 1; default 2.4)\n"
         "  -deeper_group G ... and group their salient points within G x their mean distance (0: the first\n"
         "                 level's; default 0.8)\n"
         "  -merge W       the merge step: adjacent parts join while neither side of their boundary widens to\n"
         "                 W x its length nearby and the boundary is not concave (0: off; default 1)\n"
         "  -merge_curvature C  the merge step's concavity bound, x the median |K|, C <= 0 (default -3)\n"
         "  -merge_reach R how far the merge step looks, in boundary radii, R > 0 (default 2)\n"
         "  -min_part N    the smallest part: fewer points join the neighbour with the longest boundary (0:\n"
         "                 max(20, 0.5% of the points), the default; 1: no minimum)\n"
         "  -presmooth N   Taubin iterations on a copy of the points first, for noisy scans (default 0)\n"
         "  --devices SPEC cpu, cpu:N, cuda, cuda:0,1, cuda:0xN\n"
         "  --demo N       no input file: a built-in figure of about N points, 100 <= N <= 100000000\n"
         "  -h, --help     this help\n" +
         ex::helpFooter ();
}

int
run (int argc, char** argv)
{
  ex::ArgParser args (argc, argv, helpText (ex::toolName ()));
  int k = 20, demo_n = 0, reps = 60, rings = 1, refine = 1, levels = 1;
  float alpha = 0.65f;
  double threshold = 0.1, jump = 2.0;
  std::string devices, rule = "largest";
  args.addString ("-rule", rule, [] (const std::string& v) {
    return v == "first" || v == "largest" || v == "last" ? std::string () : "wants first, largest or last, got '" + v + "'";
  });
  args.addInt ("-refine", refine, 0, 1);
  args.addInt ("-levels", levels, 1, 8);
  args.addInt ("-k", k, 3, 127);
  args.addReal ("-alpha", alpha, 0.0, false, 1.0);
  args.addInt ("-reps", reps, 1, 100000);
  args.addReal ("-threshold", threshold, 0.0, true, 1.0);
  args.addInt ("-rings", rings, 1, 1000);
  args.addReal ("-jump", jump, 1.0, false);
  const mg::ProtrusionParams defaults;
  double deeper_jump = defaults.deeper_jump, deeper_group = defaults.deeper_group, merge = defaults.merge_widening,
         merge_curvature = defaults.merge_curvature, merge_reach = defaults.merge_reach;
  int min_part = 0, presmooth = 0;
  args.addReal ("-deeper_jump", deeper_jump, 0.0, true);
  args.addReal ("-deeper_group", deeper_group, 0.0, true);
  args.addReal ("-merge", merge, 0.0, true);
  args.addReal ("-merge_curvature", merge_curvature, -1e6, true, 0.0);
  args.addReal ("-merge_reach", merge_reach, 0.0, false);
  args.addInt ("-min_part", min_part, 0, 1000000000);
  args.addInt ("-presmooth", presmooth, 0, 100000);
  args.addInt ("--demo", demo_n, 100, 100000000);
  args.addString ("--devices", devices);
  if (!ex::parseToolArgs (args, {"the input file", "the output file"}, {"the output file"})) return 0;
  if (deeper_jump > 0.0 && deeper_jump <= 1.0) throw ex::UsageError (ex::formatted ("-deeper_jump wants 0 or a number above 1, got %g", deeper_jump));
  const bool demo = args.given ("--demo");
  const std::string out_file = args.positional ().back ();
  ex::checkOutputPath (out_file, {".ply", ".pcd"});
  print_info ("pcl_mg_segment: part segmentation of raw point clouds by protrusions. For more information, use: %s -h\n", argv[0]);
  mg::DevicePool::Ptr pool = ex::makePool (devices);
  Cloud::Ptr cloud, all; // the finite points (segmented), and every point of the file (written)
  std::vector<int> kept;  // index in the file of each finite point
  std::vector<std::int32_t> truth;
  if (demo) {
    cloud = pcl_multigpu_examples::syntheticFigure (static_cast<std::size_t> (demo_n), 7, truth);
    print_info ("Input: built-in figure (torso, head, two arms, two legs), %zu points (seed 7)\n", cloud->size ());
  } else {
    ex::Stage reading ("reading " + args.positional ()[0]);
    ex::InputCloud in = ex::loadCloud (args.positional ()[0]);
    cloud = in.finite;
    all = in.all;
    kept = std::move (in.kept);
    reading.end (ex::formatted ("Input: %s, %zu finite points", in.path.c_str (), cloud->size ()));
  }
  {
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
    mg::ProtrusionParams p = seg.getParameters ();
    p.deeper_jump = deeper_jump;
    p.deeper_group = deeper_group;
    p.merge_widening = merge;
    p.merge_curvature = merge_curvature;
    p.merge_reach = merge_reach;
    p.min_part_points = static_cast<std::size_t> (min_part);
    p.presmooth = presmooth;
    seg.setParameters (p);
    TicToc tt;
    tt.tic ();
    std::vector<pcl::PointIndices> parts;
    {
      // Each step a line ("  graph: 812.3 ms"), and on a terminal a bar for the long ones (tool_progress.h;
      // made before the capture below, which does not hold the bar).
      ex::StepStages steps;
      seg.setProgressCallback (steps.callback ());
      // The class reports its failures with PCL_ERROR / PCL_WARN: held, and told in the tool's one line.
      ex::CapturedStderr said;
      seg.segment (parts);
      if (parts.empty ()) {
        const std::string why = said.text ();
        throw ex::ToolError ("the segmentation failed" + (why.empty () ? std::string () : ": " + why));
      }
      steps.finish (); // the last step's line, its bar taken away before what the library said comes out
      said.release ();
      seg.setProgressCallback (nullptr);
    }
    const double ms = tt.toc ();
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
    // Every point of the file, in its order: the NaN ones (left out of the segmentation) as NaN, black,
    // label 4294967295.
    const pcl::PointCloud<pcl::PointXYZRGB>::Ptr coloured = seg.getColoredCloud ();
    pcl::PointCloud<pcl::PointXYZRGBL> out;
    const float nan = std::numeric_limits<float>::quiet_NaN ();
    out.resize (all ? all->size () : coloured->size ());
    for (auto& o : out) {
      o.x = o.y = o.z = nan;
      o.rgba = 0;
      o.label = 0xffffffffu;
    }
    out.is_dense = out.size () == coloured->size ();
    for (std::size_t i = 0; i < coloured->size (); ++i) {
      const pcl::PointXYZRGB& c = (*coloured)[i];
      pcl::PointXYZRGBL& o = out[kept.empty () ? i : static_cast<std::size_t> (kept[i])];
      o.x = c.x;
      o.y = c.y;
      o.z = c.z;
      o.rgba = c.rgba;
      o.label = static_cast<std::uint32_t> (seg.getLabels ()[i]); // -1 -> 4294967295
    }
    ex::Stage writing ("writing " + out_file);
    ex::saveCloud (out_file, out);
    writing.end (ex::formatted ("Wrote %s", out_file.c_str ()));
  }
  return 0;
}

} // namespace

int
main (int argc, char** argv)
{
  return pcl_multigpu_examples::runTool (argc, argv, [&] { return run (argc, argv); });
}
