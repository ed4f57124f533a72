// bench/knn: the paper's Section 5.1 kNN workloads on the engine, side by side with pcl::search::KdTree
// (FLANN) and nanoflann on the same points, same k, same threads.
//
//   knn [--devices SPEC] [--n N] [--nq NQ] [--k K] [--workloads q1,q2,q3,self] [--repeat R]
//       [--check C] [--peers] [--sweep] [--threads T] [--seed S]
//
// Reference: N points uniform in [-1,1]^3. Query1: NQ uniform in [-1,1]^3; Query2 in [-1.05,1.05]^3;
// Query3 in [-0.95,0.95]^3; self: the reference points. Points come from a seeded splitmix64 hash
// (bench_common.h). Defaults: 30M / 25M on a GPU pool, 1M / 1M on the CPU. The engine's times are the
// median of R runs after one warm-up: grid build (points already uploaded), upload of the points, search
// (query upload, query sort and kernel; results left in device memory). --check C compares C queries
// of every run with brute force. --peers runs FLANN and nanoflann (build + search, all threads) and
// prints the ratios; --sweep times a range of cell sizes (points per cell) and k, and the query order
// (by cell or as given) at the default cell size. The table's GB/s: grid points, queries and results
// (compulsory bytes) over the search time; cand/q: grid points a query looks at (the portable functor on
// the same grid, 20,000 sampled queries, when --check > 0); scratch: the search's working memory beyond the
// points, grid and results (KnnTimings::scratch_bytes: a chunk's copy of the queries, their sort) as a
// share of the results' size.
#include <omp.h>

#include <cmath>
#include <cstdio>
#include <memory>
#include <nanoflann.hpp>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/search/kdtree.h>
#include <random>
#include <sstream>

#include "bench_common.h"
#include "pcl_multigpu/grid/host_grid.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/knn/knn_kernel.h"

using namespace pcl::multigpu;

