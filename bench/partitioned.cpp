// bench/partitioned: the partitioned kNN (knn/partitioned_knn.h, issue 29) beside the replicated KnnIndex,
// in one process: its partitions resident on the pool's devices, and streamed through them out of core
// under a device memory budget. Self-kNN of n points, results in host memory.
//
//   partitioned [--n 30000000] [--k 16] [--devices cuda:0] [--budgets-mb 0,8192] [--parts 0] [--repeat 2]
//               [--no-peer] [--check 64] [--shape sphere|cube] [--oriented KO]
//
// --oriented KO: instead of the self-kNN, normals of k neighbours and their orientation over a graph of
// KO (partitionedOrientedNormals beside orientedNormals of one KnnIndex, the peer): times by step (the
// normals with their search, the graph's search, the forest), "same" over every output bit.
//
// Rows: the peer (KnnIndex::selfKnnInto, 32-bit rows), then one per budget (0: 70% of the free memory):
// build and query times (medians of --repeat after a warm-up, the build included in "total"), partitions
// and whether they stay resident, the halo's share of the points, the rows sent on to a second partition,
// the bytes that must cross the host link (points and halo up, self queries up, rows of 32-bit indices and
// distances down) and the time they take at the link's pinned speed measured in this run (1 GiB up and
// down), and total / that floor. "same": every row against the peer, indices and distance bits; without
// the peer (--no-peer), --check rows against brute force.
#include <omp.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <functional>
#include <sstream>
#include <string>
#include <vector>

#include "bench_common.h"
#include "bench_inputs.h"
#include "pcl_multigpu/grid/grid.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/knn/partitioned_knn.h"
#include "pcl_multigpu/orientation/normal_orientation.h"
#include "pcl_multigpu/orientation/partitioned_orientation.h"
#include "pcl_multigpu/runtime/cuda_api.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace mg = pcl::multigpu;

namespace {

double
nowMs ()
{
  return std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now ().time_since_epoch ()).count ();
}

/** \brief Up and down GB/s of a 1 GiB copy between pinned host memory and device 0 (median of three). */
void
linkSpeed (double& up, double& down)
{
  up = down = 0.0;
  if (mg::cuda::deviceCount () == 0) return;
  mg::cuda::setDevice (0);
  const std::size_t n = std::size_t (1) << 30;
  void* stream = mg::cuda::createStream ();
  void* dev = mg::cuda::deviceMalloc (0, n);
  void* pinned = mg::cuda::hostMalloc (n);
  std::memset (pinned, 1, n);
  auto time = [&] (void* dst, const void* src) {
    std::vector<double> t;
    for (int r = 0; r < 4; ++r) {
      const double a = nowMs ();
      mg::cuda::memcpyAsync (dst, src, n, stream);
      mg::cuda::streamSynchronize (stream);
      if (r) t.push_back (nowMs () - a);
    }
    return static_cast<double> (n) / 1e6 / bench::median (t);
  };
  up = time (dev, pinned);
  down = time (pinned, dev);
  mg::cuda::hostFree (pinned);
  mg::cuda::deviceFree (0, dev);
  mg::cuda::destroyStream (stream);
}

/** \brief Brute-force row of point q: the k smallest (squared distance, index) pairs, in parallel. */
std::vector<std::pair<float, std::int64_t>>
bruteRow (const std::vector<float>& pts, std::size_t q, int k)
{
  const std::size_t n = pts.size () / 3;
  std::vector<std::vector<std::pair<float, std::int64_t>>> best (static_cast<std::size_t> (omp_get_max_threads ()));
#pragma omp parallel
  {
    auto& b = best[static_cast<std::size_t> (omp_get_thread_num ())];
#pragma omp for schedule(static)
    for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
      const float* p = &pts[3 * static_cast<std::size_t> (i)];
      const float d = mg::squaredDistance (pts[3 * q], pts[3 * q + 1], pts[3 * q + 2], p[0], p[1], p[2]);
      const std::pair<float, std::int64_t> e{d, i};
      if (static_cast<int> (b.size ()) < k || e < b.back ()) {
        b.insert (std::upper_bound (b.begin (), b.end (), e), e);
        if (static_cast<int> (b.size ()) > k) b.pop_back ();
      }
    }
  }
  std::vector<std::pair<float, std::int64_t>> all;
  for (auto& b : best) all.insert (all.end (), b.begin (), b.end ());
  std::sort (all.begin (), all.end ());
  if (static_cast<int> (all.size ()) > k) all.resize (static_cast<std::size_t> (k));
  return all;
}

