// The CUDA backend of the Taubin smoother: a thread a point for the passes, reading its row 16 bytes a
// load (bound by L1's throughput: the rows' loads and the neighbours' gathers; the points are in cell
// order, so a point's neighbours are mostly in the same cache lines), or four lanes a point where the rows
// could not be strided; CUB for the halo lists. The arithmetic is gabriel_kernel.h's (taubinUpdate's
// functions), which the CPU backend runs too; SmoothArithmetic::Fast takes 2^x from the SFU instead.
#include <cub/cub.cuh>

#include <algorithm>
#include <string>
#include <type_traits>
#include <vector>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/cuda_check.cuh"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/launch.cuh"
#include "pcl_multigpu/smoothing/smooth_backend.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

constexpr int kSmoothBlock = 256; ///< threads a block of the kernels other than the strided pass
/** \brief Threads a block of the strided pass: a block's points share their SM's L1, and most of a
 *  point's gathers fall in its own block's run (bench/NOTES-smoothing.md); 128 was measured the fastest
 *  of 64 to 1024 (bench/HISTORY.md, smoothing). */
constexpr int kPassBlock = 128;

/** \brief The most entries a row may hold (k <= 127, TaubinSmoother::build): encodeWarpKernel holds four a
 *  lane, and the strided rows' 32-bit starts are sized for 16 pieces a row; encode throws above it. */
constexpr int kMaxRow = 127;

inline unsigned
smoothBlocks (std::size_t n)
{
  return blocksFor (n, kSmoothBlock);
}

/** \brief A group of G lanes' sums reduced by shuffles (xor G / 2, ..., 1: for G = 4, (0 + 2) + (1 + 3),
 *  combine()'s order), and lane 0 writes the point. */
template <int G>
__device__ __forceinline__ void
reduceAndWrite (PassSums s, bool live, int lane, const SmoothPoint& p, float scale, SmoothPoint* out, std::size_t i)
{
#pragma unroll
  for (int o = G / 2; o > 0; o >>= 1) {
    s.x += __shfl_xor_sync (0xffffffffu, s.x, o);
    s.y += __shfl_xor_sync (0xffffffffu, s.y, o);
    s.z += __shfl_xor_sync (0xffffffffu, s.z, o);
    s.w += __shfl_xor_sync (0xffffffffu, s.w, o);
  }
  if (live && !lane) out[i] = updated (p, s, scale);
}

// A thread a point, its strided row read 8 entries (16 bytes) a load (kRowStrided: the pieces of a warp's
// 32 rows interleaved, so that one load of a warp reads 512 consecutive bytes); wide rows an entry a load.
// Entry c is summed into partial sum c % 4 and the partials combined as taubinUpdate does, so the bits
// are the CPU's (SmoothArithmetic::Portable). A neighbour is read through the point's own address plus its 16-bit delta (one wide
// multiply-add, where the 64-bit position took four). At least 1280 / kPassBlock blocks an SM (the
// register bound that keeps the occupancy up).
template <bool Fast>
__global__ void __launch_bounds__ (kPassBlock, 1280 / kPassBlock)
passRowsKernel (const SmoothPoint* __restrict__ in, SmoothPoint* __restrict__ out, std::size_t begin, std::size_t n,
                const RowHeader* __restrict__ hdr, const std::int16_t* __restrict__ n16, const std::int32_t* __restrict__ n32,
                float scale, float neg_k)
{
  const std::size_t t = threadItem ();
  if (t >= n) return;
  const RowHeader h = hdr[t];
  const std::size_t i = begin + t;
  const SmoothPoint* at = in + i; // the point, and its narrow row's base
  const SmoothPoint p = *at;
  PassSums sums[4];
  const int count = h.count;
  if (h.kind == kRowWide) {
    // Unrolled so that every index into sums is a constant (a computed index puts them in local memory).
    for (int c0 = 0; c0 < count; c0 += 4)
#pragma unroll
      for (int a = 0; a < 4; ++a)
        if (c0 + a < count) addShare<Fast> (sums[a], p, in[n32[h.start + c0 + a]], neg_k);
  } else {
    // kRowStrided: start counts pieces, piece b 32 pieces after piece b - 1.
    const uint4* row = reinterpret_cast<const uint4*> (n16) + h.start;
    const int step = 32;
    // The 16-bit entries of a 32-bit word, sign-extended (little-endian: entry 2m is the low half).
    auto lo = [] (unsigned w) { return static_cast<int> (static_cast<std::int16_t> (w & 0xffffu)); };
    auto hi = [] (unsigned w) { return static_cast<int> (w) >> 16; };
    for (int c0 = 0; c0 < count; c0 += 8, row += step) {
      const uint4 v = *row;
      const unsigned words[4] = {v.x, v.y, v.z, v.w};
#pragma unroll
      for (int e = 0; e < 8; ++e)
        if (c0 + e < count) addShare<Fast> (sums[e % 4], p, at[(e & 1) ? hi (words[e / 2]) : lo (words[e / 2])], neg_k);
    }
  }
  out[i] = updated (p, combine (sums), scale);
}

