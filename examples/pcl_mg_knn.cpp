// pcl_mg_knn: exact k-nearest neighbours (or radius search) of every point of a cloud on the device
// pool, in PCL's tool style.
//
//   pcl_mg_knn input.{pcd,ply,xyz,off} [-k K] [-r R] [--devices SPEC] [--compare]
//   pcl_mg_knn --demo N [-k K] ...        (a built-in seeded noisy surface of N points, no file)
//   mpirun -np R pcl_mg_knn input ...      (the points partitioned over R ranks: tool_mpi.h)
#include <omp.h>

#include <atomic>
#include <cmath>
#include <cstdio>
#include <random>
#include <string>
#include <vector>

#include <pcl/console/parse.h>
#include <pcl/console/print.h>
#include <pcl/console/time.h>
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/common/point_tests.h>
#include <pcl/search/kdtree.h>

#include "synthetic_scan.h"
#include "tool_common.h"
#include "tool_mpi.h"
#include "tool_progress.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/knn/partitioned_knn.h"

using namespace pcl::console;
namespace mg = pcl::multigpu;

namespace {

std::string
helpText (const std::string& prog)
{
  return "Exact k-nearest neighbours of every point of a cloud, on the pcl_multigpu device pool.\n\n"
         "Usage: " + prog + " input [options]\n"
         "       " + prog + " --demo N [options]      (built-in synthetic scan of N points)\n\n"
         "Options:\n"
         "  -k K              neighbours per point, 1 <= K <= 1048576 (default 16); the lists of every point must\n"
         "                    fit in memory\n"
         "  -r R              radius, R > 0: with -k, at most K within R (hybrid); alone, radius search\n"
         "  --devices SPEC    cpu, cpu:N, cuda, cuda:0,1, cuda:0xN (default: PCL_MULTIGPU_DEVICES, else\n"
         "                    every GPU, else the CPU)\n"
         "  --compare         also run pcl::search::KdTree (FLANN) on the same queries: agreement and speed\n"
         "                    (exit 2 when they disagree)\n"
         "  --demo N          no input file: a seeded noisy surface of N points, 1 <= N <= 100000000\n"
         "  -h, --help        this help\n\n"
         "Under mpirun (a build with MPI), the points are partitioned over the ranks: each rank reads its share\n"
         "of a binary PCD (other files: rank 0 reads and sends each rank its share), rank 0 prints the summary;\n"
         "the rows are those of one process, bit for bit (the rows digest says so). --compare runs on one\n"
         "process only.\n"
         "  --mpi-read rank0  under mpirun, rank 0 reads every input and sends the shares (default: byte ranges)\n" +
         pcl_multigpu_examples::helpFooter ();
}

/** \brief The rows' summary line of a kNN search, and their digest, over every rank. */
void
knnSummary (const pcl_multigpu_examples::ToolRanks& ranks, std::size_t n_rows, std::uint64_t first_row, int width, const std::int32_t* counts,
            const float* d2, double radius, double t_search, std::size_t total, pcl_multigpu_examples::Stage& searching,
            std::uint64_t digest)
{
  namespace ex = pcl_multigpu_examples;
  double mean_kth = 0.0;
  std::uint64_t full = 0;
  for (std::size_t i = 0; i < n_rows; ++i)
    if (counts[i] == width && width > 0) {
      mean_kth += std::sqrt (d2[i * static_cast<std::size_t> (width) + static_cast<std::size_t> (width) - 1]);
      ++full;
    }
  // Summed in rank order (each rank's own sum first): the mean may differ from one process's in its last
  // digits; the digest may not.
  std::vector<double> sums (static_cast<std::size_t> (ranks.size ()));
  ranks.comm ()->allgather (&mean_kth, sizeof mean_kth, sums.data ());
  mean_kth = 0.0;
  for (const double v : sums) mean_kth += v;
  std::uint64_t tally[2] = {full, digest};
  ranks.comm ()->allreduceSum (tally, 2);
  const double qps = static_cast<double> (total) / (t_search * 1e-3) / 1e6;
  searching.end (ex::formatted ("kNN k=%d%s: %llu of %zu points with all k found, mean k-th distance %g; %.1f ms (%.2f M queries/s)", width,
                                radius > 0.0 ? " (capped by -r)" : "", static_cast<unsigned long long> (tally[0]), total,
                                tally[0] ? mean_kth / static_cast<double> (tally[0]) : 0.0, t_search, qps));
  print_info ("Rows digest: %016llx\n", static_cast<unsigned long long> (tally[1]));
  (void) first_row;
}

/** \brief The job over the ranks of an mpirun: each rank its share of the points, the partitioned index. */
int
runRanks (const pcl_multigpu_examples::ToolRanks& ranks, const std::string& file, int demo_n, int k, bool k_given, double radius,
          const mg::DevicePool::Ptr& pool, const std::string& mpi_read)
{
  namespace ex = pcl_multigpu_examples;
  const mg::Communicator::Ptr& comm = ranks.comm ();
  std::size_t total = 0;
  const pcl::PointCloud<pcl::PointXYZ>::Ptr share = ranks.inputShare (file, demo_n, mpi_read, total);
  const bool radius_only = radius > 0.0 && !k_given;
  ranks.together ([&] {
    if (!radius_only) ex::checkListsFit ("-k", share->size (), k); // each rank holds the rows of its share
  });

  print_info ("Devices: %s on each of %d ranks\n", pool->describe ().c_str (), ranks.size ());
  mg::PartitionedKnnIndex index (pool, comm);
  ex::Stage building ("partitions");
  index.build (reinterpret_cast<const float*> (share->data ()), share->size (), sizeof (pcl::PointXYZ), k);
  double t_build = index.stats ().build_ms;
  comm->allreduceMax (&t_build, 1);
  std::uint64_t halo[2] = {index.stats ().halo_points, index.stats ().build_bytes_sent};
  comm->allreduceSum (halo, 2);
  building.end (ex::formatted ("Partitions: %d over %d ranks, %llu valid points, %.2f%% halo copies, %.1f MB sent; built in %.1f ms",
                               index.stats ().parts, ranks.size (), static_cast<unsigned long long> (index.validSize ()),
                               index.validSize () ? 100.0 * static_cast<double> (halo[0]) / static_cast<double> (index.validSize ()) : 0.0,
                               static_cast<double> (halo[1]) / 1e6, t_build));

  ex::Stage searching (radius_only ? ex::formatted ("radius search r=%g", radius) : ex::formatted ("kNN k=%d", k));
  TicToc tt;
  tt.tic ();
  const std::uint64_t first = index.localOffset ();
  if (radius_only) {
    mg::PartitionedRadiusResult rad;
    index.radiusSearch (reinterpret_cast<const float*> (share->data ()), share->size (), sizeof (pcl::PointXYZ), static_cast<float> (radius), rad);
    double t_search = tt.toc ();
    comm->allreduceMax (&t_search, 1);
    std::uint64_t tally[2] = {static_cast<std::uint64_t> (rad.offsets.back ()),
                              ex::rowsDigest (
                                rad.n_queries, first, [&] (std::size_t q) { return rad.offsets[q + 1] - rad.offsets[q]; },
                                [&] (std::size_t q, std::size_t j) { return rad.indices[static_cast<std::size_t> (rad.offsets[q]) + j]; },
                                [&] (std::size_t q, std::size_t j) { return rad.sqr_distances[static_cast<std::size_t> (rad.offsets[q]) + j]; })};
    comm->allreduceSum (tally, 2);
    const double qps = static_cast<double> (total) / (t_search * 1e-3) / 1e6;
    searching.end (ex::formatted ("Radius search r=%g: %llu neighbours in all, %.1f per point; %.1f ms (%.2f M queries/s)", radius,
                                  static_cast<unsigned long long> (tally[0]),
                                  static_cast<double> (tally[0]) / static_cast<double> (std::max<std::size_t> (1, total)), t_search, qps));
    print_info ("Rows digest: %016llx\n", static_cast<unsigned long long> (tally[1]));
  } else {
    mg::PartitionedKnnResult knn;
    index.selfKnn (k, knn, radius > 0.0 ? static_cast<float> (radius) : INFINITY);
    double t_search = tt.toc ();
    comm->allreduceMax (&t_search, 1);
    const std::uint64_t digest = ex::rowsDigest (
      knn.n_queries, first, [&] (std::size_t q) { return knn.counts[q]; }, [&] (std::size_t q, std::size_t j) { return knn.row (q)[j]; },
      [&] (std::size_t q, std::size_t j) { return knn.distRow (q)[j]; });
    knnSummary (ranks, knn.n_queries, first, knn.k, knn.counts.data (), knn.sqr_distances.data (), radius, t_search, total, searching, digest);
  }
  std::uint64_t sent[2] = {index.stats ().queries_forwarded, index.stats ().query_bytes_sent};
  comm->allreduceSum (sent, 2);
  print_info ("Exchange: %llu rows sent on to other partitions, %.1f MB between ranks\n", static_cast<unsigned long long> (sent[0]),
              static_cast<double> (sent[1]) / 1e6);
  return 0;
}

int
run (int argc, char** argv, pcl_multigpu_examples::ToolRanks& ranks)
{
  namespace ex = pcl_multigpu_examples;
  ex::ArgParser args (argc, argv, helpText (ex::toolName ()));
  int k = 16;
  double radius = 0.0;
  std::string devices;
  int demo_n = 0;
  bool compare = false;
  args.addInt ("-k", k, 1, 1 << 20);
  args.addReal ("-r", radius, 0.0, false);
  args.addString ("--devices", devices);
  std::string mpi_read = "ranges";
  args.addString ("--mpi-read", mpi_read, pcl_multigpu_examples::checkMpiRead);
  args.addInt ("--demo", demo_n, 1, 100000000);
  args.addSwitch ("--compare", compare);
  bool go = false;
  mg::DevicePool::Ptr pool;
  ranks.start (&argc, &argv);
  ranks.together ([&] {
    go = ex::parseToolArgs (args, {"the input file"}, {});
    if (go && compare && ranks.distributed ()) throw ex::UsageError ("--compare runs on one process: run it without mpirun");
    if (go) pool = ex::makePool (devices);
  });
  if (!go) return 0;
  const bool k_given = args.given ("-k");
  print_info ("pcl_mg_knn: exact kNN on the pcl_multigpu device pool. For more information, use: %s -h\n", argv[0]);
  if (ranks.distributed ()) {
    return runRanks (ranks, demo_n > 0 ? std::string () : args.positional ()[0], demo_n, k, k_given, radius, pool, mpi_read);
  }

  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  TicToc tt;
  if (demo_n > 0) {
    cloud = pcl_multigpu_examples::syntheticScan (static_cast<std::size_t> (demo_n), 42);
    print_info ("Input: built-in synthetic scan, %zu points (seed 42)\n", cloud->size ());
  } else {
    const std::string file = args.positional ()[0];
    ex::Stage reading ("reading " + file);
    const ex::InputCloud in = ex::loadCloud (file);
    cloud = in.all;
    reading.end (ex::formatted ("Input: %s, %zu points (%zu finite), loaded in %.0f ms", file.c_str (), cloud->size (), in.finite->size (),
                                reading.milliseconds ()));
  }
  if (!(radius > 0.0 && !k_given)) ex::checkListsFit ("-k", cloud->size (), k);

  {
    print_info ("Devices: %s\n", pool->describe ().c_str ());
    mg::KnnIndex index (pool);
    ex::Stage building ("grid");
    tt.tic ();
    index.build (reinterpret_cast<const float*> (cloud->data ()), cloud->size (), sizeof (pcl::PointXYZ), k);
    const double t_build = tt.toc ();
    const auto& g = index.gridParams ();
    building.end (ex::formatted ("Grid: %zu valid points, cell %g, %d x %d x %d cells, %zu occupied; built in %.1f ms", index.validSize (),
                                 g.h, g.dims[0], g.dims[1], g.dims[2], index.occupiedCells (), t_build));

    const bool radius_only = radius > 0.0 && !k_given;
    // One batched call (no count of its own to show): on a terminal, the bar gives its time once it runs
    // two seconds.
    ex::Stage searching (radius_only ? ex::formatted ("radius search r=%g", radius) : ex::formatted ("kNN k=%d", k));
    tt.tic ();
    mg::KnnResult knn;
    mg::RadiusResult rad;
    if (radius_only) {
      index.radiusSearch (reinterpret_cast<const float*> (cloud->data ()), cloud->size (), sizeof (pcl::PointXYZ),
                          static_cast<float> (radius), rad);
    } else {
      index.selfKnn (k, knn, radius > 0.0 ? static_cast<float> (radius) : INFINITY);
    }
    const double t_search = tt.toc ();
    const double qps = static_cast<double> (cloud->size ()) / (t_search * 1e-3) / 1e6;
    if (radius_only) {
      const double mean = static_cast<double> (rad.indices.size ()) / static_cast<double> (std::max<std::size_t> (1, cloud->size ()));
      searching.end (ex::formatted ("Radius search r=%g: %zu neighbours in all, %.1f per point; %.1f ms (%.2f M queries/s)", radius,
                                    rad.indices.size (), mean, t_search, qps));
      print_info ("Rows digest: %016llx\n",
                  static_cast<unsigned long long> (ex::rowsDigest (
                    rad.n_queries, 0, [&] (std::size_t q) { return rad.offsets[q + 1] - rad.offsets[q]; },
                    [&] (std::size_t q, std::size_t j) { return rad.indices[static_cast<std::size_t> (rad.offsets[q]) + j]; },
                    [&] (std::size_t q, std::size_t j) { return rad.sqr_distances[static_cast<std::size_t> (rad.offsets[q]) + j]; })));
    } else {
      const std::uint64_t digest = ex::rowsDigest (
        knn.n_queries, 0, [&] (std::size_t q) { return knn.counts[q]; }, [&] (std::size_t q, std::size_t j) { return knn.row (q)[j]; },
        [&] (std::size_t q, std::size_t j) { return knn.distRow (q)[j]; });
      knnSummary (ranks, knn.n_queries, 0, knn.k, knn.counts.data (), knn.sqr_distances.data (), radius, t_search, knn.n_queries, searching,
                  digest);
    }

    if (compare && !radius_only) {
      pcl::search::KdTree<pcl::PointXYZ> tree;
      ex::Stage comparing ("pcl::search::KdTree (FLANN)");
      tt.tic ();
      tree.setInputCloud (cloud);
      const std::size_t n = cloud->size ();
      std::size_t same_idx = 0, same_dist = 0, valid = 0;
      std::atomic<std::size_t> searched (0); // for the bar: about every 4096th query counts 4096
      comparing.update (0, n);
#pragma omp parallel reduction(+ : same_idx, same_dist, valid)
      {
        pcl::Indices idx;
        std::vector<float> d2;
#pragma omp for schedule(dynamic, 256)
        for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
          if (!pcl::isFinite ((*cloud)[i])) continue;
          ++valid;
          const int found = radius > 0.0 ? tree.radiusSearch ((*cloud)[i], radius, idx, d2, static_cast<unsigned> (k))
                                         : tree.nearestKSearch ((*cloud)[i], k, idx, d2);
          bool si = found == knn.counts[i], sd = si;
          for (int j = 0; j < found && (si || sd); ++j) {
            si = si && idx[j] == knn.row (i)[j];
            sd = sd && d2[j] == knn.distRow (i)[j];
          }
          same_idx += si;
          same_dist += sd;
          if ((i & 4095) == 4095) comparing.update (std::min (n, searched += 4096), n);
        }
      }
      const double t_flann = tt.toc ();
      comparing.end (ex::formatted ("pcl::search::KdTree (FLANN, %d threads): %.1f ms build + search; pcl_multigpu %.1f ms: %.2fx",
                                    omp_get_max_threads (), t_flann, t_build + t_search, t_flann / (t_build + t_search)));
      print_info ("Agreement: %zu of %zu points with identical neighbours, %zu with identical distances"
                  " (neighbours can differ only among equal distances)\n",
                  same_idx, valid, same_dist);
      if (same_dist != valid) {
        ex::printErrorLine ("disagreement with pcl::search::KdTree");
        return 2;
      }
    }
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
