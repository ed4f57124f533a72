/** \file host_memory.h
 *  \brief Large host output arrays: a fresh vector of hundreds of MB costs more in page faults than the
 *  copy into it (30M normals, 480 MB: ~200 ms of 4 KB faults on the H100 machine against ~35 ms for the
 *  device download). growForWrite() asks the kernel for transparent huge pages on such a vector before its
 *  first touch (Linux madvise; a hint: where THP is off it changes nothing). */
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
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

} // namespace detail

/** \brief A host vector whose resize() leaves new numbers unwritten (detail::DefaultInitAllocator). */
template <typename T>
using HostVector = std::vector<T, detail::DefaultInitAllocator<T>>;

} // namespace multigpu
} // namespace pcl