// Four lanes a point, on rows in entry order (the layout where the rows could not be strided): lane l
// sums entries l, l + 4, ... (partial sum c % 4), reduced by shuffles in combine()'s order: the same bits
// as passRowsKernel and the CPU.
template <bool Fast>
__global__ void __launch_bounds__ (kSmoothBlock)
passLanesKernel (const SmoothPoint* __restrict__ in, SmoothPoint* __restrict__ out, std::size_t begin, std::size_t n,
                 const RowHeader* __restrict__ hdr, const std::int16_t* __restrict__ n16, const std::int32_t* __restrict__ n32,
                 float scale, float neg_k)
{
  const std::size_t g = threadItem ();
  const std::size_t t = g / 4;
  const int lane = static_cast<int> (threadIdx.x % 4);
  const bool live = t < n; // the whole group, or none of it: every lane reaches the shuffles
  const RowHeader h = live ? hdr[t] : RowHeader{0u, 0, 0};
  const std::size_t i = begin + t;
  const SmoothPoint p = live ? in[i] : SmoothPoint{0.f, 0.f, 0.f, 0.f};
  PassSums sums;
#pragma unroll 4
  for (int c = lane; c < h.count; c += 4) {
    const std::size_t j = h.kind == kRowWide ? static_cast<std::size_t> (n32[h.start + c])
                                 : static_cast<std::size_t> (static_cast<std::int64_t> (i) + n16[h.start + c]);
    addShare<Fast> (sums, p, in[j], neg_k);
  }
  reduceAndWrite<4> (sums, live, lane, p, scale, out, i);
}

/** \brief Where encode writes entry j (SmoothDevice::encode): j itself, or its place in a device's local
 *  array (own points [lo, hi) first, then the ascending halo); and row r's point. */
struct RowPlaces
{
  std::int64_t lo = 0, hi = 0;
  const std::uint32_t* halo = nullptr;
  std::size_t halo_n = 0;
  bool local = false;

  __device__ std::int64_t
  of (std::int32_t j) const
  {
    if (!local) return j;
    if (j >= lo && j < hi) return j - lo;
    std::size_t a = 0, b = halo_n; // lower_bound
    const std::uint32_t v = static_cast<std::uint32_t> (j);
    while (a < b) {
      const std::size_t m = (a + b) / 2;
      if (halo[m] < v) a = m + 1;
      else b = m;
    }
    return hi - lo + static_cast<std::int64_t> (a);
  }
  __device__ std::int64_t point (std::size_t r) const { return static_cast<std::int64_t> (r) + (local ? 0 : lo); }
};

// The rows' kinds and their room: a narrow row takes its count rounded up to `pad` entries (8: whole
// pieces, the strided layout; 1: packed). *longest: set to 1 where a row holds more than kMaxRow entries.
__global__ void
rowKindKernel (const std::int64_t* offsets, const std::int32_t* nbr, RowPlaces places, std::size_t rows, std::uint32_t pad,
               std::uint32_t* cn, std::uint32_t* cw, std::uint32_t* longest)
{
  const std::size_t r = threadItem ();
  if (r >= rows) return;
  const std::int64_t i = places.point (r);
  bool wide = false;
  for (std::int64_t e = offsets[r]; e < offsets[r + 1]; ++e) {
    const std::int64_t d = places.of (nbr[e]) - i;
    wide = wide || d > kMaxDelta16 || d < -kMaxDelta16;
  }
  const std::uint32_t c = static_cast<std::uint32_t> (offsets[r + 1] - offsets[r]);
  if (c > static_cast<std::uint32_t> (kMaxRow)) *longest = 1u;
  cn[r] = wide ? 0u : (c + pad - 1) / pad * pad;
  cw[r] = wide ? c : 0u;
}

