// bench/scaling: the paper's multi-GPU tables (issue 8) over a list of device pools, one row a pool, each
// against the first pool's row: time, speed-up, parallel efficiency, and whether the results are the same
// bits (a digest of every index and distance, every smoothed coordinate, the final transform and its pair
// count, every oriented normal).
//
//   scaling [--devices SPEC]... [--tables knn,smooth,icp,normals] [--repeat 3] [--scale 1] [--iterations 500]
//
// Default pools: one row for every GPU count of 1, 2, 3, 4, 8 up to the GPUs present ("cuda:0",
// "cuda:0,1", ...); with one GPU, cuda:0, cuda:0x2 and cuda:0x4 (logical devices on the one card: the
// same code paths, the partition and the exchange, but one card's bandwidth and no interconnect); without
// CUDA, cpu, cpu:2 and cpu:3. --scale multiplies every size (the paper's: Table 1 30M reference / 25M
// queries, k 40; Table 2 100.8M points, alpha 0.25; Table 3 14.35M / 8.80M points, bidirectional, eight
// iterations; Table 4 30M points, normals k 40, orientation k 12); --iterations is Table 2's.
//
// Efficiency = speed-up x (cards of the first pool) / (cards of this pool), cards counting distinct
// physical devices (the CPU counts one however many logical devices it is split into), so logical devices
// of one card show what the split costs, not a gain. Times: the median of --repeat runs after a warm-up
// (Tables 1, 3, 4); Table 2 runs once after a two-iteration warm-up (its passes are 1,000 timed kernels).
// The inputs are those of bench/knn, bench/smoothing, bench/icp and bench/normals, generated from the
// same seeded hashes.
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdarg>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

#include "bench_common.h"
#include "pcl_multigpu/config.h"
#include "bench_inputs.h"
#include "pcl/multigpu/icp.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/orientation/normal_orientation.h"
#include "pcl_multigpu/runtime/cuda_api.h"
#include "pcl_multigpu/smoothing/taubin_smoother.h"

namespace mg = pcl::multigpu;
using Cloud = pcl::PointCloud<pcl::PointXYZ>;

