/** \file buffer.h
 *  \brief Move-only memory owned by one device: device memory (cudaMalloc) or host memory for the CPU
 *  backend, and pinned host staging memory. */
#pragma once

#include <cstddef>
#include <utility>

#include "pcl_multigpu/runtime/device.h"

namespace pcl {
namespace multigpu {
namespace detail {
/** \brief Allocate bytes on a device (64-byte aligned host memory for the CPU backend). */
void* allocate (const Device& device, std::size_t bytes);
/** \brief Release memory from allocate() (never throws). */
void deallocate (const Device& device, void* ptr) noexcept;
/** \brief Pinned host memory where CUDA is present, plain aligned host memory otherwise. */
void* allocatePinned (std::size_t bytes, bool cuda);
/** \brief Release memory from allocatePinned() (never throws). */
void deallocatePinned (void* ptr, bool cuda) noexcept;
} // namespace detail

/** \brief An array of T in one device's memory. Move-only RAII; never managed memory.
 *
 *  Contents are uninitialized after construction and after reserve(); kernels take the raw pointer. */
template <typename T>
class DeviceBuffer
{
public:
  /** \brief An empty buffer on no memory. */
  DeviceBuffer () = default;
  /** \brief Allocate n elements on the device. */
  DeviceBuffer (const Device& device, std::size_t n) : device_ (device) { reserve (n); }
  DeviceBuffer (const DeviceBuffer&) = delete;
  DeviceBuffer& operator= (const DeviceBuffer&) = delete;
  DeviceBuffer (DeviceBuffer&& o) noexcept { swap (o); }
  DeviceBuffer& operator= (DeviceBuffer&& o) noexcept
  {
    if (this != &o) {
      release ();
      swap (o);
    }
    return *this;
  }
  ~DeviceBuffer () { release (); }

  /** \brief Make room for at least n elements (the old contents are lost if it reallocates); size() becomes n. */
  void
  reserve (std::size_t n)
  {
    if (n > capacity_) {
      release ();
      ptr_ = static_cast<T*> (detail::allocate (device_, n * sizeof (T)));
      capacity_ = n;
    }
    size_ = n;
  }
  /** \brief Bind an empty buffer to a device, then reserve n. */
  void
  reserve (const Device& device, std::size_t n)
  {
    if (device != device_) {
      release ();
      device_ = device;
    }
    reserve (n);
  }
  /** \brief Free the memory. */
  void
  release () noexcept
  {
    if (ptr_) detail::deallocate (device_, ptr_);
    ptr_ = nullptr;
    size_ = capacity_ = 0;
  }

  T* data () { return ptr_; }
  const T* data () const { return ptr_; }
  std::size_t size () const { return size_; }
  std::size_t bytes () const { return size_ * sizeof (T); }
  bool empty () const { return size_ == 0; }
  const Device& device () const { return device_; }

private:
  void
  swap (DeviceBuffer& o) noexcept
  {
    std::swap (device_, o.device_);
    std::swap (ptr_, o.ptr_);
    std::swap (size_, o.size_);
    std::swap (capacity_, o.capacity_);
  }

  Device device_;
  T* ptr_ = nullptr;
  std::size_t size_ = 0;
  std::size_t capacity_ = 0;
};

/** \brief Host memory for staging transfers: pinned (cudaMallocHost) when made for CUDA. Move-only. */
template <typename T>
class PinnedBuffer
{
public:
  PinnedBuffer () = default;
  /** \brief n elements, pinned when cuda is true. */
  PinnedBuffer (std::size_t n, bool cuda) : cuda_ (cuda) { reserve (n); }
  PinnedBuffer (const PinnedBuffer&) = delete;
  PinnedBuffer& operator= (const PinnedBuffer&) = delete;
  PinnedBuffer (PinnedBuffer&& o) noexcept { swap (o); }
  PinnedBuffer& operator= (PinnedBuffer&& o) noexcept
  {
    if (this != &o) {
      release ();
      swap (o);
    }
    return *this;
  }
  ~PinnedBuffer () { release (); }

  /** \brief At least n elements (contents lost on reallocation). */
  void
  reserve (std::size_t n)
  {
    if (n > capacity_) {
      release ();
      ptr_ = static_cast<T*> (detail::allocatePinned (n * sizeof (T), cuda_));
      capacity_ = n;
    }
    size_ = n;
  }
  void
  release () noexcept
  {
    if (ptr_) detail::deallocatePinned (ptr_, cuda_);
    ptr_ = nullptr;
    size_ = capacity_ = 0;
  }
  T* data () { return ptr_; }
  const T* data () const { return ptr_; }
  std::size_t size () const { return size_; }

private:
  void
  swap (PinnedBuffer& o) noexcept
  {
    std::swap (cuda_, o.cuda_);
    std::swap (ptr_, o.ptr_);
    std::swap (size_, o.size_);
    std::swap (capacity_, o.capacity_);
  }
  bool cuda_ = false;
  T* ptr_ = nullptr;
  std::size_t size_ = 0;
  std::size_t capacity_ = 0;
};

} // namespace multigpu
} // namespace pcl
