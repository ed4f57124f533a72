// pcl_mg_icp: register a source cloud to a target on the pcl_multigpu device pool, in the style of PCL's
// pcl_icp. Prints the transform, the fitness, the iterations and the time per iteration; writes the
// aligned source.
//
//   pcl_mg_icp source target aligned.{pcd,ply} (inputs .pcd, .ply, .xyz, .off) [-i 50] [-d 0.05] [--reciprocal |
//              --bidirectional] [--plane] [--init tx,ty,tz,rx,ry,rz (degrees)] [--devices SPEC]
//   pcl_mg_icp --demo N aligned.pcd ...   (two built-in synthetic views, the second moved by a known pose)
//   mpirun -np R pcl_mg_icp source target aligned.pcd ...   (each rank its shares; one output)
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <sstream>
#include <limits>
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
#include "tool_mpi.h"
#include "tool_progress.h"
#include "pcl/multigpu/distributed_search.h"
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
         "error (exit 1), as PCL's ICP reports no correspondences.\n\n"
         "Under mpirun (-np R): each rank takes an equal share of each input (its byte range of a binary PCD,\n"
         "or from rank 0 with --mpi-read rank0; with --demo, of the two views every rank makes); the loop runs\n"
         "across the ranks with exact sums (the same transform bits for every R; within about 1e-9 of the run\n"
         "alone's); rank 0 writes the output.\n" +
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

/** \brief The error of a cloud with fewer than 3 distinct finite points (m of them finite). */
ex::ToolError
tooFewPoints (const std::string& file, bool target, std::uint64_t m)
{
  return ex::ToolError (file + ": ICP needs at least 3 distinct finite points, the " + (target ? "target" : "source") + " has " +
                        (m < 3 ? std::to_string (m) + (m == 1 ? " point" : " points") : "fewer than 3 distinct ones") +
                        ": fewer than 3 correspondences are possible, no pose");
}

/** \brief The error of a run that found fewer than 3 pairs within -d, after `it` iterations. */
ex::ToolError
tooFewPairs (const std::string& between, double max_d, int it)
{
  char d[32];
  std::snprintf (d, sizeof (d), "%g", max_d);
  return ex::ToolError ("ICP found fewer than 3 correspondences between " + between + " within -d " + d +
                        (it == 0 ? std::string (" at the first iteration") : " after " + std::to_string (it) + (it == 1 ? " iteration" : " iterations")) +
                        ": no pose; try a larger -d or a better --init");
}

/** \brief --demo's clouds: two views of the synthetic scan of n points, 60% overlap, the source moved by a
 *  known pose (truth). */
void
demoViews (int n, Cloud::Ptr& src, Cloud::Ptr& tgt, Eigen::Matrix4f& truth)
{
  Cloud::Ptr a = pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (n), 1), b = pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (n), 2);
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
}

/** \brief The error of a pose against the truth: degrees and translation. */
void
printPoseError (const Eigen::Matrix4f& m, const Eigen::Matrix4f& truth)
{
  const Eigen::Matrix4d d = m.cast<double> ().inverse () * truth.cast<double> ();
  const double deg = std::acos (std::min (1.0, std::max (-1.0, 0.5 * (d.topLeftCorner<3, 3> ().trace () - 1.0)))) * 180.0 / M_PI;
  print_info ("Error against the true pose: %.4f degrees, %.6f in translation\n", deg, (m.block<3, 1> (0, 3) - truth.block<3, 1> (0, 3)).norm ());
}

/** \brief The tool's ICP settings, alone and under mpirun alike. */
void
configure (mg::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ>& icp, const mg::DevicePool::Ptr& pool, int iterations, double max_d, bool reciprocal,
           bool bidirectional, bool plane)
{
  icp.setDevicePool (pool);
  icp.setMaximumIterations (iterations);
  icp.setMaxCorrespondenceDistance (max_d);
  icp.setTransformationEpsilon (1e-10);
  icp.setUseReciprocalCorrespondences (reciprocal);
  icp.setUseBidirectionalCorrespondences (bidirectional);
  icp.setUsePointToPlane (plane);
}

/** \brief Under mpirun: each rank its shares of both clouds (finite points, in the files' order), the loop
 *  across the ranks, rank 0 prints and writes. */
