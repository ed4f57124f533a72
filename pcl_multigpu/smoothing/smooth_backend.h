/** \file smooth_backend.h
 *  \brief Internal: what the Taubin smoother asks of one logical device. Every call but halo() and
 *  elapsed() is asynchronous on the device's stream (immediate on the CPU); sync() waits. Pointers are
 *  in this device's memory unless said otherwise. Implementations: smooth_cpu.cpp, smooth_cuda.cu. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <vector>

#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/smoothing/gabriel_kernel.h"

namespace pcl {
namespace multigpu {
namespace detail {

class SmoothDevice
{
public:
  virtual ~SmoothDevice () = default;
  /** \brief out[i] = taubinUpdate(in, i) for i in [begin, end) (positions into the full arrays; row i of
   *  the lists is header i - begin). */
  virtual void pass (const SmoothPoint* in, SmoothPoint* out, std::size_t begin, std::size_t end, const RowHeader* hdr,
                     const std::int16_t* n16, const std::int32_t* n32, float scale, float inv_sigma2) = 0;
  /** \brief Compress the CSR rows of points [begin, begin + rows) (offsets from 0, neighbours as sorted
   *  positions) into headers and 16-/32-bit lists (see RowHeader), each row in ascending sorted position;
   *  blocking. The entries are written as positions into one of two arrays:
   *  - the whole array (local null): entry j is j, row r is point begin + r;
   *  - a device's local array (local: LocalRows): its own points [begin, begin + rows) first, then its
   *    halo, the sorted positions local->halo[0, local->halo_n) (this device's memory), ascending. Entry
   *    j is j - begin for an own point, rows + (j's place in the halo) otherwise (every entry outside the
   *    own range is in the halo); row r is local point r. The order within a row is still by sorted
   *    position, so a pass sums the neighbours in the same order either way. */
  struct LocalRows
  {
    const std::uint32_t* halo = nullptr;
    std::size_t halo_n = 0;
  };
  virtual void encode (const std::int64_t* offsets, const std::int32_t* nbr, std::size_t begin, std::size_t rows,
                       DeviceBuffer<RowHeader>& hdr, DeviceBuffer<std::int16_t>& n16, DeviceBuffer<std::int32_t>& n32,
                       const LocalRows* local = nullptr) = 0;
  /** \brief The points back in input order: out[i] = in[where[i]] for i < n, NaN (so w != 0) where
   *  where[i] is ~0 (an invalid point); `where` as DeviceGrid::positions(). */
  virtual void unpermute (const SmoothPoint* in, const std::uint32_t* where, std::size_t n, SmoothPoint* out) = 0;
  /** \brief dst[t] = src[idx[t]], t < n. */
  virtual void gather (const SmoothPoint* src, const std::uint32_t* idx, std::size_t n, SmoothPoint* dst) = 0;
  /** \brief dst[idx[t]] = src[t], t < n. */
  virtual void scatter (const SmoothPoint* src, const std::uint32_t* idx, std::size_t n, SmoothPoint* dst) = 0;
  /** \brief Copy bytes; either side may be this device, another device (peer, or the same GPU) or
   *  pinned host memory. */
  virtual void copy (void* dst, const void* src, std::size_t bytes) = 0;
  /** \brief Wait for everything issued. */
  virtual void sync () = 0;
  /** \brief The sorted distinct entries of nbr[0, m) outside [begin, end), into host memory (blocking). */
  virtual void halo (const std::int32_t* nbr, std::size_t m, std::size_t begin, std::size_t end, std::vector<std::uint32_t>& out) = 0;
  /** \brief Record time mark `slot` (0..7) on the stream. */
  virtual void mark (int slot) = 0;
  /** \brief Milliseconds between two marks (after sync()). */
  virtual double elapsed (int from, int to) = 0;
};

std::unique_ptr<SmoothDevice> makeCpuSmoothDevice (const DevicePool& pool, std::size_t i);
/** \brief layout: how encode lays out the narrow rows (the same bits every way). Throws InvalidArgument in
 *  a CPU-only build. arithmetic: the weights' 2^x (the CPU backend always computes Portable). */
std::unique_ptr<SmoothDevice> makeCudaSmoothDevice (const DevicePool& pool, std::size_t i,
                                                    SmoothRowLayout layout = SmoothRowLayout::Automatic,
                                                    SmoothArithmetic arithmetic = SmoothArithmetic::Fast);
/** \brief Whether logical devices a and b can copy to each other directly: always on the CPU (host
 *  memory); on CUDA when they are the same GPU or have peer access (enabled by this call, both ways).
 *  Otherwise the exchange is staged through pinned host memory. */
bool smoothPeerCopy (const DevicePool& pool, std::size_t a, std::size_t b);

} // namespace detail
} // namespace multigpu
} // namespace pcl