namespace {

/** \brief A digest of a byte array, in parallel: 1 MiB blocks hashed word by word, then the block hashes
 *  combined in order (the same value for the same bytes whatever the thread count). */
std::uint64_t
digest (const void* data, std::size_t bytes, std::uint64_t seed = 0)
{
  const std::size_t block = 1u << 20, blocks = (bytes + block - 1) / block;
  std::vector<std::uint64_t> h (blocks);
  const unsigned char* p = static_cast<const unsigned char*> (data);
#pragma omp parallel for schedule(static)
  for (std::int64_t b = 0; b < static_cast<std::int64_t> (blocks); ++b) {
    const std::size_t lo = static_cast<std::size_t> (b) * block, hi = std::min (bytes, lo + block);
    std::uint64_t x = bench::hash64 (static_cast<std::uint64_t> (b));
    std::size_t i = lo;
    for (; i + 8 <= hi; i += 8) {
      std::uint64_t w;
      std::memcpy (&w, p + i, 8);
      x = bench::hash64 (x ^ w);
    }
    for (; i < hi; ++i) x = bench::hash64 (x ^ p[i]);
    h[static_cast<std::size_t> (b)] = x;
  }
  std::uint64_t x = bench::hash64 (seed ^ bytes);
  for (std::uint64_t v : h) x = bench::hash64 (x ^ v);
  return x;
}

/** \brief Distinct physical devices of a pool. */
std::size_t
cards (const mg::DevicePool& pool)
{
  std::vector<mg::Device> seen;
  for (std::size_t i = 0; i < pool.size (); ++i)
    if (std::find (seen.begin (), seen.end (), pool.device (i)) == seen.end ()) seen.push_back (pool.device (i));
  return seen.size ();
}

/** \brief What a table prints for a pool, next to the first pool's. */
struct Row
{
  std::string spec;
  std::size_t logical = 0, cards = 0;
  double time = 0;       ///< the figure the speed-up is taken on (ms)
  std::uint64_t hash = 0; ///< the results' digest
  std::string detail;     ///< the table's own columns
};

int
printRows (const char* what, const std::vector<Row>& rows)
{
  std::printf ("%-22s %7s %5s %12s %9s %10s %9s  %s\n", "pool", "logical", "cards", what, "speed-up", "efficiency", "same bits",
               "detail");
  int differ = 0;
  for (const Row& r : rows) {
    const Row& a = rows.front ();
    const double s = r.time > 0 ? a.time / r.time : 0.0;
    const double e = s * static_cast<double> (a.cards) / static_cast<double> (std::max<std::size_t> (1, r.cards));
    const bool same = r.hash == a.hash;
    differ += same ? 0 : 1;
    std::printf ("%-22s %7zu %5zu %12.1f %8.2fx %9.1f%% %9s  %s\n", r.spec.c_str (), r.logical, r.cards, r.time, s, 100.0 * e,
                 same ? "yes" : "NO", r.detail.c_str ());
  }
  std::fflush (stdout);
  return differ;
}

std::string
format (const char* fmt, ...) __attribute__ ((format (printf, 1, 2)));

std::string
format (const char* fmt, ...)
{
  char buf[512];
  va_list ap;
  va_start (ap, fmt);
  std::vsnprintf (buf, sizeof buf, fmt, ap);
  va_end (ap);
  return buf;
}

// ---- Table 1: kNN (bench/knn's workloads) ----

int
tableKnn (const std::vector<std::string>& specs, std::size_t n, std::size_t nq, int k, int repeat)
{
  struct W
  {
    const char* name;
    float lo, hi;
  };
  const W workloads[] = {{"Query1", -1.f, 1.f}, {"Query2", -1.05f, 1.05f}, {"Query3", -0.95f, 0.95f}};
  const std::uint64_t seed = 12345;
  const std::vector<float> ref = bench::uniformCube (n, -1.f, 1.f, seed);
  int differ = 0;
  for (const W& w : workloads) {
    const std::vector<float> queries = bench::uniformCube (nq, w.lo, w.hi, seed + 1);
    std::printf ("\nTable 1, kNN %s: %zu reference points in [-1, 1]^3, %zu queries in [%g, %g]^3, k %d; build + search ms "
                 "(points uploaded, results left on the devices), median of %d\n",
                 w.name, n, nq, w.lo, w.hi, k, repeat);
    std::vector<Row> rows;
    for (const std::string& spec : specs) {
      mg::DevicePool::Ptr pool = mg::DevicePool::create (spec);
      std::vector<double> up, bu, se;
      Row row;
      for (int r = 0; r <= repeat; ++r) { // r == 0: warm-up
        mg::KnnIndex index (pool);
        index.build (ref.data (), n, 3 * sizeof (float), k);
        const mg::KnnTimings tb = index.lastTimings ();
        mg::DeviceKnnResult dev;
        index.knnOnDevices (queries.data (), nq, 3 * sizeof (float), k, dev);
        const mg::KnnTimings ts = index.lastTimings ();
        if (r > 0) {
          up.push_back (tb.upload_ms + ts.upload_ms);
          bu.push_back (tb.build_ms);
          se.push_back (ts.search_ms);
        }
        if (r == repeat) {
          const mg::KnnResult h = dev.toHost ();
          row.hash = digest (h.indices.data (), h.indices.size () * sizeof (std::int32_t),
                             digest (h.sqr_distances.data (), h.sqr_distances.size () * sizeof (float)));
        }
      }
      row.spec = spec;
      row.logical = pool->size ();
      row.cards = cards (*pool);
      const double b = bench::median (bu), s = bench::median (se);
      row.time = b + s;
      row.detail = format ("build %.1f ms, search %.1f ms, upload %.1f ms", b, s, bench::median (up));
      rows.push_back (row);
    }
    differ += printRows ("build+search", rows);
  }
  return differ;
}

// ---- Table 2: smoothing (bench/smoothing's noisy sphere) ----

int
tableSmooth (const std::vector<std::string>& specs, std::size_t n, int iterations, float alpha)
{
  const int k = 40;
  const std::vector<float> input = bench::noisySphere (n, std::sqrt (4.f * 3.14159265f / static_cast<float> (n)), 42);
  std::printf ("\nTable 2, elliptic Gabriel Taubin smoothing: %zu points on a noisy unit sphere, k %d, alpha %.2f, %d iterations "
               "(%d passes); the passes' device time (the slowest device's), the exchange's inside it\n",
               n, k, alpha, iterations, 2 * iterations);
  std::vector<Row> rows;
  std::vector<float> out (input.size ());
  for (const std::string& spec : specs) {
    mg::DevicePool::Ptr pool = mg::DevicePool::create (spec);
    mg::TaubinSmoother s (pool);
    s.build (input.data (), n, 12, k, alpha);
    const mg::SmoothTimings bt = s.timings ();
    s.smooth (2, 0.63f, -0.64f);
    s.reset ();
    s.smooth (iterations, 0.63f, -0.64f);
    const mg::SmoothTimings st = s.timings ();
    s.result (out.data (), 12);
    Row row;
    row.spec = spec;
    row.logical = pool->size ();
    row.cards = cards (*pool);
    row.time = st.smooth_ms;
    row.hash = digest (out.data (), out.size () * sizeof (float));
    const double passes = std::max<double> (1, static_cast<double> (st.passes));
    row.detail = format ("kNN+EGN %.0f ms (grid %.0f), %.3f ms a pass, exchange %.1f ms (%.1f%%), %zu halo points a pass%s, wall %.0f ms",
                         bt.gabriel_ms, bt.index_ms, st.smooth_ms / passes, st.exchange_ms,
                         st.smooth_ms > 0 ? 100.0 * st.exchange_ms / st.smooth_ms : 0.0, st.halo_points, st.staged ? " (staged)" : "",
                         st.wall_ms);
    rows.push_back (row);
  }
  return printRows ("passes ms", rows);
}

// ---- Table 3: ICP (bench/icp's pair of relief views) ----

int
tableIcp (const std::vector<std::string>& specs, std::size_t ns, std::size_t nt, int repeat)
{
  Cloud::Ptr src, tgt;
  bench::reliefPair (ns, nt, src, tgt);
  const int iterations = 8;
  std::printf ("\nTable 3, ICP: source %zu / target %zu points (two overlapping relief views), bidirectional, %d iterations; "
               "align ms (the grids built in the first align, not counted), median of %d\n",
               ns, nt, iterations, repeat);
  std::vector<Row> rows;
  for (const std::string& spec : specs) {
    mg::DevicePool::Ptr pool = mg::DevicePool::create (spec);
    mg::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> icp;
    icp.setDevicePool (pool);
    icp.setUseBidirectionalCorrespondences (true);
    icp.setMaximumIterations (iterations);
    icp.setMaxCorrespondenceDistance (0.02);
    icp.setTransformationEpsilon (1e-12);
    icp.setEuclideanFitnessEpsilon (-1.0); // every iteration
    const double t0 = omp_get_wtime ();
    icp.setInputTarget (tgt);
    icp.setInputSource (src);
    Cloud out;
    icp.align (out); // builds the grids
    const double first = 1e3 * (omp_get_wtime () - t0);
    std::vector<double> t, it;
    for (int r = 0; r < repeat; ++r) {
      const double t1 = omp_get_wtime ();
      icp.align (out);
      t.push_back (1e3 * (omp_get_wtime () - t1));
      it.push_back (bench::median (icp.iterationTimes ()));
    }
    const Eigen::Matrix4f m = icp.getFinalTransformation ();
    Row row;
    row.spec = spec;
    row.logical = pool->size ();
    row.cards = cards (*pool);
    row.time = bench::median (t);
    const std::uint64_t pairs = icp.lastCorrespondenceCount ();
    row.hash = digest (m.data (), 16 * sizeof (float), pairs);
    row.detail = format ("first align %.0f ms (grids included), %.1f ms an iteration, %zu pairs at the end", first, bench::median (it),
                         icp.lastCorrespondenceCount ());
    rows.push_back (row);
  }
  return printRows ("align ms", rows);
}

// ---- Table 4: normals + orientation (bench/normals' bumpy sphere) ----

int
tableNormals (const std::vector<std::string>& specs, std::size_t n, int repeat)
{
  const int k = 40, ko = 12;
  const std::vector<float> pts = bench::bumpySphere (n, 77);
  std::printf ("\nTable 4, normals + orientation: %zu points (a bumpy sphere), normals k %d, orientation k %d (Boruvka forest "
               "on the pool); grid + normals + orientation ms, median of %d\n",
               n, k, ko, repeat);
  std::vector<Row> rows;
  std::vector<float> out4;
  for (const std::string& spec : specs) {
    mg::DevicePool::Ptr pool = mg::DevicePool::create (spec);
    std::vector<double> tot, nm, gr, fo;
    std::size_t outward = 0, valid = 0;
    for (int r = 0; r <= repeat; ++r) { // r == 0: warm-up
      const double t0 = omp_get_wtime ();
      mg::KnnIndex index (pool);
      index.build (pts.data (), n, 12, k);
      const float vp[3] = {0.f, 0.f, 0.f};
      mg::OrientationOptions o;
      o.k = ko;
      const mg::OrientationResult res = mg::orientedNormals (index, pts.data (), k, 0.f, vp, out4, o);
      if (r == 0) continue;
      const double ms = 1e3 * (omp_get_wtime () - t0);
      tot.push_back (ms);
      nm.push_back (ms - res.knn_ms - res.mst_ms);
      gr.push_back (res.knn_ms);
      fo.push_back (res.mst_ms);
    }
    for (std::size_t i = 0; i < n; ++i) {
      const float d = pts[3 * i] * out4[4 * i] + pts[3 * i + 1] * out4[4 * i + 1] + pts[3 * i + 2] * out4[4 * i + 2];
      if (!std::isfinite (d)) continue;
      ++valid;
      outward += d > 0.f;
    }
    Row row;
    row.spec = spec;
    row.logical = pool->size ();
    row.cards = cards (*pool);
    row.time = bench::median (tot);
    row.hash = digest (out4.data (), out4.size () * sizeof (float));
    row.detail = format ("grid + normals %.1f ms, graph %.1f ms, forest + traversal %.1f ms; %.4f%% outward", bench::median (nm),
                         bench::median (gr), bench::median (fo), valid ? 100.0 * static_cast<double> (outward) / valid : 0.0);
    rows.push_back (row);
  }
  return printRows ("total ms", rows);
}

std::vector<std::string>
defaultSpecs ()
{
  const int g = mg::cuda::deviceCount ();
  std::vector<std::string> s;
  if (g <= 0) return {"cpu", "cpu:2", "cpu:3"};
  if (g == 1) return {"cuda:0", "cuda:0x2", "cuda:0x4"};
  for (int c : {1, 2, 3, 4, 8}) {
    if (c > g) break;
    std::string spec = "cuda:0";
    for (int i = 1; i < c; ++i) spec += "," + std::to_string (i);
    s.push_back (spec);
  }
  return s;
}

} // namespace

