// pcl_mg_normals: surface normals of a cloud on the pcl_multigpu device pool, optionally oriented
// consistently (minimum spanning forest), in the style of PCL's pcl_normal_estimation.
//
//   pcl_mg_normals input.{pcd,ply,xyz,off} output.{pcd,ply} [-k K | -radius R] [--orient [-ko K]] [--viewpoint x,y,z]
//   pcl_mg_normals --demo N output.pcd ...     (the built-in synthetic scan of pcl_mg_knn)
//   mpirun -np R pcl_mg_normals input output -k K [--orient ...]   (one input, one output, R ranks)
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
#include "tool_common.h"
#include "tool_mpi.h"
#include "tool_progress.h"
#include "pcl/multigpu/distributed_normals.h"
#include "pcl/multigpu/normal_estimation.h"
#include "pcl_multigpu/orientation/normal_orientation.h"

using namespace pcl::console;
namespace mg = pcl::multigpu;

namespace {

namespace ex = pcl_multigpu_examples;

std::string
helpText (const std::string& prog)
{
  return "Surface normals on the pcl_multigpu device pool.\n\n"
         "Usage: " + prog + " input output.pcd|ply [options]\n"
         "       " + prog + " --demo N output.pcd|ply [options]\n\n"
         "Writes x y z normal_x normal_y normal_z curvature for every point of the input (NaN points get NaN\n"
         "normals). The output may be the input.\n\n"
         "Options:\n"
         "  -k K              neighbours for the normals, 1 <= K <= 65536 (default 16)\n"
         "  -radius R         all neighbours within R > 0 instead of -k\n"
         "  --orient          orient the normals consistently (minimum spanning forest of the kNN graph)\n"
         "  -ko K             neighbours of the orientation graph, 1 <= K <= 1024 (default 12)\n"
         "  --crease          across sharp edges (normals > 60 degrees apart) orient by the reflected\n"
         "                    relation (scans of buildings, machined parts); default: Hoppe's weights\n"
         "  --viewpoint x,y,z flip toward this point (normals) and anchor each piece there (orientation);\n"
         "                    without it the orientation anchors each piece at its highest point, toward +z\n"
         "  --devices SPEC    cpu, cpu:N, cuda, cuda:0,1, cuda:0xN\n"
         "  --demo N          no input file: the built-in synthetic scan of N points, 1 <= N <= 100000000\n"
         "  -h, --help        this help\n\n"
         "Under mpirun (-np R): each rank takes an equal share of the input; the normals and\n"
         "their orientation are those of one process, bit for bit; rank 0 writes the output. Give -k there:\n"
         "-radius alone sums its neighbours in one grid's order, which ranks do not share. Each rank reads its\n"
         "share of a binary PCD itself (--mpi-read rank0: rank 0 reads every input and sends the shares).\n" +
         ex::helpFooter ();
}

/** \brief Under mpirun: each rank its share, the normals (and orientation) across the ranks, rank 0 writes. */
int
runRanks (const ex::ToolRanks& ranks, const std::string& in_file, const std::string& out_file, int demo_n, int k, bool orient, int ko,
          bool crease, bool have_vp, const float vp[3], const mg::DevicePool::Ptr& pool, const std::string& mpi_read)
{
  const mg::Communicator::Ptr& comm = ranks.comm ();
  std::size_t total = 0;
  const pcl::PointCloud<pcl::PointXYZ>::Ptr share = ranks.inputShare (in_file, demo_n, mpi_read, total);
  ranks.together ([&] {
    ex::checkListsFit ("-k", share->size (), std::max (k, orient ? ko + 1 : 0)); // each rank holds its share's rows
  });
  print_info ("Devices: %s on each of %d ranks\n", pool->describe ().c_str (), ranks.size ());
  mg::DistributedNormalEstimation<pcl::PointXYZ, pcl::PointNormal> ne (comm, pool);
  ne.setInputCloud (share);
  ne.setKSearch (k);
  ne.setViewPoint (vp[0], vp[1], vp[2]);
  mg::OrientationOptions o;
  o.k = ko;
  o.use_viewpoint = have_vp;
  o.crease_aware = crease;
  std::copy (vp, vp + 3, o.viewpoint);
  ne.setConsistentOrientation (orient, o);
  pcl::PointCloud<pcl::PointNormal> mine;
  {
    ex::Stage stage (orient ? ex::formatted ("normals (k=%d) and orientation (k=%d) over %d ranks", k, ko, ranks.size ())
                            : ex::formatted ("normals (k=%d) over %d ranks", k, ranks.size ()));
    ne.compute (mine);
    double ms = stage.milliseconds ();
    comm->allreduceMax (&ms, 1);
    std::uint64_t halo[2] = {ne.engine ()->stats ().halo_points, ne.engine ()->stats ().build_bytes_sent};
    comm->allreduceSum (halo, 2);
    std::string what = ex::formatted ("%s: %s points in %.1f ms (%.2f%% halo copies)", stage.name ().c_str (), ex::withCommas (total).c_str (), ms,
                                      total ? 100.0 * static_cast<double> (halo[0]) / static_cast<double> (total) : 0.0);
    if (orient) {
      const mg::OrientationResult& r = ne.getOrientationResult ();
      what += ex::formatted ("; %d rounds, %zu components, %zu flipped", r.rounds, r.components, r.flipped_count);
    }
    stage.end (what);
  }
  for (std::size_t i = 0; i < mine.size (); ++i) {
    mine[i].x = (*share)[i].x;
    mine[i].y = (*share)[i].y;
    mine[i].z = (*share)[i].z;
  }
  // Every rank's rows to rank 0, in rank order: the output as one process writes it.
  pcl::PointCloud<pcl::PointNormal> out;
  ranks.gatherAtRankZero (mine, total, out);
  ranks.together ([&] {
    if (ranks.rank () != 0) return;
    ex::Stage writing ("writing " + out_file);
    ex::saveCloud (out_file, out);
    writing.end (ex::formatted ("Wrote %s (%zu points with normals)", out_file.c_str (), out.size ()));
  });
  return 0;
}

int
run (int argc, char** argv, ex::ToolRanks& ranks)
{
  ex::ArgParser args (argc, argv, helpText (ex::toolName ()));
  int k = 16, ko = 12, demo_n = 0;
  double radius = 0.0;
  std::string devices, viewpoint;
  bool orient = false, crease = false;
  args.addInt ("-k", k, 1, 65536);
  args.addReal ("-radius", radius, 0.0, false);
  args.addInt ("-ko", ko, 1, 1024);
  args.addInt ("--demo", demo_n, 1, 100000000);
  args.addString ("--devices", devices);
  args.addString ("--viewpoint", viewpoint, ex::checkTriple);
  args.addSwitch ("--orient", orient);
  args.addSwitch ("--crease", crease);
  std::string mpi_read = "ranges";
  args.addString ("--mpi-read", mpi_read, ex::checkMpiRead);
  bool go = false;
  float vp[3] = {0.f, 0.f, 0.f};
  mg::DevicePool::Ptr pool;
  std::string out_file;
  ranks.start (&argc, &argv);
  ranks.together ([&] {
    go = ex::parseToolArgs (args, {"the input file", "the output file"}, {"the output file"});
    if (!go) return;
    if (args.given ("-k") && args.given ("-radius")) throw ex::UsageError ("give -k or -radius, not both");
    if ((args.given ("-ko") || crease) && !orient) throw ex::UsageError ("-ko and --crease go with --orient");
    if (args.given ("-radius") && ranks.distributed ())
      throw ex::UsageError ("-radius under mpirun: give -k (a radius alone sums its neighbours in one grid's order, which ranks do not share)");
    out_file = args.positional ().back ();
    ex::checkOutputPath (out_file, {".pcd", ".ply"});
    if (!viewpoint.empty ()) {
      std::vector<double> t;
      ex::parseRealList (viewpoint, 3, t);
      for (int a = 0; a < 3; ++a) vp[a] = static_cast<float> (t[static_cast<std::size_t> (a)]);
    }
    pool = ex::makePool (devices);
  });
  if (!go) return 0;
  const bool demo = args.given ("--demo");
  print_info ("pcl_mg_normals: normals on the pcl_multigpu device pool. For more information, use: %s -h\n", argv[0]);
  if (ranks.distributed ())
    return runRanks (ranks, demo ? std::string () : args.positional ()[0], out_file, demo ? demo_n : 0, k, orient, ko, crease, !viewpoint.empty (),
                     vp, pool, mpi_read);

  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  if (demo) {
    cloud = pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (demo_n), 42);
    print_info ("Input: built-in synthetic scan, %zu points (seed 42)\n", cloud->size ());
  } else {
    ex::Stage reading ("reading " + args.positional ()[0]);
    const ex::InputCloud in = ex::loadCloud (args.positional ()[0]);
    cloud = in.all;
    cloud->is_dense = in.finite->size () == cloud->size ();
    reading.end (ex::formatted ("Input: %s, %zu points (%zu finite)", in.path.c_str (), cloud->size (), in.finite->size ()));
  }
  const bool have_vp = !viewpoint.empty ();
  if (orient) ex::checkListsFit ("-ko", cloud->size (), ko + 1);
  {
    print_info ("Devices: %s\n", pool->describe ().c_str ());
    mg::MultiGpuNormalEstimation<pcl::PointXYZ, pcl::PointNormal> ne;
    ne.setDevicePool (pool);
    ne.setInputCloud (cloud);
    if (radius > 0.0) ne.setRadiusSearch (radius);
    else ne.setKSearch (k);
    if (have_vp) ne.setViewPoint (vp[0], vp[1], vp[2]);
    pcl::PointCloud<pcl::PointNormal> out;
    {
      // A bar on a terminal (stderr) once it runs two seconds; the line at its end either way (stdout).
      ex::Stage stage (ex::formatted ("[1/%d] normals (%s)", orient ? 2 : 1,
                                      radius > 0.0 ? ("radius " + std::to_string (radius)).c_str () : ("k=" + std::to_string (k)).c_str ()));
      ne.setProgressCallback (stage.callback ());
      ne.compute (out);
      ne.setProgressCallback (nullptr);
      stage.end (ex::formatted ("%s: %s points in %.1f ms", stage.name ().c_str (), ex::withCommas (out.size ()).c_str (), stage.milliseconds ()));
    }
    if (out.size () != cloud->size ()) throw ex::ToolError ("the normal estimation failed (" + std::to_string (out.size ()) + " normals for " + std::to_string (cloud->size ()) + " points)");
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
      ex::Stage stage (ex::formatted ("[2/2] orientation (k=%d)", ko));
      o.progress = stage.stepCallback (); // its steps: the index, the graph, the forest's rounds
      const mg::OrientationResult r = mg::orientNormals (pool, pts.data (), out.size (), nrm.data (), o);
      stage.end (ex::formatted ("%s: %.1f ms (graph %.1f ms, forest %.1f ms, %d rounds, %zu components, %zu flipped)", stage.name ().c_str (),
                                r.knn_ms + r.mst_ms, r.knn_ms, r.mst_ms, r.rounds, r.components, r.flipped_count));
      for (std::size_t i = 0; i < out.size (); ++i)
        for (int a = 0; a < 3; ++a) out[i].normal[a] = nrm[3 * i + a];
    }
    ex::Stage writing ("writing " + out_file);
    ex::saveCloud (out_file, out);
    writing.end (ex::formatted ("Wrote %s (%zu points with normals)", out_file.c_str (), out.size ()));
  }
  return 0;
}

} // namespace

int
main (int argc, char** argv)
{
  pcl_multigpu_examples::ToolRanks ranks; // outlives runTool: MPI ends after the error line
  return pcl_multigpu_examples::runTool (argc, argv, [&] { return run (argc, argv, ranks); });
}
