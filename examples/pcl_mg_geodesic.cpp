// pcl_mg_geodesic: the locally shortest path between two points of a raw cloud (no triangulation), written
// as a PLY polyline (vertices + edges), with its length and geodesic curvature.
//
//   pcl_mg_geodesic input.{pcd,ply,xyz,off} path.ply -from I|x,y,z -to J|x,y,z [-k 30] [-alpha 0.65] [--devices SPEC]
//   pcl_mg_geodesic --demo N path.ply ...     (the built-in synthetic scan, corner to corner)
#include <algorithm>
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
#include "tool_progress.h"
#include "pcl/multigpu/geodesic_path.h"

using namespace pcl::console;
namespace mg = pcl::multigpu;
using Cloud = pcl::PointCloud<pcl::PointXYZ>;

namespace {

namespace ex = pcl_multigpu_examples;

std::string
helpText (const std::string& prog)
{
  return "The locally shortest path between two points of a raw cloud (no triangulation), written as a PLY\n"
         "polyline (vertices + edges), with its length and geodesic curvature.\n\n"
         "Usage: " + prog + " input path.ply -from I|x,y,z -to J|x,y,z [options]\n"
         "       " + prog + " --demo N path.ply [options]   (the built-in synthetic scan, corner to corner)\n\n"
         "The input's normals are used when it has normal_x/y/z fields, else estimated.\n\n"
         "Options:\n"
         "  -from I|x,y,z   the start: a point index of the input file (a finite point), or the point nearest\n"
         "                  to x,y,z (required without --demo)\n"
         "  -to J|x,y,z     the end, likewise\n"
         "  -k K            kNN candidates of the elliptic Gabriel graph, 1 <= K <= 127 (default 30)\n"
         "  -alpha A        the ellipse's aspect ratio, (0, 1] (default 0.65)\n"
         "  --devices SPEC  cpu, cpu:N, cuda, cuda:0,1, cuda:0xN\n"
         "  --demo N        no input file: the built-in synthetic scan of N points, 1 <= N <= 100000000\n"
         "  -h, --help      this help\n"
         "Exit 1 when the two points are in different pieces of the cloud (no path).\n" +
         ex::helpFooter ();
}

/** \brief An endpoint: a file index (mapped to the finite cloud through \a kept; empty: the identity), or
 *  x,y,z (the nearest finite point). Throws UsageError naming \a flag. */
int
parseEnd (const std::string& flag, const std::string& s, const Cloud& c, const std::vector<int>& kept, std::size_t file_points)
{
  std::vector<double> v;
  if (ex::parseRealList (s, 3, v)) {
    float best = INFINITY;
    int index = -1;
    for (std::size_t i = 0; i < c.size (); ++i) {
      const float dx = c[i].x - static_cast<float> (v[0]), dy = c[i].y - static_cast<float> (v[1]), dz = c[i].z - static_cast<float> (v[2]);
      const float d = dx * dx + dy * dy + dz * dz;
      if (d < best) {
        best = d;
        index = static_cast<int> (i);
      }
    }
    if (index < 0) throw ex::UsageError (flag + " " + s + ": no finite point is near it");
    return index;
  }
  long long i = 0;
  std::string why;
  if (!ex::parseStrictInt (s, 0, static_cast<long long> (file_points) - 1, i, why))
    throw ex::UsageError (flag + " wants a point index in [0, " + std::to_string (file_points - 1) + "] or x,y,z, '" + s + "' " + why);
  if (kept.empty ()) return static_cast<int> (i);
  const auto it = std::lower_bound (kept.begin (), kept.end (), static_cast<int> (i));
  if (it == kept.end () || *it != i) throw ex::UsageError (flag + " " + s + ": that point of the file is not finite (NaN)");
  return static_cast<int> (it - kept.begin ());
}

int
run (int argc, char** argv)
{
  ex::ArgParser args (argc, argv, helpText (ex::toolName ()));
  int k = 30, demo_n = 0;
  float alpha = 0.65f;
  std::string from, to, devices;
  args.addInt ("-k", k, 1, 127);
  args.addReal ("-alpha", alpha, 0.0, false, 1.0);
  args.addString ("-from", from);
  args.addString ("-to", to);
  args.addInt ("--demo", demo_n, 1, 100000000);
  args.addString ("--devices", devices);
  if (!ex::parseToolArgs (args, {"the input file", "the output file"}, {"the output file"})) return 0;
  const bool demo = args.given ("--demo");
  if (!demo && (from.empty () || to.empty ())) throw ex::UsageError ("-from and -to are required");
  const std::string out_file = args.positional ().back ();
  ex::checkOutputPath (out_file, {".ply"});
  print_info ("pcl_mg_geodesic: geodesic paths on raw point clouds. For more information, use: %s -h\n", argv[0]);
  mg::DevicePool::Ptr pool = ex::makePool (devices);
  Cloud::Ptr cloud (new Cloud);
  pcl::PointCloud<pcl::Normal>::Ptr normals; // the file's, when it has some (else estimated)
  std::vector<int> kept;
  std::size_t file_points = 0;
  if (demo) {
    cloud = pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (demo_n), 42);
    if (from.empty ()) from = "-0.9,-0.5,0";
    if (to.empty ()) to = "0.9,0.5,0";
    file_points = cloud->size ();
    print_info ("Input: built-in synthetic scan, %zu points (seed 42)\n", cloud->size ());
  } else {
    ex::Stage reading ("reading " + args.positional ()[0]);
    ex::InputCloud in = ex::loadCloud (args.positional ()[0]);
    cloud = in.finite;
    normals = in.normals;
    kept = std::move (in.kept);
    file_points = in.all->size ();
    reading.end (ex::formatted ("Input: %s, %zu finite points%s", in.path.c_str (), cloud->size (), normals ? ", with normals" : ""));
  }
  const int a = parseEnd ("-from", from, *cloud, kept, file_points), b = parseEnd ("-to", to, *cloud, kept, file_points);
  {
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
    {
      // Each step a line ("  graph: 812.3 ms": the graph, the normals, the path), and on a terminal a bar
      // for the long ones (tool_progress.h; made before the capture below, which does not hold the bar).
      ex::StepStages steps;
      gp.setProgressCallback (steps.callback ());
      // The class reports its failures with PCL_ERROR: held, and told in the tool's one line.
      ex::CapturedStderr said;
      if (!gp.compute (a, b, r)) throw ex::ToolError ("the geodesic path failed: " + said.text ());
      steps.finish (); // the last step's line, its bar taken away before what the library said comes out
      said.release ();
      gp.setProgressCallback (nullptr);
    }
    const double ms = tt.toc ();
    if (!r.reachable) {
      throw ex::ToolError ("the two points are in different pieces of the cloud: no path");
    }
    const std::size_t m = r.points.size () / 3;
    print_info ("Path %d -> %d: %zu points, length %.6f (Dijkstra %.6f), mean geodesic curvature %.4g (Dijkstra %.4g), max %.4g, "
                "%d iterations, %.1f ms (graph and normals included)\n",
                a, b, m, r.length, r.dijkstra_length, r.mean_curvature, r.dijkstra_mean_curvature, r.max_curvature, r.iterations, ms);
    if (!r.refined) print_warn ("The refinement came out longer than the graph path (it did not converge): the graph path is written\n");
    std::ostringstream os;
    os.precision (9);
    os << "ply\nformat ascii 1.0\ncomment pcl_mg_geodesic path\nelement vertex " << m << "\nproperty float x\nproperty float y\nproperty float z\n"
       << "element edge " << (m ? m - 1 : 0) << "\nproperty int vertex1\nproperty int vertex2\nend_header\n";
    for (std::size_t i = 0; i < m; ++i) os << r.points[3 * i] << " " << r.points[3 * i + 1] << " " << r.points[3 * i + 2] << "\n";
    for (std::size_t i = 0; i + 1 < m; ++i) os << i << " " << i + 1 << "\n";
    ex::Stage writing ("writing " + out_file);
    ex::saveText (out_file, os.str ());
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