#if PCL_MULTIGPU_WITH_MPI
int scalingMpi (int argc, char** argv); // scaling_mpi.cpp
#endif

int
main (int argc, char** argv)
{
  if (bench::flag (argc, argv, "-h") || bench::flag (argc, argv, "--help")) {
    std::printf ("usage: scaling [--devices SPEC]... [--tables knn,smooth,icp,normals] [--repeat 3] [--scale 1] [--iterations 500]\n"
                 "       mpirun -np R scaling --mpi [--modes strong,weak] [--strong-n 100000000] [--weak-n 25000000] [--k 16] [--repeat 1]\n"
                 "                            [--devices SPEC]   (the partitioned kNN over MPI ranks: scaling_mpi.cpp)\n");
    return 0;
  }
  if (bench::flag (argc, argv, "--mpi")) {
#if PCL_MULTIGPU_WITH_MPI
    return scalingMpi (argc, argv);
#else
    std::fprintf (stderr, "scaling: --mpi needs a build with PCL_MULTIGPU_WITH_MPI (Open MPI's libopenmpi-dev)\n");
    return 1;
#endif
  }
  std::vector<std::string> specs;
  for (int i = 1; i + 1 < argc; ++i)
    if (std::string (argv[i]) == "--devices") specs.push_back (argv[i + 1]);
  const std::string tables = bench::arg (argc, argv, "--tables", "knn,smooth,icp,normals");
  int differ = 0;
  try {
    const int repeat = std::max (1, std::stoi (bench::arg (argc, argv, "--repeat", "3")));
    const double scale = std::stod (bench::arg (argc, argv, "--scale", "1"));
    const int iterations = std::stoi (bench::arg (argc, argv, "--iterations", "500"));
    const auto size = [scale] (double paper) { return std::max<std::size_t> (100, static_cast<std::size_t> (std::llround (paper * scale))); };
    if (specs.empty ()) specs = defaultSpecs ();
    std::printf ("pcl_multigpu bench/scaling: %zu pools (", specs.size ());
    for (std::size_t i = 0; i < specs.size (); ++i) std::printf ("%s%s", i ? ", " : "", mg::DevicePool::create (specs[i])->describe ().c_str ());
    std::printf ("), sizes x %g, %d host threads\n", scale, omp_get_max_threads ());
    std::fflush (stdout);
    if (tables.find ("knn") != std::string::npos) differ += tableKnn (specs, size (30e6), size (25e6), 40, repeat);
    if (tables.find ("smooth") != std::string::npos) differ += tableSmooth (specs, size (100827698), iterations, 0.25f);
    if (tables.find ("icp") != std::string::npos) differ += tableIcp (specs, size (14351437), size (8796817), repeat);
    if (tables.find ("normals") != std::string::npos) differ += tableNormals (specs, size (30e6), repeat);
  } catch (const std::exception& e) {
    std::fprintf (stderr, "scaling: %s\n", e.what ());
    return 1;
  }
  std::printf ("\n%s\n", differ ? "SOME RESULTS DIFFER from the first pool's" : "every pool gave the first pool's results, bit for bit");
  return differ ? 2 : 0;
}
