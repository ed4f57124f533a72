// bench/scaling --mpi (issue 29): the partitioned kNN over MPI ranks, launched under mpirun, one row a
// mode for the rank count it was launched with:
//
//   mpirun -np R scaling --mpi [--modes strong,weak] [--strong-n 100000000] [--weak-n 25000000] [--k 16]
//                        [--repeat 1] [--devices SPEC] [--layout scattered|tiles] [--smooth ITER [--smooth-k 40]]
//
// strong: a fixed cloud of --strong-n points split over the ranks; weak: --weak-n points a rank. The cloud
// is bench/smoothing's noisy sphere, rank r giving points [offset(r), offset(r + 1)) of its seeded
// sequence (contiguous ranges of a file whose points are not spatially sorted: nearly every point moves to
// another rank's partition); with --layout tiles the sequence is sorted by z, so that a rank's share is a
// band of the sphere, as a scan written tile by tile (only the halo and the rows near the cuts move). Each rank builds the PartitionedKnnIndex on its pool (--devices, else the
// default pool) and runs self-kNN. Printed by rank 0: the slowest rank's build, query and exchange times
// (medians of --repeat after a warm-up), the largest peak resident memory of a rank (getrusage), the halo
// points and the bytes sent over all ranks, and a digest of every row (indices and distance bits, in
// global order), the same for every rank count when the rows are. One launch gives one rank count: run
// it for np = 1, 2, 4 and divide the totals (bench/RESULTS.md has the commands and the table).
// --smooth ITER: after the kNN, each mode also smooths its cloud across the ranks (PartitionedSmoother,
// --smooth-k neighbours, alpha 0.65, the default sigma, ITER iterations): a second line with the slowest
// rank's build and pass times, its exchanges (with their waits), the ghosts over all ranks, the bytes a
// pass, and a digest of the smoothed points (global index and bits), the same for every rank count.
#include "pcl_multigpu/config.h"

#if PCL_MULTIGPU_WITH_MPI

#include <mpi.h>
#include <omp.h>
#include <sys/resource.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <stdexcept>
#include <string>
#include <vector>

#include "bench_common.h"
#include "bench_inputs.h"
#include "pcl_multigpu/knn/partitioned_knn.h"
#include "pcl_multigpu/runtime/comm_mpi.h"
#include "pcl_multigpu/smoothing/partitioned_smoother.h"

namespace mg = pcl::multigpu;

namespace {

double
nowMs ()
{
  return std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now ().time_since_epoch ()).count ();
}

/** \brief An order-independent digest of this rank's rows, keyed by global row (so the ranks' sum does not
 *  depend on how the rows are split). */
std::uint64_t
rowsDigest (const mg::PartitionedKnnResult& r, std::uint64_t first_row)
{
  std::uint64_t sum = 0;
#pragma omp parallel for reduction(+ : sum) schedule(static)
  for (std::int64_t q = 0; q < static_cast<std::int64_t> (r.n_queries); ++q) {
    std::uint64_t h = bench::hash64 (first_row + static_cast<std::uint64_t> (q));
    for (int j = 0; j < r.k; ++j) {
      h = bench::hash64 (h ^ static_cast<std::uint64_t> (r.row (static_cast<std::size_t> (q))[j]));
      h = bench::hash64 (h ^ mg::floatBits (r.distRow (static_cast<std::size_t> (q))[j]));
    }
    sum += h;
  }
  return sum;
}

double
peakRssMb ()
{
  rusage u{};
  getrusage (RUSAGE_SELF, &u);
  return static_cast<double> (u.ru_maxrss) / 1024.0;
}

/** \brief The smoothing across the ranks of pts (this rank's share, its first global index `first`):
 *  one line, printed by rank 0. */
void
smoothMode (const std::string& mode, std::uint64_t n_total, std::uint64_t first, const std::vector<float>& pts, int k, int iterations,
            const mg::DevicePool::Ptr& pool, const mg::Communicator::Ptr& comm)
{
  mg::PartitionedKnnIndex index (pool, comm);
  index.build (pts.data (), pts.size () / 3, 3 * sizeof (float), k + 1);
  mg::PartitionedSmoother smoother (index);
  comm->barrier ();
  const double a = nowMs ();
  smoother.build (pts.data (), 3 * sizeof (float), k, 0.65f);
  comm->barrier ();
  const double b = nowMs ();
  smoother.smooth (iterations, 0.63f, -0.64f);
  comm->barrier ();
  const double c = nowMs ();
  std::vector<float> out (pts);
  smoother.result (out.data (), 3 * sizeof (float));
  const mg::PartitionedSmoothTimings& t = smoother.timings ();
  double ms[4] = {b - a, c - b, t.exchange_ms, peakRssMb ()};
  comm->allreduceMax (ms, 4);
  std::uint64_t digest = 0;
  for (std::size_t i = 0; i < out.size () / 3; ++i) {
    std::uint64_t h = bench::hash64 (first + i);
    for (int d = 0; d < 3; ++d) h = bench::hash64 (h ^ mg::floatBits (out[3 * i + static_cast<std::size_t> (d)]));
    digest += h;
  }
  std::uint64_t sums[3] = {t.ghost_points, t.bytes_per_pass, digest};
  comm->allreduceSum (sums, 3);
  if (comm->rank () == 0) {
    const double passes = std::max (1.0, 2.0 * iterations);
    std::printf ("%-7s %5d %12llu  smooth k %d, %d iterations: build %.1f ms, passes %.1f ms (%.2f ms a pass), exchange %.1f ms, peak %.1f MB, "
                 "ghosts %.2f%%, %.3f MB a pass  %016llx\n",
                 mode.c_str (), comm->size (), static_cast<unsigned long long> (n_total), k, iterations, ms[0], ms[1], ms[1] / passes, ms[2], ms[3],
                 100.0 * static_cast<double> (sums[0]) / static_cast<double> (n_total), static_cast<double> (sums[1]) / 1e6,
                 static_cast<unsigned long long> (sums[2]));
    std::fflush (stdout);
  }
}