int
runRanks (const ex::ToolRanks& ranks, std::vector<std::string> files, const std::string& out, int demo_n, int iterations, double max_d,
          bool reciprocal, bool bidirectional, bool plane, const Eigen::Matrix4f& guess, const mg::DevicePool::Ptr& pool,
          const std::string& mpi_read)
{
  const mg::Communicator::Ptr& comm = ranks.comm ();
  Cloud::Ptr share[2];
  std::size_t total[2] = {0, 0};
  Eigen::Matrix4f truth = Eigen::Matrix4f::Identity ();
  if (demo_n > 0) { // every rank makes both views and keeps its shares: nothing to send
    Cloud::Ptr both[2];
    demoViews (demo_n, both[0], both[1], truth);
    for (int c = 0; c < 2; ++c) {
      std::size_t b, e;
      ranks.share (both[c]->size (), b, e);
      share[c].reset (new Cloud);
      share[c]->assign (both[c]->begin () + static_cast<std::ptrdiff_t> (b), both[c]->begin () + static_cast<std::ptrdiff_t> (e), 1);
    }
    files = {"the demo source", "the demo target"};
  } else {
    for (int c = 0; c < 2; ++c) {
      const Cloud::Ptr all = ranks.inputShare (files[static_cast<std::size_t> (c)], 0, mpi_read, total[c]);
      share[c].reset (new Cloud);
      for (const auto& p : *all)
        if (std::isfinite (p.x) && std::isfinite (p.y) && std::isfinite (p.z)) share[c]->push_back (p);
    }
  }
  // At least 3 distinct finite points a cloud, over the ranks: each rank offers up to 3 distinct ones.
  for (int c = 0; c < 2; ++c) {
    float mine[10] = {0};
    std::size_t k = 0;
    for (const auto& p : *share[c]) {
      bool seen = false;
      for (std::size_t j = 0; j < k; ++j) seen = seen || (mine[1 + 3 * j] == p.x && mine[2 + 3 * j] == p.y && mine[3 + 3 * j] == p.z);
      if (seen) continue;
      mine[1 + 3 * k] = p.x;
      mine[2 + 3 * k] = p.y;
      mine[3 + 3 * k] = p.z;
      if (++k == 3) break;
    }
    mine[0] = static_cast<float> (k);
    std::vector<float> all (10 * static_cast<std::size_t> (ranks.size ()));
    comm->allgather (mine, sizeof mine, all.data ());
    std::vector<std::array<float, 3>> distinct;
    for (int r = 0; r < ranks.size (); ++r)
      for (std::size_t j = 0; j < static_cast<std::size_t> (all[10 * static_cast<std::size_t> (r)]); ++j) {
        const std::array<float, 3> p{all[10 * static_cast<std::size_t> (r) + 1 + 3 * j], all[10 * static_cast<std::size_t> (r) + 2 + 3 * j],
                                     all[10 * static_cast<std::size_t> (r) + 3 + 3 * j]};
        if (std::find (distinct.begin (), distinct.end (), p) == distinct.end ()) distinct.push_back (p);
      }
    std::uint64_t m = share[c]->size ();
    comm->allreduceSum (&m, 1);
    ranks.together ([&] {
      if (distinct.size () >= 3 || ranks.rank () != 0) return;
      throw tooFewPoints (files[static_cast<std::size_t> (c)], c == 1, m);
    });
  }
  std::uint64_t finite[2] = {share[0]->size (), share[1]->size ()};
  comm->allreduceSum (finite, 2);
  print_info ("Input: %s (%llu points) -> %s (%llu points), over %d ranks\n", files[0].c_str (), static_cast<unsigned long long> (finite[0]),
              files[1].c_str (), static_cast<unsigned long long> (finite[1]), ranks.size ());
  print_info ("Devices: %s on each of %d ranks\n", pool->describe ().c_str (), ranks.size ());
  mg::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> icp;
  configure (icp, pool, iterations, max_d, reciprocal, bidirectional, plane);
  icp.setCommunicator (comm);
  TicToc tt;
  tt.tic ();
  icp.setInputTarget (share[1]);
  icp.setInputSource (share[0]);
  Cloud aligned;
  ex::CapturedStderr said;
  icp.align (aligned, guess);
  double ms = tt.toc ();
  comm->allreduceMax (&ms, 1);
  const bool none = icp.getConvergeCriteria ()->getConvergenceState () ==
                    pcl::registration::DefaultConvergenceCriteria<float>::CONVERGENCE_CRITERIA_NO_CORRESPONDENCES;
  if (none) said.text ();
  else said.release ();
  ranks.together ([&] {
    if (!none || ranks.rank () != 0) return;
    throw tooFewPairs (demo_n > 0 ? "the two demo views" : files[0] + " and " + files[1], max_d, icp.iterations ());
  });
  if (none) throw ex::QuietExit ();
  const Eigen::Matrix4f m = icp.getFinalTransformation ();
  print_info ("%s after %d iterations in %.1f ms over %d ranks\n", icp.hasConverged () ? "Converged" : "Did not converge", icp.iterations (), ms,
              ranks.size ());
  // Fitness as the run alone reports it, over every rank's aligned points: their nearest target points.
  mg::DistributedKdSearch<pcl::PointXYZ> tree (comm, pool);
  tree.setInputCloud (share[1], 1);
  Cloud::Ptr moved (new Cloud);
  pcl::transformPointCloud (*share[0], *moved, m);
  mg::PartitionedKnnResult nn;
  tree.nearestKSearchFlat (*moved, pcl::Indices (), 1, nn);
  double part[4] = {0, 0, 0, 0}; // sum and count over all, over the pairs within -d
  for (std::size_t i = 0; i < nn.n_queries; ++i)
    if (nn.counts[i] > 0) {
      const double d2 = nn.distRow (i)[0];
      part[0] += d2;
      part[1] += 1;
      if (d2 <= max_d * max_d) {
        part[2] += d2;
        part[3] += 1;
      }
    }
  std::vector<double> parts (4 * static_cast<std::size_t> (ranks.size ()));
  comm->allgather (part, sizeof part, parts.data ());
  double fit[4] = {0, 0, 0, 0}; // added in rank order: the same on every rank
  for (int r = 0; r < ranks.size (); ++r)
    for (int j = 0; j < 4; ++j) fit[j] += parts[4 * static_cast<std::size_t> (r) + static_cast<std::size_t> (j)];
  print_info ("Fitness (pcl::Registration::getFitnessScore(): mean squared distance from the aligned source to its "
              "nearest target point): %g; over the pairs within -d: %g\n",
              fit[1] > 0 ? fit[0] / fit[1] : std::numeric_limits<double>::max (), fit[3] > 0 ? fit[2] / fit[3] : std::numeric_limits<double>::max ());
  print_info ("Transform:\n");
  for (int r = 0; r < 4; ++r) print_info ("  %10.6f %10.6f %10.6f %10.6f\n", m (r, 0), m (r, 1), m (r, 2), m (r, 3));
  if (demo_n > 0) printPoseError (m, truth);
  // Every rank's aligned points to rank 0, in rank order: the output as one process writes it.
  std::uint64_t n_aligned = aligned.size ();
  comm->allreduceSum (&n_aligned, 1);
  Cloud all;
  ranks.gatherAtRankZero (aligned, static_cast<std::size_t> (n_aligned), all);
  ranks.together ([&] {
    if (ranks.rank () != 0) return;
    ex::saveCloud (out, all);
    print_info ("Wrote %s\n", out.c_str ());
  });
  return 0;
}

