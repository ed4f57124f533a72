// Geodesic path benchmark: per-path time and paths per second on seeded noisy spheres, batches of pairs,
// the Dijkstra-only path as the baseline (its time and its length error), the refined path's length error
// against the great circle.
//
// Then the shortest-path search alone on the same graph: a full single-source distance field and A*
// paths, the host Dijkstra / A* against GeodesicSearch on the pool (near-far rounds on CUDA), same values
// checked, for several near-far bucket widths (in mean edge lengths).
//
//   geodesic [--n 1000000] [--batches 1,100,10000] [--devices SPEC] [--deltas 4,8,16] [--no-search]
//            [--search-batch M] [--landmarks L] [--batch-landmarks L] [--bucket-work W1,W2,... [--bucket-pairs P]] [--many M]
// (--landmarks: the graph paths of the search batch again with L landmarks, A* on the host threads;
// --batch-landmarks: GeodesicPath::setLandmarks for the batches, default -1: 32 from 1000 pairs on)
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <sstream>
#include <string>
#include <vector>

#include <algorithm>
#include <cstdlib>
#include <cstring>
#include <limits>

#include "bench_common.h"
#include "pcl/multigpu/geodesic_path.h"

using namespace pcl::multigpu;

namespace {

double
nowMs ()
{
  return std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now ().time_since_epoch ()).count ();
}

/** \brief The work of the CUDA batch engine's near-far search (sssp_cuda.cu, blockSearchKernel), emulated
 *  serially on the host for one pair: the same keys (distance + max(Euclidean, landmark bound)), bucket
 *  rule, far pile and stop rule; a round relaxes its queue in order (on the device the queue's points
 *  are relaxed at once: the counts are of the same order, not equal). */
struct BucketWork
{
  double rounds = 0, buckets = 0, scanned = 0, improved = 0;
  BucketWork&
  operator+= (const BucketWork& o)
  {
    rounds += o.rounds;
    buckets += o.buckets;
    scanned += o.scanned;
    improved += o.improved;
    return *this;
  }
};

BucketWork
emulateNearFar (const GeodesicGraph& g, const float* xyz, std::int32_t from, std::int32_t to, double delta, const GeodesicLandmarks* lm,
                const std::vector<std::int32_t>* targets = nullptr)
{
  const std::size_t n = g.n;
  const double inf = std::numeric_limits<double>::infinity ();
  std::vector<double> dist (n, inf);
  std::vector<int> stamp (n, -1);
  std::vector<char> far (n, 0);
  auto h = [&] (std::int32_t v) {
    if (targets) return 0.0; // distances to a target set: no A* term (distancesBetween)
    const double dx = double (xyz[3 * v]) - xyz[3 * to], dy = double (xyz[3 * v + 1]) - xyz[3 * to + 1], dz = double (xyz[3 * v + 2]) - xyz[3 * to + 2];
    const double e = std::sqrt (dx * dx + dy * dy + dz * dz);
    return lm ? std::max (e, lm->bound (static_cast<std::size_t> (v), static_cast<std::size_t> (to))) : e;
  };
  BucketWork w;
  std::vector<std::int32_t> q{from}, next, pile, kept;
  dist[static_cast<std::size_t> (from)] = 0;
  double T = h (from) + delta;
  int round = 0;
  for (;;) {
    if (!q.empty ()) { // a relax round
      next.clear ();
      for (std::int32_t u : q)
        for (std::int64_t e = g.offsets[static_cast<std::size_t> (u)]; e < g.offsets[static_cast<std::size_t> (u) + 1]; ++e) {
          ++w.scanned;
          const std::int32_t v = g.nbr[static_cast<std::size_t> (e)];
          const double nd = dist[static_cast<std::size_t> (u)] + static_cast<double> (g.length[static_cast<std::size_t> (e)]);
          if (!(nd < dist[static_cast<std::size_t> (v)])) continue;
          dist[static_cast<std::size_t> (v)] = nd;
          ++w.improved;
          if (nd + h (v) < T) {
            if (stamp[static_cast<std::size_t> (v)] != round) next.push_back (v);
            stamp[static_cast<std::size_t> (v)] = round;
          } else if (!far[static_cast<std::size_t> (v)]) {
            far[static_cast<std::size_t> (v)] = 1;
            pile.push_back (v);
          }
        }
      ++w.rounds;
      ++round;
      q.swap (next);
      if (!q.empty ()) continue;
      ++w.buckets;
      if (targets) {
        bool all = true;
        for (std::int32_t t : *targets) {
          const double d = dist[static_cast<std::size_t> (t)];
          all = all && d < inf && d + 1e-6 * T < T;
        }
        if (all) break;
      } else {
        const double dt = dist[static_cast<std::size_t> (to)];
        if (dt < inf && dt + 1e-6 * T < T) break;
      }
      T += delta;
    }
    // A filter round.
    kept.clear ();
    double least = inf;
    for (std::int32_t v : pile) {
      const double key = dist[static_cast<std::size_t> (v)] + h (v);
      if (key < T) {
        far[static_cast<std::size_t> (v)] = 0;
        if (stamp[static_cast<std::size_t> (v)] != round) q.push_back (v);
        stamp[static_cast<std::size_t> (v)] = round;
      } else {
        kept.push_back (v);
        least = std::min (least, key);
      }
    }
    pile.swap (kept);
    ++round;
    if (q.empty ()) {
      if (pile.empty ()) break;
      T = least + delta;
    }
  }
  return w;
}

} // namespace