void
runMode (const std::string& mode, std::uint64_t n_total, int k, int repeat, bool tiles, const mg::DevicePool::Ptr& pool,
         const mg::Communicator::Ptr& comm, int smooth_iterations, int smooth_k)
{
  const int R = comm->size (), me = comm->rank ();
  const std::uint64_t first = n_total * static_cast<std::uint64_t> (me) / static_cast<std::uint64_t> (R);
  const std::uint64_t last = n_total * static_cast<std::uint64_t> (me + 1) / static_cast<std::uint64_t> (R);
  const std::vector<float> pts = bench::noisySphere (last - first, 0.002f, 7, first, tiles ? n_total : 0);
  std::vector<double> tb, tq, tx;
  mg::PartitionedKnnResult res;
  mg::PartitionStats st;
  for (int r = 0; r <= repeat; ++r) {
    mg::PartitionedKnnIndex index (pool, comm);
    comm->barrier ();
    const double a = nowMs ();
    index.build (pts.data (), pts.size () / 3, 3 * sizeof (float), k);
    comm->barrier ();
    const double b = nowMs ();
    index.selfKnn (k, res);
    comm->barrier ();
    const double c = nowMs ();
    if (r) {
      tb.push_back (b - a);
      tq.push_back (c - b);
      tx.push_back (index.stats ().exchange_ms);
    }
    st = index.stats ();
  }
  double t[4] = {bench::median (tb), bench::median (tq), bench::median (tx), peakRssMb ()};
  comm->allreduceMax (t, 4);
  std::uint64_t sums[4] = {st.halo_points, st.build_bytes_sent + st.query_bytes_sent, st.queries_forwarded, rowsDigest (res, first)};
  comm->allreduceSum (sums, 4);
  if (me == 0) {
    std::printf ("%-7s %5d %12llu %11llu %10.1f %10.1f %10.1f %11.1f %10.1f %10.2f %10.3f %10llu  %016llx\n", mode.c_str (), R,
                 static_cast<unsigned long long> (n_total), static_cast<unsigned long long> (n_total / static_cast<std::uint64_t> (R)), t[0], t[1],
                 t[0] + t[1], t[2], t[3], 100.0 * static_cast<double> (sums[0]) / static_cast<double> (n_total), static_cast<double> (sums[1]) / 1e9,
                 static_cast<unsigned long long> (sums[2]), static_cast<unsigned long long> (sums[3]));
    std::fflush (stdout);
  }
  if (smooth_iterations > 0) smoothMode (mode, n_total, first, pts, smooth_k, smooth_iterations, pool, comm);
}

} // namespace

int
scalingMpi (int argc, char** argv)
{
  mg::MpiSession session (&argc, &argv);
  const mg::Communicator::Ptr comm = mg::mpiCommunicator ();
  try {
    const std::string modes = bench::arg (argc, argv, "--modes", "strong,weak");
    const std::uint64_t strong_n = std::stoull (bench::arg (argc, argv, "--strong-n", "100000000"));
    const std::uint64_t weak_n = std::stoull (bench::arg (argc, argv, "--weak-n", "25000000"));
    const int k = std::stoi (bench::arg (argc, argv, "--k", "16"));
    const int repeat = std::max (1, std::stoi (bench::arg (argc, argv, "--repeat", "1")));
    const std::string spec = bench::arg (argc, argv, "--devices", "");
    const std::string layout = bench::arg (argc, argv, "--layout", "scattered");
    if (layout != "scattered" && layout != "tiles") throw std::runtime_error ("--layout is scattered or tiles, not " + layout);
    const bool tiles = layout == "tiles";
    const int smooth_iterations = std::stoi (bench::arg (argc, argv, "--smooth", "0"));
    const int smooth_k = std::stoi (bench::arg (argc, argv, "--smooth-k", "40"));
    const mg::DevicePool::Ptr pool = spec.empty () ? mg::defaultDevicePool () : mg::DevicePool::create (spec);
    if (comm->rank () == 0) {
      std::printf ("pcl_multigpu bench/scaling --mpi: %d ranks, each on %s with %d host threads, k %d, median of %d after a warm-up\n\n",
                   comm->size (), pool->describe ().c_str (), omp_get_max_threads (), k, repeat);
      std::printf ("%-7s %5s %12s %11s %10s %10s %10s %11s %10s %10s %10s %10s  %s\n", "mode", "ranks", "points", "per_rank", "build_ms", "query_ms",
                   "total_ms", "exchange_ms", "peak_MB", "halo%", "sent_GB", "sent_on", "rows digest");
    }
    if (modes.find ("strong") != std::string::npos)
      runMode (tiles ? "strong-t" : "strong", strong_n, k, repeat, tiles, pool, comm, smooth_iterations, smooth_k);
    if (modes.find ("weak") != std::string::npos)
      runMode (tiles ? "weak-t" : "weak", weak_n * static_cast<std::uint64_t> (comm->size ()), k, repeat, tiles, pool, comm, smooth_iterations,
               smooth_k);
  } catch (const std::exception& e) {
    std::fprintf (stderr, "scaling --mpi, rank %d: %s\n", comm->rank (), e.what ());
    MPI_Abort (MPI_COMM_WORLD, 1);
  }
  return 0;
}

#endif
