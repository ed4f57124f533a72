/** \file host_parallel.h
 *  \brief Internal: work on the host's OpenMP threads that stays parallel when it is called from inside a
 *  parallel region (an OpenMP task of the segmentation's deeper level, say), where a nested `omp parallel`
 *  runs on one thread, OpenMP's nesting being off. Three forms: a loop over chunks (hostParallelChunks()),
 *  a group of tasks started as they become known (HostTaskGroup), and a loop of tasks that may throw
 *  (hostParallelFor()).
 *
 *  hostParallelChunks(): inside a region the chunks become tasks of the enclosing team (explicit tasks in
 *  a task group), which its idle threads take; elsewhere an ordinary parallel for. f(begin, end) is called
 *  once for each chunk [c * chunk, min(n, (c + 1) * chunk)), on some thread, in no particular order; f
 *  must not throw (an exception would end the program, as from any OpenMP region). A chunk's body
 *  contains no task scheduling point of its own, so per-thread scratch (thread_local) is never shared by
 *  two chunks at once. */
#pragma once

#include <omp.h>

#include <algorithm>
#include <atomic>
#include <cstddef>
#include <cstdint>

#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief a = min(a, v) on the host's threads (the minima of Borůvka's rounds). */
inline void
atomicMin (std::atomic<std::uint64_t>& a, std::uint64_t v)
{
  std::uint64_t cur = a.load (std::memory_order_relaxed);
  while (v < cur && !a.compare_exchange_weak (cur, v, std::memory_order_relaxed)) {
  }
}

/** \brief a = max(a, v) on the host's threads. */
inline void
atomicMax (std::atomic<std::uint64_t>& a, std::uint64_t v)
{
  std::uint64_t cur = a.load (std::memory_order_relaxed);
  while (v > cur && !a.compare_exchange_weak (cur, v, std::memory_order_relaxed)) {
  }
}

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

/** \brief Tasks on the host's OpenMP threads, for work that a loop of equal chunks does not fit: tasks
 *  started as their inputs become known, of unequal sizes, that may throw. run (body) runs body on one
 *  thread of a new parallel region, or, called from inside a region (a task of an enclosing group, a
 *  chunk of hostParallelChunks()), inside a task group of that region, so that nested work shares the
 *  enclosing team's threads instead of running on one (OpenMP's nesting being off). Inside the body,
 *  spawn (f) starts f as a task. run() returns once every task is done and rethrows the first exception
 *  that the body or a task threw; the tasks not yet started when one has thrown are skipped. */
class HostTaskGroup
{
public:
  template <typename F>
  void
  run (F&& body)
  {
    auto guarded = [&] {
      try {
        body ();
      } catch (...) {
        error_.capture ();
      }
    };
    if (omp_in_parallel ()) {
#pragma omp taskgroup
      guarded ();
    } else {
#pragma omp parallel
#pragma omp single
      guarded (); // the barrier closing the single construct waits for the tasks
    }
    error_.rethrow ();
  }

  /** \brief Start f (copied) as a task; only from inside run()'s body or a task of it. */
  template <typename F>
  void
  spawn (F f)
  {
#pragma omp task firstprivate(f)
    {
      if (!error_.any ()) {
        try {
          f ();
        } catch (...) {
          error_.capture ();
        }
      }
    }
  }

private:
  FirstError error_;
};

/** \brief f(i) for every i in [0, count), each a task of a HostTaskGroup: for iterations of unequal cost
 *  (whole searches) that may throw; the first exception is rethrown once all are done. */
template <typename F>
void
hostParallelFor (std::size_t count, F f)
{
  HostTaskGroup tasks;
  tasks.run ([&] {
    for (std::size_t i = 0; i < count; ++i) tasks.spawn ([&f, i] { f (i); });
  });
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