// kStrided: the pieces a warp's 32 rows take (32 times the most pieces of 8 entries any of its narrow rows
// needs; cn holds the rows' counts rounded up to 8, 0 for wide rows).
__global__ void
groupRoomKernel (const std::uint32_t* cn, std::size_t rows, std::uint32_t* gp)
{
  const std::size_t g = threadItem ();
  if (g * 32 >= rows) return;
  std::uint32_t most = 0;
  for (std::size_t r = g * 32; r < rows && r < g * 32 + 32; ++r) most = cn[r] > most ? cn[r] : most;
  gp[g] = most / 8 * 32;
}

// kStrided: each narrow row's first piece, lane r % 32 of its warp's group (gs: the groups' first pieces).
__global__ void
stridedStartKernel (const std::uint32_t* gs, const std::uint32_t* cw, std::size_t rows, std::uint32_t* sn)
{
  const std::size_t r = threadItem ();
  if (r < rows) sn[r] = cw[r] ? 0u : gs[r / 32] + static_cast<std::uint32_t> (r % 32);
}

// The rows sorted by position and written in their layout, a warp a row: lane l holds entries l, l + 32,
// l + 64, l + 96 (rows hold at most 127), each entry's place is the number of the row's entries below it
// (the entries are distinct points), counted over shuffles, and written there once (a thread-a-row
// insertion sort shifts ~c^2/4 entries of global memory a row).
__global__ void
encodeWarpKernel (const std::int64_t* offsets, const std::int32_t* nbr, RowPlaces places, std::size_t rows, const std::uint32_t* cw,
                  const std::uint32_t* sn, const std::uint32_t* sw, std::uint16_t narrow, RowHeader* hdr, std::int16_t* n16,
                  std::int32_t* n32)
{
  const std::size_t r = warpItem ();
  const int lane = static_cast<int> (threadIdx.x & 31);
  if (r >= rows) return; // the whole warp
  const std::int64_t i = places.point (r);
  const bool wide = cw[r] > 0;
  const std::int64_t b = offsets[r];
  const int c = static_cast<int> (offsets[r + 1] - b);
  const RowHeader h{wide ? sw[r] : sn[r], static_cast<std::uint16_t> (c), wide ? kRowWide : narrow};
  if (lane == 0) hdr[r] = h;
  const int slots = (c + 31) / 32; // the same in every lane
  std::int32_t v[4];
  int rank[4] = {0, 0, 0, 0};
#pragma unroll
  for (int a = 0; a < 4; ++a) v[a] = lane + 32 * a < c ? nbr[b + lane + 32 * a] : 0x7fffffff;
  for (int a2 = 0; a2 < slots; ++a2)
    for (int src = 0; src < 32; ++src) {
      const std::int32_t o = __shfl_sync (0xffffffffu, v[a2 & 3], src);
#pragma unroll
      for (int a = 0; a < 4; ++a) rank[a] += o < v[a] ? 1 : 0;
    }
#pragma unroll
  for (int a = 0; a < 4; ++a) {
    if (lane + 32 * a >= c) continue;
    const std::int64_t j = places.of (v[a]); // ranked by sorted position, written renumbered
    if (wide) n32[h.start + rank[a]] = static_cast<std::int32_t> (j);
    else n16[narrowSlot (h, rank[a])] = static_cast<std::int16_t> (j - i);
  }
}

__global__ void
gatherKernel (const SmoothPoint* __restrict__ src, const std::uint32_t* __restrict__ idx, std::size_t n, SmoothPoint* __restrict__ dst)
{
  const std::size_t t = threadItem ();
  if (t < n) dst[t] = src[idx[t]];
}

__global__ void
unpermuteKernel (const SmoothPoint* __restrict__ in, const std::uint32_t* __restrict__ where, std::size_t n, SmoothPoint* __restrict__ out)
{
  const std::size_t i = threadItem ();
  if (i >= n) return;
  const std::uint32_t w = where[i];
  if (w == ~std::uint32_t (0)) {
    const float nan = __int_as_float (-1);
    out[i] = SmoothPoint{nan, nan, nan, nan};
  } else
    out[i] = in[w];
}

__global__ void
scatterKernel (const SmoothPoint* __restrict__ src, const std::uint32_t* __restrict__ idx, std::size_t n, SmoothPoint* __restrict__ dst)
{
  const std::size_t t = threadItem ();
  if (t < n) dst[idx[t]] = src[t];
}

