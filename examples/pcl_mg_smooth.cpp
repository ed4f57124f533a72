// pcl_mg_smooth: elliptic Gabriel Taubin smoothing of a cloud on the pcl_multigpu device pool, in the
// style of PCL's command-line tools. Every field of the input is kept; only x, y, z change.
//
//   pcl_mg_smooth input.{pcd,ply,xyz,off} output.{pcd,ply} [-k 40] [-alpha 0.65] [-iterations 100]
//                 [-lambda 0.63] [-mu -0.64] [-sigma 0] [--devices SPEC]
//   pcl_mg_smooth --demo N output.pcd [--noise S] ...   (the built-in synthetic scan, with noise S, and the
//                                                       RMS distance to its true surface before and after)
//   mpirun -np R pcl_mg_smooth input output ...         (one input, one output, R ranks)
#include <cmath>
#include <cstdio>
#include <cstring>
#include <limits>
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
#include "tool_mpi.h"
#include "tool_progress.h"
#include "pcl/multigpu/gabriel_taubin_filter.h"

using namespace pcl::console;
namespace mg = pcl::multigpu;

namespace {

namespace ex = pcl_multigpu_examples;

std::string
helpText (const std::string& prog)
{
  return "Elliptic Gabriel Taubin smoothing on the pcl_multigpu device pool.\n\n"
         "Usage: " + prog + " input output.pcd|ply [options]\n"
         "       " + prog + " --demo N output.pcd|ply [--noise S] [options]\n\n"
         "Every field of the input is kept; only x, y, z change. The output may be the input.\n\n"
         "Options:\n"
         "  -k K            nearest neighbours the elliptic Gabriel test picks from, 1 <= K <= 127 (default 40)\n"
         "  -alpha A        aspect ratio of the Gabriel ellipsoid, (0, 1] (default 0.65; the paper's runs: 0.25)\n"
         "  -iterations N   Taubin iterations, each a lambda and a mu pass, 0 <= N <= 1000000 (default 100)\n"
         "  -lambda L       finite (default 0.63)\n"
         "  -mu M           finite (default -0.64)\n"
         "  -sigma S        Gaussian weight scale in the cloud's unit, >= 0; 0: 2 x the mean neighbour distance\n"
         "                  (default); inf: uniform weights\n"
         "  --devices SPEC  cpu, cpu:N, cuda, cuda:0,1, cuda:0xN\n"
         "  --demo N        no input file: the built-in synthetic scan of N points, 1 <= N <= 100000000\n"
         "  --noise S       demo only: noise standard deviation of the synthetic scan, >= 0 (default 0.004)\n"
         "  --mpi-read WAY  under mpirun: ranges (default) or rank0\n"
         "  -h, --help      this help\n\n"
         "Under mpirun (-np R): each rank takes an equal share of the input, the neighbourhoods are the whole\n"
         "cloud's and each pass's halo goes between the ranks; the output is one process's on the CPU, bit for\n"
         "bit. Each rank reads its share of a binary PCD itself (--mpi-read rank0: rank 0 reads every input and\n"
         "sends the shares); rank 0 reads the input again at the end, to write every field of it.\n" +
         ex::helpFooter ();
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

/** \brief The smoothing line of a filter() call: total ms, and the timings' phases. */
std::string
smoothedLine (double ms, const mg::SmoothTimings& t, int iterations)
{
  return ex::formatted ("Smoothed in %.1f ms: grid %.1f, kNN + elliptic Gabriel %.1f, %d iterations %.1f (%.3f ms/pass), exchange %.1f ms", ms,
                        t.index_ms, t.gabriel_ms, iterations, t.wall_ms, t.passes ? t.smooth_ms / static_cast<double> (t.passes) : 0.0,
                        t.exchange_ms);
}

/** \brief xyz of `out` into the blob, in the input's own types: every other field as read. */
void
writeXyzInto (pcl::PCLPointCloud2& blob, const pcl::PointCloud<pcl::PointXYZ>& out)
{
  const pcl::PCLPointField *fx = ex::fieldNamed (blob, "x"), *fy = ex::fieldNamed (blob, "y"), *fz = ex::fieldNamed (blob, "z");
  for (std::size_t i = 0; i < out.size (); ++i) {
    ex::setFieldValue (blob, i, *fx, out[i].x);
    ex::setFieldValue (blob, i, *fy, out[i].y);
    ex::setFieldValue (blob, i, *fz, out[i].z);
  }
}

/** \brief The filter's settings from the command line. */
struct SmoothSettings
{
  int k = 40, iterations = 100;
  float alpha = 0.65f, lambda = 0.63f, mu = -0.64f;
  double sigma = 0.0;

  void
  apply (mg::GabrielTaubinFilter<pcl::PointXYZ>& f) const
  {
    f.setKSearch (k);
    f.setAlpha (alpha);
    f.setIterations (iterations);
    f.setLambda (lambda);
    f.setMu (mu);
    f.setSigma (sigma);
  }
};

/** \brief Under mpirun: each rank its share, the smoothing across the ranks, rank 0 writes. */
int
runRanks (const ex::ToolRanks& ranks, const std::string& in_file, const std::string& out_file, int demo_n, float noise, const SmoothSettings& set,
          const mg::DevicePool::Ptr& pool, const std::string& mpi_read)
{
  const mg::Communicator::Ptr& comm = ranks.comm ();
  std::size_t total = 0;
  pcl::PointCloud<pcl::PointXYZ>::Ptr share = ranks.inputShare (in_file, demo_n, mpi_read, total, noise);
  print_info ("Devices: %s on each of %d ranks\n", pool->describe ().c_str (), ranks.size ());
  mg::GabrielTaubinFilter<pcl::PointXYZ> f;
  f.setDevicePool (pool);
  f.setCommunicator (comm);
  f.setInputCloud (share);
  set.apply (f);
  pcl::PointCloud<pcl::PointXYZ> mine;
  {
    ex::Stage stage (ex::formatted ("smoothing (neighbourhoods, then %d iterations) over %d ranks", set.iterations, ranks.size ()));
    if (ranks.rank () == 0) f.setProgressCallback (stage.intCallback ()); // one bar, rank 0's
    f.filter (mine);
    f.setProgressCallback (nullptr);
    double ms = stage.milliseconds ();
    comm->allreduceMax (&ms, 1);
    std::uint64_t halo = f.getTimings ().halo_points;
    comm->allreduceSum (&halo, 1);
    double fastest = f.getTimings ().smooth_ms, slowest = fastest; // the ranks' own passes: the slowest sets the pace
    comm->allreduceMin (&fastest, 1);
    comm->allreduceMax (&slowest, 1);
    stage.end (smoothedLine (ms, f.getTimings (), set.iterations) +
               ex::formatted ("; %.2f%% of the points read by another rank each pass; the ranks' passes %.1f-%.1f ms",
                              total ? 100.0 * static_cast<double> (halo) / static_cast<double> (total) : 0.0, fastest, slowest));
    print_info ("  %.2f neighbours per point, sigma %g\n", static_cast<double> (f.getEdges ()) / std::max<std::size_t> (1, total), f.getSigmaUsed ());
  }
  ranks.together ([&] {
    if (mine.size () != share->size ())
      throw ex::ToolError ("the smoothing failed (" + std::to_string (mine.size ()) + " points out for " + std::to_string (share->size ()) + " in)");
  });
  if (demo_n > 0) {
    double sq[2] = {0.0, 0.0};
    for (std::size_t i = 0; i < mine.size (); ++i) {
      const double a = pcl_multigpu_examples::scanDistance (&(*share)[i].x), b = pcl_multigpu_examples::scanDistance (&mine[i].x);
      sq[0] += a * a;
      sq[1] += b * b;
    }
    std::vector<double> all (2 * static_cast<std::size_t> (ranks.size ()));
    comm->allgather (sq, sizeof sq, all.data ());
    double before = 0.0, after = 0.0;
    for (int r = 0; r < ranks.size (); ++r) {
      before += all[2 * static_cast<std::size_t> (r)];
      after += all[2 * static_cast<std::size_t> (r) + 1];
    }
    before = std::sqrt (before / static_cast<double> (total));
    after = std::sqrt (after / static_cast<double> (total));
    print_info ("RMS distance to the true surface: %.6f before, %.6f after (%.2fx closer)\n", before, after, before / after);
  }
  // Every rank's points to rank 0, in rank order; rank 0 writes them into the input's fields.
  share.reset ();
  pcl::PointCloud<pcl::PointXYZ> out;
  ranks.gatherAtRankZero (mine, total, out);
  ranks.together ([&] {
    if (ranks.rank () != 0) return;
    pcl::PCLPointCloud2 blob;
    if (demo_n > 0) {
      pcl::toPCLPointCloud2 (*pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (demo_n), 42, noise), blob);
    } else {
      ex::Stage reading ("reading " + in_file + " again for its fields");
      ex::InputCloud in = ex::loadCloud (in_file);
      if (in.all->size () != total) throw ex::ToolError (in_file + " changed while it was smoothed (" + std::to_string (in.all->size ()) + " points now)");
      blob = std::move (in.blob);
      reading.end (ex::formatted ("Fields: %s", pcl::getFieldsList (blob).c_str ()));
    }
    writeXyzInto (blob, out);
    ex::Stage writing ("writing " + out_file);
    ex::saveCloud (out_file, blob);
    writing.end (ex::formatted ("Wrote %s", out_file.c_str ()));
  });
  return 0;
}

int
run (int argc, char** argv, ex::ToolRanks& ranks)
{
  ex::ArgParser args (argc, argv, helpText (ex::toolName ()));
  int k = 40, iterations = 100, demo_n = 0;
  float alpha = 0.65f, lambda = 0.63f, mu = -0.64f, noise = 0.004f;
  double sigma = 0.0;
  std::string devices;
  args.addInt ("-k", k, 1, 127);
  args.addReal ("-alpha", alpha, 0.0, false, 1.0);
  args.addInt ("-iterations", iterations, 0, 1000000);
  args.addFinite ("-lambda", lambda);
  args.addFinite ("-mu", mu);
  args.addReal ("-sigma", sigma, 0.0, true, std::numeric_limits<float>::max (), true);
  args.addInt ("--demo", demo_n, 1, 100000000);
  args.addReal ("--noise", noise, 0.0, true);
  args.addString ("--devices", devices);
  std::string mpi_read = "ranges";
  args.addString ("--mpi-read", mpi_read, ex::checkMpiRead);
  bool go = false;
  std::string out_file;
  mg::DevicePool::Ptr pool;
  ranks.start (&argc, &argv);
  ranks.together ([&] {
    go = ex::parseToolArgs (args, {"the input file", "the output file"}, {"the output file"});
    if (!go) return;
    if (args.given ("--noise") && !args.given ("--demo")) throw ex::UsageError ("--noise goes with --demo");
    out_file = args.positional ().back ();
    ex::checkOutputPath (out_file, {".pcd", ".ply"});
    pool = ex::makePool (devices);
  });
  if (!go) return 0;
  const bool demo = args.given ("--demo");
  print_info ("pcl_mg_smooth: elliptic Gabriel Taubin smoothing on the pcl_multigpu device pool. For more information, use: %s -h\n",
              argv[0]);
  const SmoothSettings set{k, iterations, alpha, lambda, mu, sigma};
  if (ranks.distributed ())
    return runRanks (ranks, demo ? std::string () : args.positional ()[0], out_file, demo ? demo_n : 0, noise, set, pool, mpi_read);

  // The input as a blob (every field), and its xyz as a PointXYZ cloud.
  pcl::PCLPointCloud2 blob;
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  if (demo) {
    cloud = pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (demo_n), 42, noise);
    pcl::toPCLPointCloud2 (*cloud, blob);
    print_info ("Input: built-in synthetic scan, %zu points, noise %g (seed 42)\n", cloud->size (), noise);
  } else {
    ex::Stage reading ("reading " + args.positional ()[0]);
    ex::InputCloud in = ex::loadCloud (args.positional ()[0]);
    blob = std::move (in.blob);
    cloud = in.all;
    reading.end (ex::formatted ("Input: %s, %zu points (%s)", in.path.c_str (), cloud->size (), pcl::getFieldsList (blob).c_str ()));
  }
  {
    print_info ("Devices: %s\n", pool->describe ().c_str ());
    mg::GabrielTaubinFilter<pcl::PointXYZ> f;
    f.setDevicePool (pool);
    f.setInputCloud (cloud);
    set.apply (f);
    // The bar only on a terminal (tool_progress.h): redirected, its frames would fill a log (and the
    // one-line errors after it). The iterations' count once the neighbourhoods are built.
    pcl::PointCloud<pcl::PointXYZ> out;
    ex::Stage stage (ex::formatted ("smoothing (neighbourhoods, then %d iterations)", iterations));
    f.setProgressCallback (stage.intCallback ());
    f.filter (out);
    f.setProgressCallback (nullptr);
    const double ms = stage.milliseconds ();
    if (out.size () != cloud->size ())
      throw ex::ToolError ("the smoothing failed (" + std::to_string (out.size ()) + " points out for " + std::to_string (cloud->size ()) + " in)");
    const mg::SmoothTimings& t = f.getTimings ();
    stage.end (smoothedLine (ms, t, iterations));
    print_info ("  %.2f neighbours per point, sigma %g\n", static_cast<double> (f.getEdges ()) / std::max<std::size_t> (1, cloud->size ()),
                f.getSigmaUsed ());
    if (demo_n > 0)
      print_info ("RMS distance to the true surface: %.6f before, %.6f after (%.2fx closer)\n", rmsToScanSurface (*cloud),
                  rmsToScanSurface (out), rmsToScanSurface (*cloud) / rmsToScanSurface (out));
    writeXyzInto (blob, out);
    ex::Stage writing ("writing " + out_file);
    ex::saveCloud (out_file, blob);
    writing.end (ex::formatted ("Wrote %s", out_file.c_str ()));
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