std::vector<std::size_t>
parseList (const std::string& s)
{
  std::vector<std::size_t> v;
  std::stringstream ss (s);
  std::string item;
  while (std::getline (ss, item, ',')) v.push_back (std::stoull (item));
  return v;
}

/** \brief --oriented: oriented normals, the peer and then each budget; non-zero when an output differs. */
int
orientedRuns (const mg::DevicePool::Ptr& pool, const std::vector<float>& pts, int k, int ko, const std::vector<std::size_t>& budgets, int parts,
              int repeat, bool peer)
{
  const std::size_t n = pts.size () / 3;
  const float vp[3] = {0.f, 0.f, 0.f};
  mg::OrientationOptions o;
  o.k = ko;
  std::printf ("%-26s %9s %9s %9s %9s %9s %6s %9s %7s %9s %6s\n", "run", "build_ms", "normals", "graph", "forest", "total_ms", "parts", "resident",
               "halo%", "flipped", "same");
  std::vector<float> want;
  if (peer) {
    std::vector<double> tb, tn, tg, tf, tt;
    mg::OrientationResult r;
    for (int i = 0; i <= repeat; ++i) {
      mg::KnnIndex index (pool);
      const double a = nowMs ();
      index.build (pts.data (), n, 3 * sizeof (float), std::max (k, ko + 1));
      const double b = nowMs ();
      r = mg::orientedNormals (index, pts.data (), k, INFINITY, vp, want, o);
      if (i) {
        tb.push_back (b - a);
        tn.push_back (r.normals_ms);
        tg.push_back (r.knn_ms);
        tf.push_back (r.mst_ms);
        tt.push_back (nowMs () - a);
      }
    }
    std::printf ("%-26s %9.1f %9.1f %9.1f %9.1f %9.1f %6s %9s %7s %9zu %6s\n", "KnnIndex (replicated)", bench::median (tb), bench::median (tn),
                 bench::median (tg), bench::median (tf), bench::median (tt), "-", "-", "-", r.flipped_count, "-");
    std::fflush (stdout);
  }
  int failures = 0;
  for (const std::size_t mb : budgets) {
    mg::PartitionOptions po;
    po.parts_per_rank = parts;
    po.device_memory = mb << 20;
    std::vector<double> tb, tn, tg, tf, tt;
    mg::OrientationResult r;
    mg::PartitionStats st;
    std::vector<float> got;
    for (int i = 0; i <= repeat; ++i) {
      mg::PartitionedKnnIndex index (pool);
      index.setOptions (po);
      const double a = nowMs ();
      index.build (pts.data (), n, 3 * sizeof (float), std::max (k, ko + 1));
      const double b = nowMs ();
      r = mg::partitionedOrientedNormals (index, pts.data (), 3 * sizeof (float), k, INFINITY, vp, got, o);
      if (i) {
        tb.push_back (b - a);
        tn.push_back (r.normals_ms);
        tg.push_back (r.knn_ms);
        tf.push_back (r.mst_ms);
        tt.push_back (nowMs () - a);
      }
      st = index.stats ();
    }
    std::string same = "-";
    if (peer) {
      std::size_t bad = 0;
#pragma omp parallel for reduction(+ : bad) schedule(static)
      for (std::int64_t i = 0; i < static_cast<std::int64_t> (got.size ()); ++i)
        bad += mg::floatBits (got[static_cast<std::size_t> (i)]) != mg::floatBits (want[static_cast<std::size_t> (i)]);
      same = bad || got.size () != want.size () ? "NO" : "yes";
      failures += same == "NO";
    }
    const std::string name = "partitioned, " + (mb ? std::to_string (mb) + " MB" : std::string ("free memory"));
    std::printf ("%-26s %9.1f %9.1f %9.1f %9.1f %9.1f %6d %9s %7.2f %9zu %6s\n", name.c_str (), bench::median (tb), bench::median (tn),
                 bench::median (tg), bench::median (tf), bench::median (tt), st.parts, st.resident ? "yes" : "no",
                 100.0 * static_cast<double> (st.halo_points) / std::max (1.0, static_cast<double> (st.owned_points)), r.flipped_count, same.c_str ());
    std::fflush (stdout);
  }
  return failures;
}

} // namespace

