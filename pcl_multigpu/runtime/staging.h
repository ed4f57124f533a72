/** \file staging.h
 *  \brief copyStaged(): host <-> device copies at the link's pinned speed from and into pageable memory.
 *
 *  A copy from pageable host memory runs through the driver's own small staging buffer at about 5 GB/s
 *  (Query1's 660 MB took 129 ms on an H100's PCIe 5 link, which moves 40+ GB/s from pinned memory). The
 *  engine's inputs and outputs are the user's vectors (PCL clouds, result arrays), pageable. copyStaged()
 *  moves such a copy in chunks through two pinned buffers: the host threads copy one chunk into (or out
 *  of) a pinned buffer while the DMA engine moves the other, so the copy runs at about the slower of the
 *  two. Pinned or device memory on both sides, or a small copy, is one cudaMemcpyAsync. */
#pragma once

#include <cstddef>

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief Copies of fewer bytes than this go straight to cudaMemcpyAsync (the staging would not pay). */
constexpr std::size_t kStagedMinBytes = std::size_t (4) << 20;
/** \brief Bytes a staging chunk (each of a lease's two pinned buffers). */
constexpr std::size_t kStagingChunkBytes = std::size_t (16) << 20;

/** \brief Copy `bytes` from src to dst (device memory on one side, any host memory on the other, or
 *  both on the device) on `stream`, a stream of the calling thread's current device, after the work
 *  already queued on it; returns when dst holds the bytes (src may then be reused). Staged through pinned
 *  chunks when the host side is pageable and the copy is large; the chunks' host copies run on the
 *  host's OpenMP threads (inside a parallel region, as tasks of its team). Throws DeviceError. */
void copyStaged (void* dst, const void* src, std::size_t bytes, void* stream);

} // namespace detail
} // namespace multigpu
} // namespace pcl
