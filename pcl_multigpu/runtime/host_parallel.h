/** \file host_parallel.h
 *  \brief Internal: a loop over chunks of [0, n) on the host's OpenMP threads that stays parallel when it is
 *  called from inside a parallel region. There (an OpenMP task of the segmentation's deeper level, say) a
 *  nested `omp parallel` runs on one thread, OpenMP's nesting being off: the chunks become tasks of the
 *  enclosing team (explicit tasks in a task group), which its idle threads take. Elsewhere an ordinary parallel for.
 *
 *  f(begin, end) is called once for each chunk [c * chunk, min(n, (c + 1) * chunk)), on some thread, in
 *  no particular order; f must not throw (an exception would end the program, as from any OpenMP
 *  region). A chunk's body contains no task scheduling point of its own, so per-thread scratch
 *  (thread_local) is never shared by two chunks at once. */
#pragma once

#include <omp.h>

#include <algorithm>
#include <cstddef>
#include <cstdint>

namespace pcl {
namespace multigpu {
namespace detail {

template <typename F>
void
hostParallelChunks (std::size_t n, std::size_t chunk, F&& f)
{
  if (!n) return;
  chunk = std::max<std::size_t> (chunk, 1);
  const std::int64_t chunks = static_cast<std::int64_t> ((n + chunk - 1) / chunk);
  auto body = [&] (std::int64_t c) {
    const std::size_t b = static_cast<std::size_t> (c) * chunk;
    f (b, std::min (n, b + chunk));
  };
  if (omp_in_parallel ()) {
    // Explicit tasks in a task group: GCC 12's taskloop ran every chunk on the encountering thread here
    // (measured: the same time as one thread, with the team's other threads idle at a barrier).
#pragma omp taskgroup
    {
      for (std::int64_t c = 0; c < chunks; ++c) {
#pragma omp task firstprivate(c)
        body (c);
      }
    }
  } else {
#pragma omp parallel for schedule(dynamic, 1)
    for (std::int64_t c = 0; c < chunks; ++c) body (c);
  }
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