int
run (int argc, char** argv, ex::ToolRanks& ranks)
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
  std::string mpi_read = "ranges";
  args.addString ("--mpi-read", mpi_read, ex::checkMpiRead);
  bool go = false;
  std::string out;
  mg::DevicePool::Ptr pool;
  ranks.start (&argc, &argv);
  ranks.together ([&] {
    go = ex::parseToolArgs (args, {"the source file", "the target file", "the output file"}, {"the output file"});
    if (!go) return;
    if (reciprocal && bidirectional) throw ex::UsageError ("give --reciprocal or --bidirectional, not both");
    out = args.positional ().back ();
    ex::checkOutputPath (out, {".pcd", ".ply"});
    pool = ex::makePool (devices);
  });
  if (!go) return 0;
  const bool demo = args.given ("--demo");
  print_info ("pcl_mg_icp: ICP on the pcl_multigpu device pool. For more information, use: %s -h\n", argv[0]);
  Eigen::Matrix4f guess = Eigen::Matrix4f::Identity ();
  if (!init.empty ()) {
    std::vector<double> t;
    ex::parseRealList (init, 6, t);
    float v[6];
    for (int i = 0; i < 6; ++i) v[i] = static_cast<float> (t[static_cast<std::size_t> (i)]);
    guess = pose (v);
  }
  if (ranks.distributed ())
    return runRanks (ranks, args.positional (), out, demo ? demo_n : 0, iterations, max_d, reciprocal, bidirectional, plane, guess, pool, mpi_read);
  Cloud::Ptr src, tgt;
  Eigen::Matrix4f truth = Eigen::Matrix4f::Identity ();
  if (demo) {
    demoViews (demo_n, src, tgt, truth);
    print_info ("Input: two views of the built-in synthetic scan, %zu and %zu points; true pose: 2, -3, 4 degrees, (0.02, -0.01, 0.015)\n",
                src->size (), tgt->size ());
  } else {
    const auto& files = args.positional ();
    src = ex::loadCloud (files[0]).finite;
    tgt = ex::loadCloud (files[1]).finite;
    for (int i = 0; i < 2; ++i) {
      const Cloud& c = i ? *tgt : *src;
      if (hasThreeDistinct (c)) continue;
      throw tooFewPoints (files[static_cast<std::size_t> (i)], i == 1, c.size ());
    }
    print_info ("Input: %s (%zu points) -> %s (%zu points)\n", files[0].c_str (), src->size (), files[1].c_str (), tgt->size ());
  }
  {
    print_info ("Devices: %s\n", pool->describe ().c_str ());
    mg::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> icp;
    configure (icp, pool, iterations, max_d, reciprocal, bidirectional, plane);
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
      const auto& f = args.positional ();
      throw tooFewPairs (demo ? "the two demo views" : f[0] + " and " + f[1], max_d, icp.iterations ());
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
    if (demo) printPoseError (m, truth);
    ex::saveCloud (out, aligned);
    print_info ("Wrote %s\n", out.c_str ());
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