int
main (int argc, char** argv)
{
  const std::size_t n = std::stoull (bench::arg (argc, argv, "--n", "30000000"));
  const int k = std::stoi (bench::arg (argc, argv, "--k", "16"));
  const std::string spec = bench::arg (argc, argv, "--devices", mg::cuda::deviceCount () ? "cuda:0" : "cpu");
  const std::vector<std::size_t> budgets = parseList (bench::arg (argc, argv, "--budgets-mb", "0,8192"));
  const int parts = std::stoi (bench::arg (argc, argv, "--parts", "0"));
  const int repeat = std::max (1, std::stoi (bench::arg (argc, argv, "--repeat", "2")));
  const bool peer = !bench::flag (argc, argv, "--no-peer");
  const int check = std::stoi (bench::arg (argc, argv, "--check", "64"));
  const std::string shape = bench::arg (argc, argv, "--shape", "sphere");
  const mg::DevicePool::Ptr pool = mg::DevicePool::create (spec);
  double up = 0.0, down = 0.0;
  linkSpeed (up, down);
  std::printf ("pcl_multigpu bench/partitioned: devices %s, n %zu (%s), k %d, %d host threads; link (pinned, 1 GiB) %.1f GB/s up, %.1f down\n\n",
               pool->describe ().c_str (), n, shape.c_str (), k, omp_get_max_threads (), up, down);
  const double g0 = nowMs ();
  const std::vector<float> pts = shape == "cube" ? bench::uniformCube (n, -1.f, 1.f, 7) : bench::noisySphere (n, 0.002f, 7);
  std::printf ("input generated in %.0f ms\n", nowMs () - g0);
  const int ko = std::stoi (bench::arg (argc, argv, "--oriented", "0"));
  if (ko > 0) return orientedRuns (pool, pts, k, ko, budgets, parts, repeat, peer) ? 1 : 0;
  std::printf ("%-26s %9s %9s %9s %6s %9s %7s %9s %8s %9s %7s %6s\n", "run", "build_ms", "query_ms", "total_ms", "parts", "resident", "halo%",
               "sent_on", "link_GB", "floor_ms", "x_floor", "same");

  std::vector<std::int32_t> peer_idx;
  std::vector<float> peer_d2;
  const int W = static_cast<int> (std::min<std::size_t> (static_cast<std::size_t> (k), n));
  if (peer) {
    std::vector<double> tb, tq;
    peer_idx.resize (n * static_cast<std::size_t> (W));
    peer_d2.resize (n * static_cast<std::size_t> (W));
    std::vector<std::int32_t> counts (n);
    for (int r = 0; r <= repeat; ++r) {
      mg::KnnIndex index (pool);
      double a = nowMs ();
      index.build (pts.data (), n, 3 * sizeof (float), k);
      const double b = nowMs ();
      index.selfKnnInto (k, mg::KnnOutput{peer_idx.data (), peer_d2.data (), counts.data ()});
      if (r) {
        tb.push_back (b - a);
        tq.push_back (nowMs () - b);
      }
    }
    const double bytes = static_cast<double> (n) * 12.0 + static_cast<double> (n) * W * 8.0;
    const double floor_ms = up > 0 ? (static_cast<double> (n) * 12.0 / up + static_cast<double> (n) * W * 8.0 / down) / 1e6 : 0.0;
    const double total = bench::median (tb) + bench::median (tq);
    std::printf ("%-26s %9.1f %9.1f %9.1f %6s %9s %7s %9s %8.2f %9.1f %7.2f %6s\n", "KnnIndex (replicated)", bench::median (tb), bench::median (tq),
                 total, "-", "-", "-", "-", bytes / 1e9, floor_ms, floor_ms > 0 ? total / floor_ms : 0.0, "-");
    std::fflush (stdout);
  }

  int failures = 0;
  for (const std::size_t mb : budgets) {
    mg::PartitionOptions o;
    o.parts_per_rank = parts;
    o.device_memory = mb << 20;
    std::vector<double> tb, tq;
    mg::PartitionedKnnResult res;
    mg::PartitionStats st;
    for (int r = 0; r <= repeat; ++r) {
      mg::PartitionedKnnIndex index (pool);
      index.setOptions (o);
      double a = nowMs ();
      index.build (pts.data (), n, 3 * sizeof (float), k);
      const double b = nowMs ();
      index.selfKnn (k, res);
      if (r) {
        tb.push_back (b - a);
        tq.push_back (nowMs () - b);
      }
      st = index.stats ();
    }
    std::string same = "-";
    if (peer) {
      std::size_t bad = 0;
#pragma omp parallel for reduction(+ : bad) schedule(static)
      for (std::int64_t i = 0; i < static_cast<std::int64_t> (n) * W; ++i)
        bad += res.indices[static_cast<std::size_t> (i)] != peer_idx[static_cast<std::size_t> (i)] ||
               mg::floatBits (res.sqr_distances[static_cast<std::size_t> (i)]) != mg::floatBits (peer_d2[static_cast<std::size_t> (i)]);
      same = bad ? "NO" : "yes";
      failures += bad != 0;
    } else if (check > 0) {
      std::size_t bad = 0;
      for (int c = 0; c < check; ++c) {
        const std::size_t q = static_cast<std::size_t> (bench::hash64 (static_cast<std::uint64_t> (c) + 99) % n);
        const auto want = bruteRow (pts, q, W);
        for (int j = 0; j < W; ++j)
          bad += res.row (q)[j] != want[static_cast<std::size_t> (j)].second ||
                 mg::floatBits (res.distRow (q)[j]) != mg::floatBits (want[static_cast<std::size_t> (j)].first);
      }
      same = bad ? "NO" : std::to_string (check) + "ok";
      failures += bad != 0;
    }
    const double held = static_cast<double> (st.owned_points + st.halo_points);
    const double bytes = held * 12.0 + static_cast<double> (n) * 12.0 + static_cast<double> (n) * W * 8.0;
    const double floor_ms = up > 0 ? ((held + static_cast<double> (n)) * 12.0 / up + static_cast<double> (n) * W * 8.0 / down) / 1e6 : 0.0;
    const double total = bench::median (tb) + bench::median (tq);
    const std::string name = "partitioned, " + (mb ? std::to_string (mb) + " MB" : std::string ("free memory"));
    std::printf ("%-26s %9.1f %9.1f %9.1f %6d %9s %7.2f %9llu %8.2f %9.1f %7.2f %6s\n", name.c_str (), bench::median (tb), bench::median (tq), total,
                 st.parts, st.resident ? "yes" : "no", 100.0 * static_cast<double> (st.halo_points) / std::max (1.0, static_cast<double> (st.owned_points)),
                 static_cast<unsigned long long> (st.queries_forwarded), bytes / 1e9, floor_ms, floor_ms > 0 ? total / floor_ms : 0.0, same.c_str ());
    std::printf ("  query: search %.1f ms (streamed builds included), exchange %.1f ms; largest partition %llu points\n", st.search_ms, st.exchange_ms,
                 static_cast<unsigned long long> (st.largest_part));
    std::fflush (stdout);
  }
  return failures ? 1 : 0;
}
