/** \file tool_mpi.h
 *  \brief The tools under mpirun (issue 29): `mpirun -np 4 pcl_mg_knn in.pcd` reads one input and tells one
 *  story, as a user expects.
 *
 *  - MPI starts only when the tool was built with it (PCL_MULTIGPU_WITH_MPI) and a launcher started it
 *    (Open MPI's OMPI_COMM_WORLD_SIZE, or PMI / PMIx's variables): a tool run by itself never touches MPI.
 *  - Rank 0 alone writes to stdout: the other ranks' stdout goes to /dev/null from the start (before the
 *    flags are parsed, so that -h and the stage lines appear once). Every rank keeps its stderr.
 *  - The input: equal contiguous shares of its points, in the file's order. A binary PCD is read by every
 *    rank from its own byte range; any other file by rank 0, which scatters the shares (readShare; the
 *    choice and its measurement are in bench/RESULTS.md). --demo inputs are made on every rank, which keeps
 *    its share.
 *  - Errors: the steps that every rank takes on its own (the flags, the devices, rank 0's reading) run in
 *    together(): when one fails, the lowest failing rank tells why in one line and every rank exits 1.
 *    An error inside the collective work is told with its rank and ends the job (MPI_Abort), so that no
 *    rank waits for ever in a collective.
 *  - Outputs are written by rank 0 alone, through the atomic writer of tool_io.h, after every rank's work
 *    is in: an output is complete or absent, never half-written. */
#pragma once

#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <vector>

#include <pcl/console/print.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include "pcl_multigpu/config.h"
#include "pcl_multigpu/runtime/comm.h"
#include "synthetic_scan.h"
#include "tool_common.h"
#include "tool_io.h"
#include "tool_progress.h"
#if PCL_MULTIGPU_WITH_MPI
#include "pcl_multigpu/runtime/comm_mpi.h"
#endif

namespace pcl_multigpu_examples {

/** \brief Whether an MPI launcher started this process. */
inline bool
launchedByMpi ()
{
  return std::getenv ("OMPI_COMM_WORLD_SIZE") || std::getenv ("PMIX_RANK") || std::getenv ("PMI_SIZE");
}

/** \brief The ranks of a tool's run: the MPI world when launched by mpirun, else this process alone. */
class ToolRanks
{
public:
  /** \brief Before runTool in main() (the ranks outlive the error line): silences the stdout of ranks
   *  other than 0. */
  ToolRanks ()
  {
    if (launchedByMpi () && launcherRank () != 0 && !std::freopen ("/dev/null", "w", stdout)) std::fclose (stdout);
  }

  /** \brief Start MPI (when launched by mpirun and built with MPI) and make the communicator: first thing
   *  in the tool's body. From then on an error on one rank ends the job, except inside together(). */
  void
  start (int* argc, char*** argv)
  {
#if PCL_MULTIGPU_WITH_MPI
    if (launchedByMpi ()) {
      session_ = std::make_unique<pcl::multigpu::MpiSession> (argc, argv);
      comm_ = pcl::multigpu::mpiCommunicator ();
      if (comm_->size () > 1) {
        rankNote () = "rank " + std::to_string (comm_->rank ()) + " of " + std::to_string (comm_->size ()) + ": ";
        abortHook () = [] { MPI_Abort (MPI_COMM_WORLD, 1); };
      }
      return;
    }
#else
    (void) argc;
    (void) argv;
    if (launchedByMpi () && launcherRank () == 0)
      std::fprintf (stderr, "%s: warning: started by an MPI launcher, but built without MPI: every rank runs the whole job alone\n",
                    toolName ().c_str ());
#endif
    comm_ = pcl::multigpu::selfCommunicator ();
  }

  const pcl::multigpu::Communicator::Ptr& comm () const { return comm_; }
  int rank () const { return comm_ ? comm_->rank () : 0; }
  int size () const { return comm_ ? comm_->size () : 1; }
  /** \brief More than one rank: the distributed path. */
  bool distributed () const { return size () > 1; }

  /** \brief Collective: run fn on every rank. When it throws on some, the lowest of them tells its error
   *  (its rank named unless it is 0), the others end quietly (QuietExit), and no job is aborted: every
   *  rank leaves here together. */
  template <typename Fn>
  void
  together (const Fn& fn) const
  {
    std::exception_ptr failed;
    try {
      fn ();
    } catch (...) {
      failed = std::current_exception ();
    }
    if (size () == 1) {
      if (failed) std::rethrow_exception (failed);
      return;
    }
    const char mine = failed ? 1 : 0;
    std::vector<char> flags (static_cast<std::size_t> (size ()));
    comm_->allgather (&mine, 1, flags.data ());
    int first = -1;
    for (int r = 0; r < size () && first < 0; ++r)
      if (flags[static_cast<std::size_t> (r)]) first = r;
    if (first < 0) return;
    abortHook () = nullptr;
    rankNote () = first == 0 ? std::string () : "rank " + std::to_string (first) + " of " + std::to_string (size ()) + ": ";
    if (rank () == first) std::rethrow_exception (failed);
    throw QuietExit ();
  }

