/** \file launch.cuh
 *  \brief The CUDA half of the launch layer (nvcc-only translation units): block counts for a thread or a
 *  warp per item, a grid-stride parallel-for over [0, n) on a stream, and a scope that makes a device
 *  current and restores the caller's afterwards. The host half is runtime/host_parallel.h. */
#pragma once

#include <cuda_runtime.h>

#include <cstddef>

#include "pcl_multigpu/runtime/cuda_check.cuh"

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief Threads a block of the one-thread-an-item kernels. */
constexpr int kBlock = 128;
/** \brief Threads a block of the one-warp-an-item kernels. */
constexpr int kWarpBlock = 256;

/** \brief Blocks of `block` threads for one thread an item. */
inline unsigned
blocksFor (std::size_t n, int block = kBlock)
{
  return static_cast<unsigned> ((n + static_cast<std::size_t> (block) - 1) / static_cast<std::size_t> (block));
}

/** \brief Blocks of `block` threads for one warp an item. */
inline unsigned
warpBlocksFor (std::size_t n, int block = kWarpBlock)
{
  const std::size_t per_block = static_cast<std::size_t> (block) / 32;
  return static_cast<unsigned> ((n + per_block - 1) / per_block);
}

/** \brief The index of this thread's item in a one-thread-an-item launch. */
__device__ __forceinline__ std::size_t
threadItem ()
{
  return blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
}

/** \brief The index of this warp's item in a one-warp-an-item launch. */
__device__ __forceinline__ std::size_t
warpItem ()
{
  return threadItem () >> 5;
}

template <typename F>
__global__ void
forEachKernel (std::size_t n, F f)
{
  for (std::size_t i = threadItem (); i < n; i += static_cast<std::size_t> (gridDim.x) * blockDim.x) f (i);
}

/** \brief f(i) for every i in [0, n) on the stream: a grid-stride loop of at most `max_blocks` blocks
 *  (f a __device__ lambda or functor taken by value). Checked; does not synchronise. */
template <typename F>
void
parallelFor (cudaStream_t stream, std::size_t n, F f, unsigned max_blocks = 1u << 16)
{
  if (n == 0) return;
  const unsigned blocks = blocksFor (n) < max_blocks ? blocksFor (n) : max_blocks;
  forEachKernel<<<blocks, kBlock, 0, stream>>> (n, f);
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("forEachKernel");
}

/** \brief Makes a device current for a scope and gives the caller's current device back at its end. */
class ScopedDevice
{
public:
  explicit ScopedDevice (int ordinal)
  {
    PCL_MULTIGPU_CUDA_CHECK (cudaGetDevice (&previous_));
    if (ordinal != previous_) PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (ordinal));
  }
  ~ScopedDevice () { (void) cudaSetDevice (previous_); }
  ScopedDevice (const ScopedDevice&) = delete;
  ScopedDevice& operator= (const ScopedDevice&) = delete;

private:
  int previous_ = 0;
};

} // namespace detail
} // namespace multigpu
} // namespace pcl