__global__ void
outsideKernel (const std::int32_t* nbr, std::size_t m, std::uint32_t begin, std::uint32_t end, std::uint32_t* keys, char* flags)
{
  const std::size_t e = threadItem ();
  if (e >= m) return;
  const std::uint32_t p = static_cast<std::uint32_t> (nbr[e]);
  keys[e] = p;
  flags[e] = (p < begin || p >= end) ? 1 : 0;
}

class CudaSmoothDevice : public SmoothDevice
{
public:
  CudaSmoothDevice (const DevicePool& pool, std::size_t i, SmoothRowLayout layout, SmoothArithmetic arithmetic)
  : device_ (pool.device (i)), stream_ (static_cast<cudaStream_t> (pool.stream (i))), requested_ (layout), arithmetic_ (arithmetic)
  {
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (device_.ordinal));
    for (cudaEvent_t& e : events_) PCL_MULTIGPU_CUDA_CHECK (cudaEventCreate (&e));
  }
  ~CudaSmoothDevice () override
  {
    for (cudaEvent_t e : events_) cudaEventDestroy (e);
  }

  void
  pass (const SmoothPoint* in, SmoothPoint* out, std::size_t begin, std::size_t end, const RowHeader* hdr, const std::int16_t* n16,
        const std::int32_t* n32, float scale, float inv_sigma2) override
  {
    const std::size_t n = end - begin;
    if (!n) return;
    const float neg_k = weightScale (inv_sigma2);
    auto launch = [&] (auto fast) {
      constexpr bool F = decltype (fast)::value;
      if (layout_ == kStrided)
        passRowsKernel<F><<<blocksFor (n, kPassBlock), kPassBlock, 0, stream_>>> (in, out, begin, n, hdr, n16, n32, scale, neg_k);
      else
        passLanesKernel<F><<<smoothBlocks (n * 4), kSmoothBlock, 0, stream_>>> (in, out, begin, n, hdr, n16, n32, scale, neg_k);
    };
    if (arithmetic_ == SmoothArithmetic::Fast) launch (std::true_type ());
    else launch (std::false_type ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("passKernel");
  }

  void
  encode (const std::int64_t* offsets, const std::int32_t* nbr, std::size_t begin, std::size_t rows, DeviceBuffer<RowHeader>& hdr,
          DeviceBuffer<std::int16_t>& n16, DeviceBuffer<std::int32_t>& n32, const LocalRows* local) override
  {
    RowPlaces places;
    places.lo = static_cast<std::int64_t> (begin);
    places.hi = static_cast<std::int64_t> (begin + rows);
    if (local) {
      places.local = true;
      places.halo = local->halo;
      places.halo_n = local->halo_n;
    }
    hdr.reserve (device_, rows);
    if (!rows) {
      n16.reserve (device_, 0);
      n32.reserve (device_, 0);
      return;
    }
    // The narrow rows strided by warps (padded to whole pieces of 8 entries), unless asked for packed rows
    // or the 32-bit starts could not count the pieces (at most 16 a row: 127 entries).
    layout_ = requested_ == SmoothRowLayout::Automatic && 16 * static_cast<std::uint64_t> (rows + 31) < (std::uint64_t (1) << 32) ? kStrided : kPacked;
    DeviceBuffer<std::uint32_t> cn (device_, rows), cw (device_, rows), sn (device_, rows), sw (device_, rows);
    const std::uint32_t pad = layout_ == kStrided ? 8u : 1u;
    DeviceBuffer<std::uint32_t> longest (device_, 1);
    PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (longest.data (), 0, sizeof (std::uint32_t), stream_));
    rowKindKernel<<<smoothBlocks (rows), kSmoothBlock, 0, stream_>>> (offsets, nbr, places, rows, pad, cn.data (), cw.data (), longest.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("rowKindKernel");
    std::uint32_t too_long = 0;
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&too_long, longest.data (), sizeof (std::uint32_t), cudaMemcpyDeviceToHost, stream_));
    sync ();
    if (too_long)
      throw InvalidArgument ("pcl_multigpu: the smoothing's neighbour rows hold at most " + std::to_string (kMaxRow) + " entries");
    const int ri = static_cast<int> (rows);
    const std::size_t groups = (rows + 31) / 32; // kStrided's
    std::size_t temp = 0, temp_groups = 0;
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (nullptr, temp, cn.data (), sn.data (), ri, stream_));
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (nullptr, temp_groups, cn.data (), sn.data (), static_cast<int> (groups), stream_));
    temp = std::max (temp, temp_groups);
    DeviceBuffer<char> scratch (device_, std::max<std::size_t> (temp, 1));
    std::uint32_t last[4] = {0, 0, 0, 0};
    std::size_t n16_size = 0;
    if (layout_ == kStrided) {
      // The groups' room (pieces), their first pieces, then each narrow row's.
      DeviceBuffer<std::uint32_t> gp (device_, groups), gs (device_, groups);
      groupRoomKernel<<<smoothBlocks (groups), kSmoothBlock, 0, stream_>>> (cn.data (), rows, gp.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("groupRoomKernel");
      PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (scratch.data (), temp, gp.data (), gs.data (), static_cast<int> (groups), stream_));
      stridedStartKernel<<<smoothBlocks (rows), kSmoothBlock, 0, stream_>>> (gs.data (), cw.data (), rows, sn.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("stridedStartKernel");
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&last[0], gs.data () + groups - 1, 4, cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&last[1], gp.data () + groups - 1, 4, cudaMemcpyDeviceToHost, stream_));
      sync ();
      n16_size = 8 * (static_cast<std::size_t> (last[0]) + last[1]);
    } else
      PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (scratch.data (), temp, cn.data (), sn.data (), ri, stream_));
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (scratch.data (), temp, cw.data (), sw.data (), ri, stream_));
    if (layout_ != kStrided) {
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&last[0], sn.data () + rows - 1, 4, cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&last[1], cn.data () + rows - 1, 4, cudaMemcpyDeviceToHost, stream_));
    }
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&last[2], sw.data () + rows - 1, 4, cudaMemcpyDeviceToHost, stream_));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&last[3], cw.data () + rows - 1, 4, cudaMemcpyDeviceToHost, stream_));
    sync ();
    if (layout_ != kStrided) n16_size = static_cast<std::size_t> (last[0]) + last[1];
    n16.reserve (device_, n16_size);
    n32.reserve (device_, static_cast<std::size_t> (last[2]) + last[3]);
    if (layout_ != kPacked && n16.size ()) // the padding defined (the row-load kernels load it, never use it)
      PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (n16.data (), 0, n16.size () * sizeof (std::int16_t), stream_));
    const std::uint16_t narrow = layout_ == kStrided ? kRowStrided : kRowNarrow;
    encodeWarpKernel<<<warpBlocksFor (rows, kSmoothBlock), kSmoothBlock, 0, stream_>>> (offsets, nbr, places, rows, cw.data (), sn.data (),
                                                                                        sw.data (), narrow, hdr.data (), n16.data (), n32.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("encodeKernel");
    sync ();
  }

  void
  gather (const SmoothPoint* src, const std::uint32_t* idx, std::size_t n, SmoothPoint* dst) override
  {
    if (!n) return;
    gatherKernel<<<smoothBlocks (n), kSmoothBlock, 0, stream_>>> (src, idx, n, dst);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("gatherKernel");
  }

  void
  unpermute (const SmoothPoint* in, const std::uint32_t* where, std::size_t n, SmoothPoint* out) override
  {
    if (!n) return;
    unpermuteKernel<<<smoothBlocks (n), kSmoothBlock, 0, stream_>>> (in, where, n, out);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("unpermuteKernel");
  }

  void
  scatter (const SmoothPoint* src, const std::uint32_t* idx, std::size_t n, SmoothPoint* dst) override
  {
    if (!n) return;
    scatterKernel<<<smoothBlocks (n), kSmoothBlock, 0, stream_>>> (src, idx, n, dst);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("scatterKernel");
  }

  void
  copy (void* dst, const void* src, std::size_t bytes) override
  {
    if (bytes) PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (dst, src, bytes, cudaMemcpyDefault, stream_));
  }

  void sync () override { PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream_)); }

  void
  halo (const std::int32_t* nbr, std::size_t m, std::size_t begin, std::size_t end, std::vector<std::uint32_t>& out) override
  {
    out.clear ();
    // CUB counts items in int: take the edges in chunks, keep each chunk's distinct outside entries.
    const std::size_t chunk = std::size_t (1) << 30;
    if (m > chunk) {
      std::vector<std::uint32_t> all, part;
      for (std::size_t c0 = 0; c0 < m; c0 += chunk) {
        halo (nbr + c0, std::min (chunk, m - c0), begin, end, part);
        all.insert (all.end (), part.begin (), part.end ());
      }
      std::sort (all.begin (), all.end ());
      all.erase (std::unique (all.begin (), all.end ()), all.end ());
      out.swap (all);
      return;
    }
    if (!m) return;
    DeviceBuffer<std::uint32_t> keys (device_, m), sel (device_, m), sorted (device_, m);
    DeviceBuffer<char> flags (device_, m);
    DeviceBuffer<int> count (device_, 1);
    outsideKernel<<<smoothBlocks (m), kSmoothBlock, 0, stream_>>> (nbr, m, static_cast<std::uint32_t> (begin),
                                                                   static_cast<std::uint32_t> (end), keys.data (), flags.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("outsideKernel");
    const int mi = static_cast<int> (m);
    std::size_t t1 = 0, t2 = 0, t3 = 0;
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceSelect::Flagged (nullptr, t1, keys.data (), flags.data (), sel.data (), count.data (), mi, stream_));
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRadixSort::SortKeys (nullptr, t2, sel.data (), sorted.data (), mi, 0, 32, stream_));
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceSelect::Unique (nullptr, t3, sorted.data (), keys.data (), count.data (), mi, stream_));
    DeviceBuffer<char> temp (device_, std::max ({t1, t2, t3, std::size_t (1)}));
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceSelect::Flagged (temp.data (), t1, keys.data (), flags.data (), sel.data (), count.data (), mi, stream_));
    int selected = 0;
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&selected, count.data (), sizeof (int), cudaMemcpyDeviceToHost, stream_));
    sync ();
    if (!selected) return;
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRadixSort::SortKeys (temp.data (), t2, sel.data (), sorted.data (), selected, 0, 32, stream_));
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceSelect::Unique (temp.data (), t3, sorted.data (), keys.data (), count.data (), selected, stream_));
    int unique = 0;
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&unique, count.data (), sizeof (int), cudaMemcpyDeviceToHost, stream_));
    sync ();
    out.resize (static_cast<std::size_t> (unique));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out.data (), keys.data (), out.size () * sizeof (std::uint32_t), cudaMemcpyDeviceToHost, stream_));
    sync ();
  }

  void mark (int slot) override { PCL_MULTIGPU_CUDA_CHECK (cudaEventRecord (events_[slot & 7], stream_)); }

  double
  elapsed (int from, int to) override
  {
    float ms = 0.f;
    PCL_MULTIGPU_CUDA_CHECK (cudaEventElapsedTime (&ms, events_[from & 7], events_[to & 7]));
    return ms;
  }