int
main (int argc, char** argv)
{
  const std::size_t n = std::stoull (bench::arg (argc, argv, "--n", "1000000"));
  const std::string spec = bench::arg (argc, argv, "--devices", defaultDevicePool ()->describe ().rfind ("cuda", 0) == 0 ? "cuda:0" : "cpu");
  std::vector<std::size_t> batches;
  std::stringstream ss (bench::arg (argc, argv, "--batches", "1,100,10000"));
  for (std::string item; std::getline (ss, item, ',');) batches.push_back (std::stoull (item));
  // A unit sphere, area-uniform from hashed uniforms, radial noise 0.1% of the diameter.
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  cloud->resize (n);
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
    const std::uint64_t s = static_cast<std::uint64_t> (i);
    const float z = bench::hashUniform (3, 3 * s, -1.f, 1.f), phi = bench::hashUniform (3, 3 * s + 1, 0.f, 6.2831853f);
    const float r = 1.f + 0.002f * bench::hashUniform (3, 3 * s + 2, -1.f, 1.f), rho = std::sqrt (std::max (0.f, 1.f - z * z));
    (*cloud)[static_cast<std::size_t> (i)] = pcl::PointXYZ (r * rho * std::cos (phi), r * rho * std::sin (phi), r * z);
  }
  DevicePool::Ptr pool = DevicePool::create (spec);
  GeodesicPath<pcl::PointXYZ> gp;
  gp.setDevicePool (pool);
  gp.setInputCloud (cloud);
  double t0 = nowMs ();
  GeodesicPathResult warm;
  gp.compute (0, 1, warm); // builds the graph, the grid and the normals
  const double setup = nowMs () - t0;
  std::printf ("geodesic %s: %zu-point noisy sphere; graph + grid + normals and a first path %.0f ms\n", pool->describe ().c_str (), n, setup);
  if (!bench::flag (argc, argv, "--no-search")) {
    const GeodesicPathSolver& solver = *gp.solver ();
    const GeodesicGraph& graph = solver.graph ();
    std::vector<float> xyz (3 * n);
    for (std::size_t i = 0; i < n; ++i)
      for (int a = 0; a < 3; ++a) xyz[3 * i + a] = (*cloud)[i].data[a];
    const std::shared_ptr<const GeodesicGraph> gptr (std::shared_ptr<const GeodesicGraph> (), &graph); // not owned
    const std::int32_t src = 0;
    GeodesicField host;
    std::vector<double> host_ms;
    for (int r = 0; r < 3; ++r) {
      t0 = nowMs ();
      geodesicDistances (graph, &src, 1, host);
      host_ms.push_back (nowMs () - t0);
    }
    const int pairs_n = 20;
    std::vector<double> host_path_ms;
    std::vector<double> host_len (pairs_n);
    for (int i = 0; i < pairs_n; ++i) {
      t0 = nowMs ();
      shortestPathAStar (graph, xyz.data (), static_cast<std::int32_t> (bench::hash64 (7 * i) % n), static_cast<std::int32_t> (bench::hash64 (7 * i + 1) % n),
                         host_len[static_cast<std::size_t> (i)]);
      host_path_ms.push_back (nowMs () - t0);
    }
    std::printf ("search host: full field (Dijkstra) %.1f ms (median of 3), A* path %.1f ms (median of %d pairs)\n", bench::median (host_ms),
                 bench::median (host_path_ms), pairs_n);
    // --bucket-work W1,W2,...: the batch engine's work per bucket width (mean edge lengths), emulated on
    // the host for the first pairs of the search batch, against the host A*'s settled points.
    const std::string bw = bench::arg (argc, argv, "--bucket-work", "");
    if (!bw.empty ()) {
      const double mean = meanEdgeLength (graph);
      const int sample = std::stoi (bench::arg (argc, argv, "--bucket-pairs", "50"));
      const std::size_t L = std::stoull (bench::arg (argc, argv, "--landmarks", "32"));
      GeodesicLandmarks lm;
      if (L > 0) lm = makeLandmarks (graph, xyz.data (), L);
      const GeodesicLandmarks* kinds[2] = {nullptr, &lm};
      for (const GeodesicLandmarks* with : kinds) {
        double settled = 0;
        for (int i = 0; i < sample; ++i) {
          double l = 0;
          std::int64_t one = 0;
          shortestPathAStar (graph, xyz.data (), static_cast<std::int32_t> (bench::hash64 (2 * i) % n), static_cast<std::int32_t> (bench::hash64 (2 * i + 1) % n), l,
                             with, &one);
          settled += static_cast<double> (one);
        }
        std::printf ("bucket work (%s, %d pairs; host A* settles %.0f points a path):\n", with ? (std::to_string (L) + " landmarks").c_str () : "Euclidean",
                     sample, settled / sample);
        std::stringstream ws (bw);
        for (std::string item; std::getline (ws, item, ',');) {
          BucketWork sum;
          for (int i = 0; i < sample; ++i)
            sum += emulateNearFar (graph, xyz.data (), static_cast<std::int32_t> (bench::hash64 (2 * i) % n),
                                   static_cast<std::int32_t> (bench::hash64 (2 * i + 1) % n), std::stod (item) * mean, with);
          std::printf ("  width %5s edges: %7.0f rounds, %6.0f buckets, %9.0f edges scanned, %8.0f improvements a path (%.2fx the settled points)\n",
                       item.c_str (), sum.rounds / sample, sum.buckets / sample, sum.scanned / sample, sum.improved / sample,
                       settled > 0 ? sum.improved / settled : 0.0);
        }
        if (L == 0) break;
      }
      // The many-to-many searches (distancesBetween: no A* term, stopped once 100 targets are final).
      std::vector<std::int32_t> targets;
      for (int j = 0; j < 100; ++j) targets.push_back (static_cast<std::int32_t> (bench::hash64 (9000 + j) % n));
      std::printf ("bucket work (distances to 100 targets, %d sources; a full Dijkstra settles %zu points):\n", sample, n);
      std::stringstream fs (bw);
      for (std::string item; std::getline (fs, item, ',');) {
        BucketWork sum;
        for (int i = 0; i < sample; ++i)
          sum += emulateNearFar (graph, xyz.data (), static_cast<std::int32_t> (bench::hash64 (2 * i) % n), 0, std::stod (item) * mean, nullptr,
                                 &targets);
        std::printf ("  width %5s edges: %7.0f rounds, %6.0f buckets, %9.0f edges scanned, %8.0f improvements a source (%.2fx the points)\n",
                     item.c_str (), sum.rounds / sample, sum.buckets / sample, sum.scanned / sample, sum.improved / sample, sum.improved / sample / n);
      }
    }
    std::stringstream ds (bench::arg (argc, argv, "--deltas", "4,8,16"));
    for (std::string item; std::getline (ds, item, ',');) {
      GeodesicSearch search (pool, gptr, xyz.data ());
      SsspOptions width;
      width.bucket_edges = std::stod (item);
      search.setOptions (width);
      GeodesicField dev;
      std::vector<double> ms;
      for (int r = 0; r < 4; ++r) { // the first includes the graph's upload
        t0 = nowMs ();
        search.distances (&src, 1, dev);
        ms.push_back (nowMs () - t0);
      }
      std::int64_t rounds = 0, buckets = 0;
      search.lastCounts (rounds, buckets);
      std::size_t differ = 0;
      for (std::size_t i = 0; i < n; ++i) differ += !(dev.distance[i] == host.distance[i] || (std::isinf (dev.distance[i]) && std::isinf (host.distance[i])));
      ms.erase (ms.begin ());
      std::vector<double> path_ms;
      std::size_t len_differ = 0;
      std::int64_t path_rounds = 0;
      for (int i = 0; i < pairs_n; ++i) {
        double len = 0;
        t0 = nowMs ();
        search.path (static_cast<std::int32_t> (bench::hash64 (7 * i) % n), static_cast<std::int32_t> (bench::hash64 (7 * i + 1) % n), len);
        path_ms.push_back (nowMs () - t0);
        len_differ += len != host_len[static_cast<std::size_t> (i)];
        std::int64_t r = 0, b = 0;
        search.lastCounts (r, b);
        path_rounds += r;
      }
      std::printf ("search %s delta %s edges: full field %.2f ms (%.1fx host; %lld rounds, %lld buckets; %zu distances differ), A* path %.2f ms "
                   "(%.1fx host; %.0f rounds a path; %zu lengths differ)\n",
                   pool->describe ().c_str (), item.c_str (), bench::median (ms), bench::median (host_ms) / bench::median (ms),
                   static_cast<long long> (rounds), static_cast<long long> (buckets), differ, bench::median (path_ms),
                   bench::median (host_path_ms) / bench::median (path_ms), double (path_rounds) / pairs_n, len_differ);
      if (!pool->allCuda ()) break; // the host search has no bucket width
    }
    // Many-to-many distances (--many M: M random points to each other, GeodesicSearch::distancesBetween,
    // as the segmentation's grouping of salient points asks), against the host's stopped Dijkstra for
    // 8 of the rows.
    if (const std::size_t M = std::stoull (bench::arg (argc, argv, "--many", "0")); M > 1) {
      std::vector<std::int32_t> pts (M);
      for (std::size_t i = 0; i < M; ++i) pts[i] = static_cast<std::int32_t> (bench::hash64 (5000 + i) % n);
      GeodesicSearch many (pool, gptr);
      std::vector<double> dm;
      many.distancesBetween (pts.data (), std::min<std::size_t> (M, 16), pts.data (), M, dm); // warm-up
      t0 = nowMs ();
      many.distancesBetween (pts.data (), M, pts.data (), M, dm);
      const double ms = nowMs () - t0;
      std::size_t differ = 0;
      t0 = nowMs ();
      const std::size_t rows = std::min<std::size_t> (M, 8);
      for (std::size_t r = 0; r < rows; ++r) {
        const std::vector<double> ref = geodesicDistancesTo (graph, pts[r], pts);
        for (std::size_t j = 0; j < M; ++j) differ += !(ref[j] == dm[r * M + j] || (std::isinf (ref[j]) && std::isinf (dm[r * M + j])));
      }
      const double host_row = (nowMs () - t0) / static_cast<double> (rows);
      std::printf ("search %s: %zu x %zu distances (distancesBetween) in %.1f ms, %.3f ms a source; host stopped Dijkstra %.1f ms a row (one "
                   "thread); %zu of %zu checked differ\n",
                   pool->describe ().c_str (), M, M, ms, ms / static_cast<double> (M), host_row, differ, rows * M);
    }
    // The graph paths alone of a large batch (the batched searches on the devices, no refinement).
    {
      const std::size_t m = std::stoull (bench::arg (argc, argv, "--search-batch", "10000"));
      std::vector<std::pair<std::int32_t, std::int32_t>> pairs (m);
      for (std::size_t i = 0; i < m; ++i)
        pairs[i] = {static_cast<std::int32_t> (bench::hash64 (2 * i) % n), static_cast<std::int32_t> (bench::hash64 (2 * i + 1) % n)};
      GeodesicSearch search (pool, gptr, xyz.data ());
      std::vector<std::vector<std::int32_t>> ids;
      std::vector<double> len;
      search.paths ({pairs.begin (), pairs.begin () + std::min<std::size_t> (m, 64)}, ids, len); // warm-up: the graph's copy
      t0 = nowMs ();
      search.paths (pairs, ids, len);
      const double ms = nowMs () - t0;
      std::int64_t rounds = 0, buckets = 0;
      search.lastCounts (rounds, buckets); // the last device call's (one call a device for the whole batch)
      std::printf ("search %s: %zu graph paths (A*, no refinement) in %.1f ms, %.3f ms a path (last device call: %lld rounds, %lld buckets)\n",
                   pool->describe ().c_str (), m, ms, ms / m, static_cast<long long> (rounds), static_cast<long long> (buckets));
      // The same with landmarks (ALT): their fields once, then A* with them (the device batches on CUDA,
      // the host threads otherwise).
      const std::size_t L = std::stoull (bench::arg (argc, argv, "--landmarks", "32"));
      if (L > 0) {
        GeodesicSearch alt (pool, gptr, xyz.data ());
        t0 = nowMs ();
        alt.useLandmarks (L);
        const double setup_ms = nowMs () - t0;
        std::vector<std::vector<std::int32_t>> ids2;
        std::vector<double> len2;
        alt.paths ({pairs.begin (), pairs.begin () + std::min<std::size_t> (m, 64)}, ids2, len2); // warm-up, as above
        t0 = nowMs ();
        alt.paths (pairs, ids2, len2);
        const double ms2 = nowMs () - t0;
        std::int64_t alt_rounds = 0, alt_buckets = 0;
        alt.lastCounts (alt_rounds, alt_buckets);
        std::size_t differ = 0;
        for (std::size_t i = 0; i < m; ++i) differ += len2[i] != len[i] || ids2[i] != ids[i];

        // Euclidean A* on the host for a sample, for the settled counts side by side.
        std::int64_t plain_settled = 0;
        const std::size_t sample = std::min<std::size_t> (m, 200);
        for (std::size_t i = 0; i < sample; ++i) {
          double l = 0;
          std::int64_t one = 0;
          shortestPathAStar (graph, xyz.data (), pairs[i].first, pairs[i].second, l, nullptr, &one);
          plain_settled += one;
        }
        std::int64_t alt_sample = 0;
        for (std::size_t i = 0; i < sample; ++i) {
          double l = 0;
          std::int64_t one = 0;
          shortestPathAStar (graph, xyz.data (), pairs[i].first, pairs[i].second, l, alt.landmarks (), &one);
          alt_sample += one;
        }
        std::printf ("search %s with %zu landmarks: fields %.1f ms, %zu graph paths in %.1f ms, %.3f ms a path (%.1fx the line above); "
                     "%zu paths differ (last device call: %lld rounds, %lld buckets); host A* of %zu of them: points settled a path %.0f (%.1f%% of the cloud; "
                     "Euclidean A* %.0f, %.1fx more)\n",
                     pool->describe ().c_str (), L, setup_ms, m, ms2, ms2 / m, ms / ms2, differ, static_cast<long long> (alt_rounds),
                     static_cast<long long> (alt_buckets), sample, double (alt_sample) / sample,
                     100.0 * alt_sample / sample / n, double (plain_settled) / sample, alt_sample ? double (plain_settled) / alt_sample : 0.0);
      }
    }
  }
  gp.setLandmarks (std::stoi (bench::arg (argc, argv, "--batch-landmarks", "-1")));
  for (std::size_t b : batches) {
    std::vector<std::pair<int, int>> pairs (b);
    for (std::size_t i = 0; i < b; ++i)
      pairs[i] = {static_cast<int> (bench::hash64 (2 * i) % n), static_cast<int> (bench::hash64 (2 * i + 1) % n)};
    std::vector<GeodesicPathResult> out;
    t0 = nowMs ();
    gp.compute (pairs, out);
    const double ms = nowMs () - t0;
    double err = 0, derr = 0, kg = 0, dkg = 0, iters = 0, points = 0;
    std::size_t m = 0;
    std::uint64_t digest = 1469598103934665603ull; // FNV-1a over every result's points and length bits
    auto mix = [&digest] (double v) {
      std::uint64_t bits = 0;
      std::memcpy (&bits, &v, sizeof bits);
      for (int byte = 0; byte < 8; ++byte) digest = (digest ^ ((bits >> (8 * byte)) & 0xff)) * 1099511628211ull;
    };
    for (const auto& r : out) {
      iters += r.iterations;
      points += static_cast<double> (r.points.size () / 3);
      for (double v : r.points) mix (v);
      mix (r.length);
    }
    for (std::size_t i = 0; i < b; ++i) {
      const auto& p = (*cloud)[static_cast<std::size_t> (pairs[i].first)];
      const auto& q = (*cloud)[static_cast<std::size_t> (pairs[i].second)];
      const double c = (double (p.x) * q.x + double (p.y) * q.y + double (p.z) * q.z) /
                       std::sqrt ((double (p.x) * p.x + double (p.y) * p.y + double (p.z) * p.z) * (double (q.x) * q.x + double (q.y) * q.y + double (q.z) * q.z));
      const double arc = std::acos (std::max (-1.0, std::min (1.0, c)));
      if (arc < 0.2 || arc > 3.0 || !out[i].reachable) continue; // short arcs: spacing-dominated; near-antipodal: not unique
      err += std::abs (out[i].length / arc - 1);
      derr += std::abs (out[i].dijkstra_length / arc - 1);
      kg += out[i].mean_curvature;
      dkg += out[i].dijkstra_mean_curvature;
      ++m;
    }
    std::printf ("  batch %6zu: %.1f ms, %.2f ms per path, %.0f paths/s; mean |length error| %.3f%% (Dijkstra %.3f%%), mean curvature %.3g "
                 "(Dijkstra %.3g, %.0fx); %.1f iterations and %.0f points a path; digest %016llx\n",
                 b, ms, ms / b, 1000.0 * b / ms, m ? 100 * err / m : 0.0, m ? 100 * derr / m : 0.0, m ? kg / m : 0.0, m ? dkg / m : 0.0,
                 kg > 0 ? dkg / kg : 0.0, b ? iters / b : 0.0, b ? points / b : 0.0, static_cast<unsigned long long> (digest));
  }
  return 0;
}
