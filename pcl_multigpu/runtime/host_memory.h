/** \file host_memory.h
 *  \brief Large host output arrays: a fresh vector of hundreds of MB costs more in page faults than the
 *  copy into it (30M normals, 480 MB: ~200 ms of 4 KB faults on the H100 machine against ~35 ms for the
 *  device download). growForWrite() asks the kernel for transparent huge pages on such a vector before its
 *  first touch (Linux madvise; a hint: where THP is off it changes nothing). */
#pragma once

#include <cstddef>
#include <cstdint>
#include <algorithm>
#include <memory>
#include <thread>
#include <utility>
#include <vector>

#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief v.resize(n), with huge pages asked for first when the vector must grow by at least 32 MB. */
template <typename T, typename A>
void
growForWrite (std::vector<T, A>& v, std::size_t n)
{
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr std::size_t kHuge = std::size_t (2) << 20;
  if (n > v.capacity () && (n - v.size ()) * sizeof (T) >= (std::size_t (32) << 20)) {
    std::vector<T, A> fresh;
    fresh.reserve (n);
    const std::uintptr_t lo = (reinterpret_cast<std::uintptr_t> (fresh.data ()) + kHuge - 1) & ~(kHuge - 1);
    const std::uintptr_t hi = (reinterpret_cast<std::uintptr_t> (fresh.data () + n)) & ~(kHuge - 1);
    if (hi > lo) madvise (reinterpret_cast<void*> (lo), hi - lo, MADV_HUGEPAGE); // a hint: failures ignored
    fresh.assign (v.begin (), v.end ());
    fresh.resize (n);
    v.swap (fresh);
    return;
  }
#endif
  v.resize (n);
}

/** \brief An allocator whose construct() without arguments default-initialises: resize() of a vector of
 *  numbers then leaves them unwritten (no serial zero-fill of gigabytes), for arrays that are written in
 *  full, in parallel, before they are read. */
template <typename T>
struct DefaultInitAllocator : std::allocator<T>
{
  template <typename U>
  struct rebind
  {
    using other = DefaultInitAllocator<U>;
  };
  DefaultInitAllocator () = default;
  template <typename U>
  DefaultInitAllocator (const DefaultInitAllocator<U>&) noexcept
  {
  }
  template <typename U>
  void
  construct (U* p) noexcept
  {
    ::new (static_cast<void*> (p)) U;
  }
  template <typename U, typename... Args>
  void
  construct (U* p, Args&&... args)
  {
    ::new (static_cast<void*> (p)) U (std::forward<Args> (args)...);
  }
  /** \brief Storage for n; from 32 MB on, transparent huge pages asked for before the first touch (512
   *  times fewer page faults: the GPU machine's kernel takes ~10 us a 4 KB fault, and parallel first
   *  touches of one process queue on its memory map). */
  T*
  allocate (std::size_t n)
  {
    T* p = std::allocator<T>::allocate (n);
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    constexpr std::size_t kHuge = std::size_t (2) << 20;
    if (n * sizeof (T) >= (std::size_t (32) << 20)) {
      const std::uintptr_t lo = (reinterpret_cast<std::uintptr_t> (p) + kHuge - 1) & ~(kHuge - 1);
      const std::uintptr_t hi = reinterpret_cast<std::uintptr_t> (p + n) & ~(kHuge - 1);
      if (hi > lo) madvise (reinterpret_cast<void*> (lo), hi - lo, MADV_HUGEPAGE); // a hint: failures ignored
    }
#endif
    return p;
  }
};

/** \brief Pages of host arrays mapped writable by background threads (Linux MADV_POPULATE_WRITE: each
 *  page faulted in as a write would fault it, its contents left as they are, so the arrays' writers may run
 *  beside it), while the caller's devices work: a large result array's first touch (~10 us a 4 KB fault on
 *  the GPU machine's kernel, a zeroed 2 MB huge page each) then overlaps the searches instead of following
 *  them. Where the kernel lacks it (before 5.14) nothing happens. Joined by join() or the destructor. */
class BackgroundPrefault
{
public:
  BackgroundPrefault () = default;
  BackgroundPrefault (const BackgroundPrefault&) = delete;
  BackgroundPrefault& operator= (const BackgroundPrefault&) = delete;
  ~BackgroundPrefault () { join (); }

  /** \brief Prefault [p, p + bytes) on `threads` threads (at least one), in pieces of 64 MB. */
  void
  add (void* p, std::size_t bytes, int threads)
  {
#if defined(__linux__) && defined(MADV_POPULATE_WRITE)
    constexpr std::uintptr_t kPage = 4096;
    const std::uintptr_t lo = (reinterpret_cast<std::uintptr_t> (p) + kPage - 1) & ~(kPage - 1);
    const std::uintptr_t hi = (reinterpret_cast<std::uintptr_t> (p) + bytes) & ~(kPage - 1);
    if (hi <= lo || threads < 1) return;
    const std::uintptr_t share = ((hi - lo) / static_cast<std::uintptr_t> (threads) + kPage - 1) & ~(kPage - 1);
    for (std::uintptr_t b = lo; b < hi; b += share) {
      const std::uintptr_t e = std::min (hi, b + share);
      threads_.emplace_back ([b, e] {
        constexpr std::uintptr_t kPiece = std::uintptr_t (64) << 20;
        for (std::uintptr_t at = b; at < e; at += kPiece)
          if (madvise (reinterpret_cast<void*> (at), std::min (kPiece, e - at), MADV_POPULATE_WRITE) != 0) return; // unsupported: stop
      });
    }
#else
    (void) p;
    (void) bytes;
    (void) threads;
#endif
  }
  void
  join ()
  {
    for (auto& t : threads_)
      if (t.joinable ()) t.join ();
    threads_.clear ();
  }

private:
  std::vector<std::thread> threads_;
};

} // namespace detail

/** \brief A host vector whose resize() leaves new numbers unwritten (detail::DefaultInitAllocator). */
template <typename T>
using HostVector = std::vector<T, detail::DefaultInitAllocator<T>>;

} // namespace multigpu
} // namespace pcl