namespace {

struct Workload
{
  std::string name;
  float lo, hi;
  bool self;
};

struct Row
{
  std::string workload;
  double upload = 0, build = 0, search = 0, total = 0;
  int wrong = -1;
  double gbs = 0;        ///< compulsory bytes (grid points, queries, results) over the search time
  double candidates = 0; ///< grid points a query looks at (the portable functor on the same grid, a sample)
  double scratch = 0;    ///< the search's working memory over the results' size (KnnTimings::scratch_bytes)
};

/** \brief Mean candidates per query: the portable functor over a host copy of the index's grid (the
 *  same cell edge and box), on `sample` queries. The warp kernel looks at the same blocks, so nearly the
 *  same points. */
double
candidatesPerQuery (const KnnIndex& index, const std::vector<float>& ref, const float* queries, std::size_t n_queries, int k,
                    std::size_t sample, std::uint64_t seed)
{
  HostGrid hg;
  GridParams p = index.gridParams ();
  hg.build (reinterpret_cast<const char*> (ref.data ()), ref.size () / 3, 3 * sizeof (float), p, false, 0.0, 0);
  const GridView g = hg.view ();
  std::mt19937_64 rng (seed + 11);
  std::vector<std::size_t> which (sample);
  for (auto& x : which) x = rng () % n_queries;
  double total = 0;
#pragma omp parallel reduction(+ : total)
  {
    std::vector<std::uint64_t> keys (static_cast<std::size_t> (k));
#pragma omp for schedule(dynamic, 64)
    for (std::int64_t t = 0; t < static_cast<std::int64_t> (sample); ++t) {
      const float* q = queries + 3 * which[static_cast<std::size_t> (t)];
      KnnList list{keys.data (), std::min<int> (k, static_cast<int> (g.p.n_valid)), 0};
      std::uint32_t seen = 0;
      knnSearch (g, q[0], q[1], q[2], INFINITY, list, &seen);
      total += seen;
    }
  }
  return total / static_cast<double> (sample);
}

/** \brief Brute force for a few queries, compared with a host copy of their rows. */
int
countWrong (const std::vector<float>& ref, const float* queries, const std::vector<std::size_t>& which, int k,
            const std::vector<std::int32_t>& idx, const std::vector<float>& d2)
{
  int wrong = 0;
#pragma omp parallel for reduction(+ : wrong) schedule(dynamic, 1)
  for (std::int64_t t = 0; t < static_cast<std::int64_t> (which.size ()); ++t) {
    const float* q = queries + 3 * which[static_cast<std::size_t> (t)];
    std::vector<std::pair<float, std::int32_t>> best;
    best.reserve (static_cast<std::size_t> (k) + 1);
    for (std::size_t i = 0; i < ref.size () / 3; ++i) {
      const float d = squaredDistance (q[0], q[1], q[2], ref[3 * i], ref[3 * i + 1], ref[3 * i + 2]);
      if (static_cast<int> (best.size ()) < k || d < best.back ().first ||
          (d == best.back ().first && static_cast<std::int32_t> (i) < best.back ().second)) {
        best.emplace_back (d, static_cast<std::int32_t> (i));
        std::sort (best.begin (), best.end ());
        if (static_cast<int> (best.size ()) > k) best.pop_back ();
      }
    }
    bool ok = true;
    for (int j = 0; j < k && ok; ++j)
      ok = d2[static_cast<std::size_t> (t) * k + j] == best[static_cast<std::size_t> (j)].first &&
           idx[static_cast<std::size_t> (t) * k + j] == best[static_cast<std::size_t> (j)].second;
    wrong += ok ? 0 : 1;
  }
  return wrong;
}

Row
runEngine (const DevicePool::Ptr& pool, const std::vector<float>& ref, const Workload& w, std::size_t nq, int k, int repeat,
           int check, std::uint64_t seed, double points_per_cell, bool on_devices, bool cell_order = true)
{
  const std::vector<float> queries = w.self ? std::vector<float> () : bench::uniformCube (nq, w.lo, w.hi, seed + 1);
  const std::size_t n_queries = w.self ? ref.size () / 3 : nq;
  std::vector<double> up, bu, se, to;
  Row row;
  row.workload = w.name;
  for (int r = 0; r <= repeat; ++r) { // r == 0: warm-up
    KnnIndex index (pool);
    if (points_per_cell > 0) index.setPointsPerCell (points_per_cell);
    index.setQueryCellOrder (cell_order);
    index.build (ref.data (), ref.size () / 3, 3 * sizeof (float), k);
    const KnnTimings tb = index.lastTimings ();
    DeviceKnnResult dev;
    KnnResult host;
    if (w.self) {
      if (on_devices) index.selfKnnOnDevices (k, dev);
      else index.selfKnn (k, host);
    } else if (on_devices) {
      index.knnOnDevices (queries.data (), nq, 3 * sizeof (float), k, dev);
    } else {
      index.knn (queries.data (), nq, 3 * sizeof (float), k, host);
    }
    const KnnTimings ts = index.lastTimings ();
    if (r > 0) {
      up.push_back (tb.upload_ms + ts.upload_ms);
      bu.push_back (tb.build_ms);
      se.push_back (ts.search_ms);
      to.push_back (tb.build_ms + ts.search_ms);
      const double results = static_cast<double> (n_queries) * (8.0 * std::min<double> (k, static_cast<double> (ref.size () / 3)) + 4.0);
      row.scratch = std::max (row.scratch, static_cast<double> (ts.scratch_bytes) / results);
    }
    if (r == repeat && check > 0) {
      std::mt19937_64 rng (seed + 7);
      std::vector<std::size_t> which (static_cast<std::size_t> (check));
      for (auto& x : which) x = rng () % n_queries;
      const KnnResult all = on_devices ? dev.toHost () : std::move (host);
      std::vector<std::int32_t> idx;
      std::vector<float> d2;
      for (std::size_t q : which) {
        idx.insert (idx.end (), all.row (q), all.row (q) + all.k);
        d2.insert (d2.end (), all.distRow (q), all.distRow (q) + all.k);
      }
      row.wrong = countWrong (ref, w.self ? ref.data () : queries.data (), which, all.k, idx, d2);
      row.candidates = candidatesPerQuery (index, ref, w.self ? ref.data () : queries.data (), n_queries, k, 20000, seed);
    }
  }
  row.upload = bench::median (up);
  row.build = bench::median (bu);
  row.search = bench::median (se);
  row.total = bench::median (to);
  const double kk = std::min<double> (k, static_cast<double> (ref.size () / 3));
  const double bytes = 16.0 * static_cast<double> (ref.size () / 3) + (w.self ? 0.0 : 12.0 * static_cast<double> (n_queries)) +
                       static_cast<double> (n_queries) * (8.0 * kk + 4.0);
  row.gbs = row.search > 0 ? bytes / (row.search * 1e6) : 0.0;
  return row;
}

struct PointCloudAdaptor
{
  const std::vector<float>& v;
  std::size_t kdtree_get_point_count () const { return v.size () / 3; }
  float kdtree_get_pt (std::size_t i, std::size_t d) const { return v[3 * i + d]; }
  template <class B>
  bool kdtree_get_bbox (B&) const { return false; }
};

double
runFlann (const std::vector<float>& ref, const std::vector<float>& queries, int k)
{
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  cloud->resize (ref.size () / 3);
  for (std::size_t i = 0; i < cloud->size (); ++i) (*cloud)[i] = pcl::PointXYZ (ref[3 * i], ref[3 * i + 1], ref[3 * i + 2]);
  const double t0 = omp_get_wtime ();
  pcl::search::KdTree<pcl::PointXYZ> tree;
  tree.setInputCloud (cloud);
  const std::size_t nq = queries.size () / 3;
#pragma omp parallel
  {
    pcl::Indices idx;
    std::vector<float> d2;
#pragma omp for schedule(dynamic, 256)
    for (std::int64_t i = 0; i < static_cast<std::int64_t> (nq); ++i) {
      const pcl::PointXYZ q (queries[3 * i], queries[3 * i + 1], queries[3 * i + 2]);
      tree.nearestKSearch (q, k, idx, d2);
    }
  }
  return 1e3 * (omp_get_wtime () - t0);
}

double
runNanoflann (const std::vector<float>& ref, const std::vector<float>& queries, int k)
{
  using Tree = nanoflann::KDTreeSingleIndexAdaptor<nanoflann::L2_Simple_Adaptor<float, PointCloudAdaptor>, PointCloudAdaptor, 3>;
  const double t0 = omp_get_wtime ();
  PointCloudAdaptor adaptor{ref};
  Tree tree (3, adaptor, nanoflann::KDTreeSingleIndexAdaptorParams (10));
  tree.buildIndex ();
  const std::size_t nq = queries.size () / 3;
#pragma omp parallel
  {
    std::vector<std::uint32_t> idx (static_cast<std::size_t> (k));
    std::vector<float> d2 (static_cast<std::size_t> (k));
#pragma omp for schedule(dynamic, 256)
    for (std::int64_t i = 0; i < static_cast<std::int64_t> (nq); ++i)
      tree.knnSearch (&queries[3 * i], static_cast<std::size_t> (k), idx.data (), d2.data ());
  }
  return 1e3 * (omp_get_wtime () - t0);
}

double
runEngineOnce (const DevicePool::Ptr& pool, const std::vector<float>& ref, const std::vector<float>& queries, int k, bool self)
{
  // End to end as a CPU user sees it: build + search + results in host memory.
  const double t0 = omp_get_wtime ();
  KnnIndex index (pool);
  index.build (ref.data (), ref.size () / 3, 3 * sizeof (float), k);
  KnnResult r;
  if (self) index.selfKnn (k, r);
  else index.knn (queries.data (), queries.size () / 3, 3 * sizeof (float), k, r);
  return 1e3 * (omp_get_wtime () - t0);
}

} // namespace