  /** \brief Rank r's share [begin, end) of n points: equal contiguous ranges in the input's order. */
  void
  share (std::size_t n, std::size_t& begin, std::size_t& end) const
  {
    const std::uint64_t R = static_cast<std::uint64_t> (size ()), r = static_cast<std::uint64_t> (rank ());
    begin = static_cast<std::size_t> (n * r / R);
    end = static_cast<std::size_t> (n * (r + 1) / R);
  }

  /** \brief Collective: rank 0 reads the input (load() there), the others wait; then each rank gets its
   *  share of the points. When rank 0's reading fails, it tells why and the others end quietly. `total`:
   *  the input's points (all ranks). */
  template <typename Load>
  pcl::PointCloud<pcl::PointXYZ>::Ptr
  readAndScatter (const Load& load, std::size_t& total) const
  {
    pcl::PointCloud<pcl::PointXYZ>::Ptr all;
    together ([&] {
      if (rank () == 0) all = load ();
    });
    std::uint64_t n = rank () == 0 ? all->size () : 0;
    comm_->allreduceSum (&n, 1);
    total = static_cast<std::size_t> (n);
    std::vector<std::vector<char>> send (static_cast<std::size_t> (size ())), recv;
    if (rank () == 0)
      for (int r = 0; r < size (); ++r) {
        const std::uint64_t R = static_cast<std::uint64_t> (size ());
        const std::size_t b = static_cast<std::size_t> (n * static_cast<std::uint64_t> (r) / R);
        const std::size_t e = static_cast<std::size_t> (n * static_cast<std::uint64_t> (r + 1) / R);
        send[static_cast<std::size_t> (r)].resize ((e - b) * sizeof (pcl::PointXYZ));
        if (e > b) std::memcpy (send[static_cast<std::size_t> (r)].data (), &(*all)[b], (e - b) * sizeof (pcl::PointXYZ));
      }
    all.reset ();
    comm_->alltoallv (send, recv);
    send.clear ();
    pcl::PointCloud<pcl::PointXYZ>::Ptr mine (new pcl::PointCloud<pcl::PointXYZ>);
    mine->resize (recv[0].size () / sizeof (pcl::PointXYZ));
    if (!mine->empty ()) std::memcpy (&(*mine)[0], recv[0].data (), recv[0].size ());
    return mine;
  }

  /** \brief Collective: this rank's share of the input file. A binary PCD is read by every rank from its
   *  own byte range (readPcdShare: no rank holds the whole file, nothing is sent; bench/RESULTS.md has the
   *  measurement), when every rank can; any other file, or one some rank cannot read (a folder that only
   *  rank 0 sees), is read by rank 0 and scattered (readAndScatter with `load`), which also reports a bad
   *  file. by_ranges false: always rank 0. `ranges` tells which way it went. */
  template <typename Load>
  pcl::PointCloud<pcl::PointXYZ>::Ptr
  readShare (const std::string& path, const Load& load, std::size_t& total, bool by_ranges, bool& ranges) const
  {
    pcl::PointCloud<pcl::PointXYZ>::Ptr mine (new pcl::PointCloud<pcl::PointXYZ>);
    std::uint64_t read = 0, n = 0;
    if (by_ranges) {
      try {
        std::size_t t = 0;
        read = readPcdShare (path, static_cast<std::uint64_t> (rank ()), static_cast<std::uint64_t> (size ()), *mine, t) ? 1 : 0;
        n = t;
      } catch (...) {
        read = 0;
      }
    }
    std::uint64_t agree[2] = {read, n};
    comm_->allreduceSum (agree, 2);
    ranges = agree[0] == static_cast<std::uint64_t> (size ()) && agree[1] == n * static_cast<std::uint64_t> (size ());
    if (!ranges) {
      mine.reset ();
      return readAndScatter (load, total);
    }
    total = static_cast<std::size_t> (n);
    std::uint64_t finite = 0;
    for (const pcl::PointXYZ& p : *mine) finite += std::isfinite (p.x) && std::isfinite (p.y) && std::isfinite (p.z);
    comm_->allreduceSum (&finite, 1);
    together ([&] {
      if (finite == 0 && rank () == 0)
        throw ToolError (path + ": no point of the " + std::to_string (n) + " has finite x, y, z (all NaN or infinite)");
    });
    return mine;
  }

