/** \file staging.h
 *  \brief copyStaged(): host <-> device copies at the link's pinned speed from and into pageable memory.
 *
 *  A copy from pageable host memory runs through the driver's own small staging buffer at about 5 GB/s
 *  (Query1's 660 MB took 129 ms on an H100's PCIe 5 link, which moves 40+ GB/s from pinned memory). The
 *  engine's inputs and outputs are the user's vectors (PCL clouds, result arrays), pageable. copyStaged()
 *  moves such a copy in chunks through four pinned buffers: the host threads copy chunks into (or out
 *  of) pinned buffers while the DMA engine moves the ones before (or after), so the copy runs at about
 *  the slower of the two (bench/staging). Pinned or device memory on both sides, or a small copy, is one cudaMemcpyAsync. */
#pragma once

#include <cstddef>

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief Copies of fewer bytes than this go straight to cudaMemcpyAsync (the staging would not pay). */
constexpr std::size_t kStagedMinBytes = std::size_t (4) << 20;
/** \brief Bytes a staging chunk (each of a lease's four pinned buffers). */
constexpr std::size_t kStagingChunkBytes = std::size_t (8) << 20;
/** \brief Bytes a host thread copies at a time. 8 MB chunks of 256 KB pieces, pipelined, moved 360 MB in
 *  8.8 ms up and 8.2 ms down on an H100's host (16 threads), where the link takes 7.9 / 7.7 ms from pinned
 *  memory and the plain copy from pageable memory 53.7 / 35.1 ms (bench/staging, bench/RESULTS.md). */
constexpr std::size_t kStagingPieceBytes = std::size_t (256) << 10;

/** \brief Copy `bytes` from src to dst (device memory on one side, any host memory on the other, or
 *  both on the device) on `stream`, a stream of the calling thread's current device, after the work
 *  already queued on it; returns when dst holds the bytes (src may then be reused). Staged through pinned
 *  chunks when the host side is pageable and the copy is large; the chunks' host copies run on the
 *  host's OpenMP threads (inside a parallel region, as tasks of its team, in turns). Throws DeviceError. */
void copyStaged (void* dst, const void* src, std::size_t bytes, void* stream);

/** \brief copyStaged() with another chunk size and host piece size (bytes), pipelined (one parallel
 *  region, thread 0 issuing the DMAs) or in turns (two buffers, a synchronize between chunks), for
 *  bench/staging's sweep (the free staging sets are kept per size). */
void copyStagedWith (void* dst, const void* src, std::size_t bytes, void* stream, std::size_t chunk_bytes, std::size_t piece_bytes,
                     bool pipelined);

} // namespace detail
} // namespace multigpu
} // namespace pcl