int
main (int argc, char** argv)
{
  if (bench::flag (argc, argv, "-h") || bench::flag (argc, argv, "--help")) {
    std::printf ("usage: knn [--devices SPEC] [--n N] [--nq NQ] [--k K] [--workloads q1,q2,q3,self] [--repeat R]\n"
                 "           [--check C] [--peers] [--sweep] [--threads T] [--seed S] [--host-results]\n");
    return 0;
  }
  const std::string spec = bench::arg (argc, argv, "--devices", "");
  DevicePool::Ptr pool = spec.empty () ? defaultDevicePool () : DevicePool::create (spec);
  const bool gpu = pool->allCuda ();
  const std::size_t n = std::stoull (bench::arg (argc, argv, "--n", gpu ? "30000000" : "1000000"));
  const std::size_t nq = std::stoull (bench::arg (argc, argv, "--nq", gpu ? "25000000" : "1000000"));
  const int k = std::stoi (bench::arg (argc, argv, "--k", "40"));
  const int repeat = std::stoi (bench::arg (argc, argv, "--repeat", "3"));
  const int check = std::stoi (bench::arg (argc, argv, "--check", "200"));
  const std::uint64_t seed = std::stoull (bench::arg (argc, argv, "--seed", "12345"));
  const int threads = std::stoi (bench::arg (argc, argv, "--threads", "0"));
  const bool on_devices = !bench::flag (argc, argv, "--host-results");
  if (threads > 0) omp_set_num_threads (threads);
  std::string wl = bench::arg (argc, argv, "--workloads", "q1,q2,q3,self");

  std::printf ("pcl_multigpu bench/knn: devices %s, N=%zu NQ=%zu k=%d, %d repeats, %d host threads\n",
               pool->describe ().c_str (), n, nq, k, repeat, omp_get_max_threads ());
  const std::vector<float> ref = bench::uniformCube (n, -1.f, 1.f, seed);
  const std::vector<Workload> all = {{"q1", -1.f, 1.f, false}, {"q2", -1.05f, 1.05f, false}, {"q3", -0.95f, 0.95f, false}, {"self", -1.f, 1.f, true}};

  if (bench::flag (argc, argv, "--sweep")) {
    std::printf ("\nsweep (Query1, N=%zu NQ=%zu): points per cell x k, median ms build+search\n%8s", n, nq, "m \\ k");
    const int ks[] = {10, 40, 100};
    for (int kk : ks) std::printf ("%12d", kk);
    std::printf ("\n");
    for (double m : {2.0, 4.0, 8.0, 14.0, 20.0, 32.0, 48.0}) {
      std::printf ("%8.0f", m);
      for (int kk : ks) {
        const Row r = runEngine (pool, ref, all[0], nq, kk, std::max (1, repeat), 0, seed, m, on_devices);
        std::printf ("%12.1f", r.total);
        std::fflush (stdout);
      }
      std::printf ("\n");
    }
    // Query order: the default cell size, the queries as generated (random order) instead of by cell.
    std::printf ("%8s", "unsorted");
    for (int kk : ks) {
      const Row r = runEngine (pool, ref, all[0], nq, kk, std::max (1, repeat), 0, seed, 0.0, on_devices, false);
      std::printf ("%12.1f", r.total);
      std::fflush (stdout);
    }
    std::printf ("   (default cell size, queries in their given order)\n%8s", "sorted");
    for (int kk : ks) {
      const Row r = runEngine (pool, ref, all[0], nq, kk, std::max (1, repeat), 0, seed, 0.0, on_devices, true);
      std::printf ("%12.1f", r.total);
      std::fflush (stdout);
    }
    std::printf ("   (default cell size, queries by cell: the engine's default)\n");
  }

  std::printf ("\n%-6s %10s %10s %10s %10s %8s %14s %8s %8s %8s\n", "work", "upload_ms", "build_ms", "search_ms", "total_ms", "wrong", "Mqueries/s",
               "GB/s", "cand/q", "scratch");
  for (const Workload& w : all) {
    if (wl.find (w.name) == std::string::npos) continue;
    const Row r = runEngine (pool, ref, w, nq, k, repeat, check, seed, 0.0, on_devices);
    const double qn = w.self ? static_cast<double> (n) : static_cast<double> (nq);
    char cand[16] = "-"; // only with --check
    if (check > 0) std::snprintf (cand, sizeof cand, "%.1f", r.candidates);
    std::printf ("%-6s %10.1f %10.1f %10.1f %10.1f %5d/%-3d %14.1f %8.1f %8s %7.1f%%\n", r.workload.c_str (), r.upload, r.build, r.search,
                 r.total, r.wrong, check, qn / (r.search * 1e3), r.gbs, cand, 100.0 * r.scratch);
    std::fflush (stdout);
  }

  if (bench::flag (argc, argv, "--peers")) {
    // Same points, same k, same threads, end to end (build + search + results on the host).
    std::printf ("\npeers, end to end (build + search, results in host memory), %d threads:\n", omp_get_max_threads ());
    std::printf ("%-6s %12s %12s %12s %10s %10s\n", "work", "engine_ms", "flann_ms", "nanoflann_ms", "vs_flann", "vs_nano");
    for (const Workload& w : all) {
      if (wl.find (w.name) == std::string::npos) continue;
      const std::vector<float> queries = w.self ? ref : bench::uniformCube (nq, w.lo, w.hi, seed + 1);
      runEngineOnce (pool, ref, queries, k, w.self); // warm-up
      std::vector<double> e, f, s;
      for (int r = 0; r < std::max (1, repeat); ++r) {
        e.push_back (runEngineOnce (pool, ref, queries, k, w.self));
        f.push_back (runFlann (ref, queries, k));
        s.push_back (runNanoflann (ref, queries, k));
      }
      const double me = bench::median (e), mf = bench::median (f), ms = bench::median (s);
      std::printf ("%-6s %12.1f %12.1f %12.1f %9.2fx %9.2fx\n", w.name.c_str (), me, mf, ms, mf / me, ms / me);
      std::fflush (stdout);
    }
  }
  return 0;
}