private:
  Device device_;
  cudaStream_t stream_;
  cudaEvent_t events_[8] = {};
  SmoothRowLayout requested_ = SmoothRowLayout::Automatic;
  SmoothArithmetic arithmetic_ = SmoothArithmetic::Fast;
  /// How encode laid the narrow rows out: in entry order (passLanesKernel), or strided by warps in pieces
  /// of 8 entries (kRowStrided, passRowsKernel).
  enum Layout { kPacked, kStrided } layout_ = kPacked;
};

} // namespace

std::unique_ptr<SmoothDevice>
makeCudaSmoothDevice (const DevicePool& pool, std::size_t i, SmoothRowLayout layout, SmoothArithmetic arithmetic)
{
  return std::make_unique<CudaSmoothDevice> (pool, i, layout, arithmetic);
}

bool
smoothPeerCopy (const DevicePool& pool, std::size_t a, std::size_t b)
{
  const Device& da = pool.device (a);
  const Device& db = pool.device (b);
  if (!da.isCuda () && !db.isCuda ()) return true;
  if (!da.isCuda () || !db.isCuda ()) return false;
  if (da.ordinal == db.ordinal) return true;
  int ab = 0, ba = 0;
  PCL_MULTIGPU_CUDA_CHECK (cudaDeviceCanAccessPeer (&ab, da.ordinal, db.ordinal));
  PCL_MULTIGPU_CUDA_CHECK (cudaDeviceCanAccessPeer (&ba, db.ordinal, da.ordinal));
  if (!ab || !ba) return false;
  int current = 0;
  PCL_MULTIGPU_CUDA_CHECK (cudaGetDevice (&current));
  for (int pass = 0; pass < 2; ++pass) {
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (pass ? db.ordinal : da.ordinal));
    const cudaError_t e = cudaDeviceEnablePeerAccess (pass ? da.ordinal : db.ordinal, 0);
    if (e != cudaSuccess && e != cudaErrorPeerAccessAlreadyEnabled) {
      (void) cudaGetLastError ();
      cudaSetDevice (current);
      return false;
    }
    (void) cudaGetLastError ();
  }
  PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (current));
  return true;
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