  /** \brief Collective: this rank's share of a tool's input. demo_n > 0: every rank makes the built-in
   *  synthetic scan of demo_n points (seed 42, noise demo_noise) and keeps its share, nothing sent; else the
   *  file, read by readShare (by byte ranges unless mpi_read is "rank0"). The input's line goes to stdout
   *  (rank 0's). total: the input's points. */
  pcl::PointCloud<pcl::PointXYZ>::Ptr
  inputShare (const std::string& file, int demo_n, const std::string& mpi_read, std::size_t& total, float demo_noise = 0.002f) const
  {
    if (demo_n > 0) {
      const pcl::PointCloud<pcl::PointXYZ>::Ptr all = syntheticScan (static_cast<std::size_t> (demo_n), 42, demo_noise);
      std::size_t b, e;
      share (all->size (), b, e);
      pcl::PointCloud<pcl::PointXYZ>::Ptr mine (new pcl::PointCloud<pcl::PointXYZ>);
      mine->assign (all->begin () + static_cast<std::ptrdiff_t> (b), all->begin () + static_cast<std::ptrdiff_t> (e), 1);
      total = all->size ();
      pcl::console::print_info ("Input: built-in synthetic scan, %zu points, noise %g (seed 42), over %d ranks\n", total, demo_noise, size ());
      return mine;
    }
    const auto t0 = std::chrono::steady_clock::now ();
    bool ranges = false;
    pcl::PointCloud<pcl::PointXYZ>::Ptr mine = readShare (
      file,
      [&] {
        Stage reading ("reading " + file);
        const InputCloud in = loadCloud (file);
        reading.end (formatted ("Input: %s, %zu points (%zu finite), loaded in %.0f ms; sent to %d ranks", file.c_str (), in.all->size (),
                                in.finite->size (), reading.milliseconds (), size ()));
        return in.all;
      },
      total, mpi_read != "rank0", ranges);
    double ms = std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t0).count ();
    comm_->allreduceMax (&ms, 1);
    if (ranges) pcl::console::print_info ("Input: %s, %zu points; each of %d ranks read its byte range, in %.0f ms\n", file.c_str (), total, size (), ms);
    else pcl::console::print_info ("Input over %d ranks in %.0f ms\n", size (), ms);
    return mine;
  }

  /** \brief Collective: every rank's points (mine, then cleared) to rank 0, in rank order: there `all`
   *  gets the input's `total` points (checked: an internal error otherwise), elsewhere nothing. */
  template <typename PointT>
  void
  gatherAtRankZero (pcl::PointCloud<PointT>& mine, std::size_t total, pcl::PointCloud<PointT>& all) const
  {
    std::vector<std::vector<char>> send (static_cast<std::size_t> (size ())), recv;
    send[0].resize (mine.size () * sizeof (PointT));
    if (!mine.empty ()) std::memcpy (send[0].data (), &mine[0], send[0].size ());
    mine.clear ();
    comm_->alltoallv (send, recv);
    send.clear ();
    together ([&] {
      if (rank () != 0) return;
      all.resize (total);
      std::size_t at = 0;
      for (const std::vector<char>& part : recv) {
        const std::size_t rows = part.size () / sizeof (PointT);
        if (at + rows > total) throw ToolError ("the ranks sent more points than the input has");
        if (rows) std::memcpy (&all[at], part.data (), part.size ());
        at += rows;
      }
      if (at != total) throw ToolError ("the ranks sent " + std::to_string (at) + " points for the input's " + std::to_string (total));
    });
  }

private:
#if PCL_MULTIGPU_WITH_MPI
  std::unique_ptr<pcl::multigpu::MpiSession> session_;
#endif
  pcl::multigpu::Communicator::Ptr comm_;
};

/** \brief --mpi-read's values: ranges (each rank reads its byte range of a binary PCD) or rank0. */
inline std::string
checkMpiRead (const std::string& v)
{
  return v == "ranges" || v == "rank0" ? "" : "wants ranges or rank0, got '" + v + "'";
}

/** \brief splitmix64's finaliser. */
inline std::uint64_t
mix64 (std::uint64_t x)
{
  x += 0x9e3779b97f4a7c15ull;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ull;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebull;
  return x ^ (x >> 31);
}

/** \brief A digest of rows that does not depend on how they are split over ranks: the sum over rows of a
 *  hash of (global row, its indices, its distance bits). row(q, j) and dist(q, j) give entry j of local
 *  row q, count(q) its length. */
template <typename Count, typename Index, typename Dist>
std::uint64_t
rowsDigest (std::size_t n_rows, std::uint64_t first_row, const Count& count, const Index& index, const Dist& dist)
{
  std::uint64_t sum = 0;
#pragma omp parallel for reduction(+ : sum) schedule(static)
  for (std::int64_t q = 0; q < static_cast<std::int64_t> (n_rows); ++q) {
    const std::size_t qq = static_cast<std::size_t> (q);
    std::uint64_t h = mix64 (first_row + qq);
    for (std::size_t j = 0, c = static_cast<std::size_t> (count (qq)); j < c; ++j) {
      const float d = dist (qq, j);
      std::uint32_t bits;
      std::memcpy (&bits, &d, sizeof bits);
      h = mix64 (h ^ static_cast<std::uint64_t> (index (qq, j)));
      h = mix64 (h ^ bits);
    }
    sum += h;
  }
  return sum;
}

} // namespace pcl_multigpu_examples
