// The CPU backend of the normals: normalOfQuery (normal_search.h) in OpenMP loops over the grid.
#include <omp.h>

#include <algorithm>
#include <atomic>
#include <vector>

#include "pcl_multigpu/grid/grid_cpu.h"
#include "pcl_multigpu/normals/normal_search.h"
#include "pcl_multigpu/normals/normals_backend.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {

namespace {

/** \brief A batch's rows counted as its threads do them, for a RowsDone: each thread counts its own (a
 *  cache line each), hands every kStep of them on, and the first thread (the batch's caller) tells what
 *  was handed on; finish() tells the rest. */
class RowCounter
{
public:
  static constexpr std::size_t kStep = 4096;

  RowCounter (int threads, std::size_t rows, const RowsDone& to) : counts_ (static_cast<std::size_t> (std::max (1, threads))), rows_ (rows), to_ (to) {}

  /** \brief One row more, on any thread of the batch's region. */
  void
  row ()
  {
    const std::size_t t = static_cast<std::size_t> (omp_get_thread_num ());
    if (t >= counts_.size ()) { // a team larger than asked for: counted one by one
      pending_.fetch_add (1, std::memory_order_relaxed);
      return;
    }
    if (++counts_[t].n % kStep != 0) return;
    pending_.fetch_add (kStep, std::memory_order_relaxed);
    if (t == 0) tell (pending_.exchange (0, std::memory_order_relaxed));
  }

  /** \brief After the region, on its first thread: the rows not told yet; then what the callback threw. */
  void
  finish ()
  {
    if (rows_ > told_) tell (rows_ - told_);
    error_.rethrow ();
  }

private:
  void
  tell (std::size_t rows)
  {
    if (rows == 0 || error_.any ()) return;
    rows = std::min (rows, rows_ - told_);
    told_ += rows;
    try {
      to_ (rows);
    } catch (...) { // not out of the OpenMP region: rethrown by finish()
      error_.capture ();
    }
  }

  struct alignas (64) Count
  {
    std::size_t n = 0;
  };
  std::vector<Count> counts_;
  std::atomic<std::size_t> pending_{0};
  const std::size_t rows_;
  std::size_t told_ = 0; // first thread only
  const RowsDone& to_;
  FirstError error_;
};

/** \brief The batch's rows; Counted: each also counted by *counter (without, the loops are those of a call
 *  without progress, nothing added). */
template <bool Counted>
void
rows (CpuGrid& grid, const QueryBatch& b, int k, float radius, const float vp[3], float* out, RowCounter* counter)
{
  const GridView g = grid.view ();
  const std::uint32_t* where = grid.positions ();
  if (b.self) { // the grid's points in their (cell) order, rows by input index; NaN rows for invalid ones
    auto one = [&] (float x, float y, float z, std::size_t row, std::uint64_t* scratch) {
      KnnList list{scratch, k, 0};
      normalOfQuery (g, where, x, y, z, k, radius, vp, list, out + 4 * row);
      if constexpr (Counted) counter->row ();
    };
    grid.forSelf (b, one, k);
    return;
  }
#pragma omp parallel num_threads(grid.threads ())
  {
    std::vector<std::uint64_t> scratch (static_cast<std::size_t> (std::max (1, k)));
#pragma omp for schedule(dynamic, 256)
    for (std::int64_t t = 0; t < static_cast<std::int64_t> (b.size ()); ++t) {
      float q[3];
      grid.queryAt (b, static_cast<std::size_t> (t), q);
      KnnList list{scratch.data (), k, 0};
      normalOfQuery (g, where, q[0], q[1], q[2], k, radius, vp, list, out + 4 * t);
      if constexpr (Counted) counter->row ();
    }
  }
}

} // namespace

void
normalRowsCpu (DeviceGrid& dg, const QueryBatch& b, int k, float radius, const float vp[3], float* out, const RowsDone& rows_done)
{
  CpuGrid& grid = static_cast<CpuGrid&> (dg);
  const double t0 = nowMs ();
  grid.timings = GridTimings{};
  if (rows_done) {
    RowCounter counter (grid.threads (), b.size (), rows_done);
    rows<true> (grid, b, k, radius, vp, out, &counter);
    grid.timings.search_ms = nowMs () - t0;
    counter.finish ();
  } else {
    rows<false> (grid, b, k, radius, vp, out, nullptr);
    grid.timings.search_ms = nowMs () - t0;
  }
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
