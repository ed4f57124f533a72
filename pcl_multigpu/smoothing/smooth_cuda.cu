// The CUDA backend of the Taubin smoother: four lanes a point for the passes, or a thread a point reading
// its row 16 bytes a load (bound by L1's throughput: the rows' loads and the neighbours' gathers; the
// points are in cell order, so a point's neighbours are mostly in the same cache lines), CUB for the halo
// lists.
#include <cub/cub.cuh>

#include <algorithm>
#include <string>
#include <type_traits>
#include <vector>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/cuda_check.cuh"
#include "pcl_multigpu/runtime/env.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/smoothing/smooth_backend.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

constexpr int kSmoothBlock = 256;

/** \brief The most entries a row may hold (k <= 127, TaubinSmoother::build): encodeWarpKernel holds four a
 *  lane, and the strided rows' 32-bit starts are sized for 16 pieces a row; encode throws above it. */
constexpr int kMaxRow = 127;

inline unsigned
smoothBlocks (std::size_t n)
{
  return static_cast<unsigned> ((n + kSmoothBlock - 1) / kSmoothBlock);
}

/** \brief A lane's running sums of a pass: the weighted differences and the weights. */
struct PassSums
{
  float x = 0.f, y = 0.f, z = 0.f, w = 0.f;
};

/** \brief 2^x by the SFU alone (ex2.approx.ftz: a weight under 2^-126, a neighbour more than ~9.3 sigma
 *  away, is 0 rather than subnormal; exp2f's subnormal range costs three more instructions an edge). */
__device__ __forceinline__ float
exp2Ftz (float x)
{
  float r;
  asm ("ex2.approx.ftz.f32 %0, %1;" : "=f"(r) : "f"(x));
  return r;
}

/** \brief Neighbour q's share of p's update: w = 2^(d^2 * neg_k) (every pass kernel but passKernel's expf),
 *  with explicit fused multiply-adds (the build's --fmad=false contracts nothing; __fmaf_rn is never split,
 *  so every kernel that sums through here rounds alike): 12 floating-point instructions an edge where the
 *  separate products and sums, and exp2f's subnormal handling, took 20. */
__device__ __forceinline__ void
addShare (PassSums& s, const SmoothPoint& p, const SmoothPoint& q, float neg_k)
{
  const float dx = q.x - p.x, dy = q.y - p.y, dz = q.z - p.z;
  const float d2 = __fmaf_rn (dz, dz, __fmaf_rn (dy, dy, __fmul_rn (dx, dx)));
  const float w = exp2Ftz (__fmul_rn (d2, neg_k));
  s.x = __fmaf_rn (w, dx, s.x);
  s.y = __fmaf_rn (w, dy, s.y);
  s.z = __fmaf_rn (w, dz, s.z);
  s.w += w;
}

/** \brief The update from the sums (the point unchanged where it has no weight). */
__device__ __forceinline__ SmoothPoint
updated (const SmoothPoint& p, const PassSums& s, float scale)
{
  if (!(s.w > 0.f)) return p;
  const float f = scale / s.w;
  return SmoothPoint{p.x + f * s.x, p.y + f * s.y, p.z + f * s.z, 0.f};
}

/** \brief A group of G lanes' sums reduced by shuffles (xor G / 2, ..., 1), and lane 0 writes the point. */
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

__global__ void __launch_bounds__ (kSmoothBlock)
passKernel (const SmoothPoint* __restrict__ in, SmoothPoint* __restrict__ out, std::size_t begin, std::size_t n,
            const RowHeader* __restrict__ hdr, const std::int16_t* __restrict__ n16, const std::int32_t* __restrict__ n32, float scale,
            float inv_sigma2)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= n) return;
  out[begin + t] = taubinUpdate (in, begin + t, hdr[t], n16, n32, scale, inv_sigma2);
}

// A thread a point, its narrow row read 8 entries (16 bytes) a load: the rows are padded to 8 entries
// and start 16-byte aligned (encode: kAligned8, each row's pieces consecutive, or kStrided, the pieces of a
// warp's 32 rows interleaved, kRowStrided), so one load brings what the scalar kernel gets from 8. S = 4:
// entry c summed into partial sum c % 4, the partials added as (0 + 2) + (1 + 3), the shares by addShare:
// passLanesKernel<4>'s arithmetic, so the same results bit for bit (its partial sums keep the passes within
// the double reference's tolerance, 2e-5 in test_smoothing; with a single running sum, S = 1, as with the
// thread-a-point kernel, the worst coordinate was 2.39e-5 off, run 23). Wide rows: S partial sums the same
// way, an entry a load. A neighbour is read through the point's own address plus its 16-bit delta (one
// wide multiply-add, where the 64-bit position took four). Block threads a block (PCL_MULTIGPU_SMOOTH_BLOCK):
// a block's points share their SM's L1, and 70% of the gathers of a run of 256 points fall in the run
// itself, 8% more in the run before it (bench/NOTES-smoothing.md, counted at 2M points); measured, 128 was
// the fastest (run 25: 64 to 1024 threads, 7.37 / 7.20 / 7.25 / 7.84 / 11.87 ms a pass). At least 1280 /
// Block blocks an SM (48 registers at 64-256 threads, 64 at 512 and 1024; without the bound 64 at 128
// threads, and the pass 6.52 against 6.14 ms, run 26).
// Tried and dropped (run 26, H100, Table 2): the block's run and a halo copied into shared memory first
// (9.00 / 10.17 / 16.00 ms a pass at halos of 256 / 512 / 1024 against 7.19 then), a block's rows taken in
// order of kind and length (7.34), the row's full pieces without the bound test (6.22-6.92: more
// registers), half a piece at a time (6.46), streaming stores (6.13, no gain), the rows and headers read
// without allocating in L1 (8.65: a warp's 32 rows share lines that the next piece's load finds there).
template <int S, int Block>
__global__ void __launch_bounds__ (Block, 1280 / Block)
passRowsKernel (const SmoothPoint* __restrict__ in, SmoothPoint* __restrict__ out, std::size_t begin, std::size_t n,
                const RowHeader* __restrict__ hdr, const std::int16_t* __restrict__ n16, const std::int32_t* __restrict__ n32,
                float scale, float neg_k)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (Block) + threadIdx.x;
  if (t >= n) return;
  const RowHeader h = hdr[t];
  const std::size_t i = begin + t;
  const SmoothPoint* at = in + i; // the point, and its narrow row's base
  const SmoothPoint p = *at;
  PassSums sums[S];
  const int count = h.count;
  if (h.kind == kRowWide) {
    // Entry c into partial c % S as before, unrolled so that every index into sums is a constant: with
    // add (c % S, ...) the partial sums lived in local memory for the whole kernel (run 25's profile:
    // local loads and stores on every entry, narrow rows included).
    for (int c0 = 0; c0 < count; c0 += S)
#pragma unroll
      for (int a = 0; a < S; ++a)
        if (c0 + a < count) addShare (sums[a], p, in[n32[h.start + c0 + a]], neg_k);
  } else {
    const bool strided = h.kind == kRowStrided; // start counts pieces, piece b 32 pieces after piece b - 1
    const uint4* row = strided ? reinterpret_cast<const uint4*> (n16) + h.start : reinterpret_cast<const uint4*> (n16 + h.start);
    const int step = strided ? 32 : 1;
    // The 16-bit entries of a 32-bit word, sign-extended (little-endian: entry 2m is the low half).
    auto lo = [] (unsigned w) { return static_cast<int> (static_cast<std::int16_t> (w & 0xffffu)); };
    auto hi = [] (unsigned w) { return static_cast<int> (w) >> 16; };
    for (int c0 = 0; c0 < count; c0 += 8, row += step) {
      const uint4 v = *row;
      const unsigned words[4] = {v.x, v.y, v.z, v.w};
#pragma unroll
      for (int e = 0; e < 8; ++e)
        if (c0 + e < count) addShare (sums[e % S], p, at[(e & 1) ? hi (words[e / 2]) : lo (words[e / 2])], neg_k);
    }
  }
  PassSums total = sums[0];
  if (S == 4) { // the shuffles' order: (0 + 2) + (1 + 3)
    total.x = (sums[0].x + sums[2].x) + (sums[1].x + sums[3].x);
    total.y = (sums[0].y + sums[2].y) + (sums[1].y + sums[3].y);
    total.z = (sums[0].z + sums[2].z) + (sums[1].z + sums[3].z);
    total.w = (sums[0].w + sums[2].w) + (sums[1].w + sums[3].w);
  }
  out[i] = updated (p, total, scale);
}

// G lanes a point (G = 2, 4, 8 or 16): the lanes of a group read consecutive entries of the
// point's row (coalesced, where one thread a point reads 32 rows 64 bytes apart in each load), gather their
// neighbours and sum their shares, reduced by shuffles within the group. w = 2^(d^2 * neg_k), neg_k =
// -log2(e) / sigma^2 (0: uniform weights, 2^0 = 1 exactly): the same Gaussian as taubinUpdate's expf to
// within rounding, but for weights under 2^-126, which are 0 here (addShare's ex2.approx.ftz): a point
// whose neighbours are all more than ~9.3 sigma away stays where it is, where the CPU's subnormal weights
// would move it (the passes are checked against a double reference; the devices of one backend agree bit
// for bit, the summation order being fixed by the row).
template <int G>
__global__ void __launch_bounds__ (kSmoothBlock)
passLanesKernel (const SmoothPoint* __restrict__ in, SmoothPoint* __restrict__ out, std::size_t begin, std::size_t n,
                 const RowHeader* __restrict__ hdr, const std::int16_t* __restrict__ n16, const std::int32_t* __restrict__ n32,
                 float scale, float neg_k)
{
  const std::size_t g = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  const std::size_t t = g / G;
  const int lane = static_cast<int> (threadIdx.x % G);
  const bool live = t < n; // the whole group, or none of it: every lane reaches the shuffles
  const RowHeader h = live ? hdr[t] : RowHeader{0u, 0, 0};
  const std::size_t i = begin + t;
  const SmoothPoint p = live ? in[i] : SmoothPoint{0.f, 0.f, 0.f, 0.f};
  PassSums sums;
#pragma unroll 4
  for (int c = lane; c < h.count; c += G) {
    const std::size_t j = h.kind == kRowWide ? static_cast<std::size_t> (n32[h.start + c])
                                 : static_cast<std::size_t> (static_cast<std::int64_t> (i) + n16[h.start + c]);
    addShare (sums, p, in[j], neg_k);
  }
  reduceAndWrite<G> (sums, live, lane, p, scale, out, i);
}

// passLanesKernel<4>'s lanes and arithmetic (built to give the same results bit for bit) on interleaved rows
// (kRowInterleaved): lane l of a point's four reads its entries l, l + 4, l + 8, ... four at a time, one
// 8-byte load a piece (rowSlot), where passLanesKernel<4> loads an entry (2 bytes) at a time. Counted,
// not measured (NOTES-smoothing, "Four lanes reading interleaved rows"): the four lanes' gathers touch
// 0.288 cache lines an edge against a thread a point's 0.405; estimated, the rows' loads ~1.0 L1
// wavefront a point against ~4.5 for passLanesKernel<4>.
__global__ void __launch_bounds__ (kSmoothBlock)
passLanesRowsKernel (const SmoothPoint* __restrict__ in, SmoothPoint* __restrict__ out, std::size_t begin, std::size_t n,
                     const RowHeader* __restrict__ hdr, const std::int16_t* __restrict__ n16, const std::int32_t* __restrict__ n32,
                     float scale, float neg_k)
{
  const std::size_t g = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  const std::size_t t = g / 4;
  const int lane = static_cast<int> (threadIdx.x % 4);
  const bool live = t < n; // the whole group, or none of it: every lane reaches the shuffles
  const RowHeader h = live ? hdr[t] : RowHeader{0u, 0, 0};
  const std::size_t i = begin + t;
  const SmoothPoint p = live ? in[i] : SmoothPoint{0.f, 0.f, 0.f, 0.f};
  PassSums sums;
  auto add = [&] (std::size_t j) { addShare (sums, p, in[j], neg_k); };
  if (h.kind == kRowWide) {
    for (int c = lane; c < h.count; c += 4) add (static_cast<std::size_t> (n32[h.start + c]));
  } else {
    const int mine = h.count > lane ? (h.count - lane + 3) / 4 : 0; // this lane's entries
    const uint2* row = reinterpret_cast<const uint2*> (n16 + h.start);
    for (int m0 = 0; m0 < mine; m0 += 4) {
      const uint2 v = row[m0 + lane]; // block m0 / 4, this lane's piece
      const unsigned words[2] = {v.x, v.y};
#pragma unroll
      for (int e = 0; e < 4; ++e)
        if (m0 + e < mine) {
          const std::int16_t d = static_cast<std::int16_t> ((words[e / 2] >> (16 * (e & 1))) & 0xffffu); // little-endian
          add (static_cast<std::size_t> (static_cast<std::int64_t> (i) + d));
        }
    }
  }
  reduceAndWrite<4> (sums, live, lane, p, scale, out, i);
}

template <int G>
void
launchLanes (cudaStream_t stream, const SmoothPoint* in, SmoothPoint* out, std::size_t begin, std::size_t n, const RowHeader* hdr,
             const std::int16_t* n16, const std::int32_t* n32, float scale, float neg_k)
{
  passLanesKernel<G><<<smoothBlocks (n * G), kSmoothBlock, 0, stream>>> (in, out, begin, n, hdr, n16, n32, scale, neg_k);
}

// The rows' kinds and their room: a narrow row takes its count rounded up to `pad` entries (8: 16-byte
// aligned starts for passRowsKernel; 1: packed; 0: interleavedRoom, 8-byte aligned starts, for
// passLanesRowsKernel). *longest: set to 1 where a row holds more than kMaxRow entries.
__global__ void
rowKindKernel (const std::int64_t* offsets, const std::int32_t* nbr, std::size_t begin, std::size_t rows, std::uint32_t pad,
               std::uint32_t* cn, std::uint32_t* cw, std::uint32_t* longest)
{
  const std::size_t r = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (r >= rows) return;
  const std::int64_t i = static_cast<std::int64_t> (begin + r);
  bool wide = false;
  for (std::int64_t e = offsets[r]; e < offsets[r + 1]; ++e) {
    const std::int64_t d = nbr[e] - i;
    wide = wide || d > kMaxDelta16 || d < -kMaxDelta16;
  }
  const std::uint32_t c = static_cast<std::uint32_t> (offsets[r + 1] - offsets[r]);
  if (c > static_cast<std::uint32_t> (kMaxRow)) *longest = 1u;
  cn[r] = wide ? 0u : pad ? (c + pad - 1) / pad * pad : static_cast<std::uint32_t> (interleavedRoom (static_cast<int> (c)));
  cw[r] = wide ? c : 0u;
}

// kStrided: the pieces a warp's 32 rows take (32 times the most pieces of 8 entries any of its narrow rows
// needs; cn holds the rows' counts rounded up to 8, 0 for wide rows).
__global__ void
groupRoomKernel (const std::uint32_t* cn, std::size_t rows, std::uint32_t* gp)
{
  const std::size_t g = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (g * 32 >= rows) return;
  std::uint32_t most = 0;
  for (std::size_t r = g * 32; r < rows && r < g * 32 + 32; ++r) most = cn[r] > most ? cn[r] : most;
  gp[g] = most / 8 * 32;
}

// kStrided: each narrow row's first piece, lane r % 32 of its warp's group (gs: the groups' first pieces).
__global__ void
stridedStartKernel (const std::uint32_t* gs, const std::uint32_t* cw, std::size_t rows, std::uint32_t* sn)
{
  const std::size_t r = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (r < rows) sn[r] = cw[r] ? 0u : gs[r / 32] + static_cast<std::uint32_t> (r % 32);
}

__global__ void
encodeKernel (const std::int64_t* offsets, const std::int32_t* nbr, std::size_t begin, std::size_t rows, const std::uint32_t* cw,
              const std::uint32_t* sn, const std::uint32_t* sw, std::uint16_t narrow, RowHeader* hdr, std::int16_t* n16, std::int32_t* n32)
{
  const std::size_t r = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (r >= rows) return;
  const std::int64_t i = static_cast<std::int64_t> (begin + r);
  const bool wide = cw[r] > 0;
  const std::int64_t b = offsets[r], c = offsets[r + 1] - b;
  const RowHeader h{wide ? sw[r] : sn[r], static_cast<std::uint16_t> (c), wide ? kRowWide : narrow};
  hdr[r] = h;
  // Sorted by position as they are written (insertion; rows are at most k long): see RowHeader.
  for (std::int64_t e = 0; e < c; ++e) {
    if (wide) {
      const std::int32_t v = nbr[b + e];
      std::int64_t at = e;
      for (; at > 0 && n32[h.start + at - 1] > v; --at) n32[h.start + at] = n32[h.start + at - 1];
      n32[h.start + at] = v;
    } else {
      // Interleaved and strided rows: the same insertion, through the slots of ranks at - 1 and at.
      const std::int16_t v = static_cast<std::int16_t> (nbr[b + e] - i);
      int at = static_cast<int> (e);
      auto slot = [&] (int k) { return narrowSlot (h, k); };
      for (; at > 0 && n16[slot (at - 1)] > v; --at) n16[slot (at)] = n16[slot (at - 1)];
      n16[slot (at)] = v;
    }
  }
}

// encodeKernel's rows by a warp each (the default; PCL_MULTIGPU_SMOOTH_ENCODE=0 for encodeKernel): lane l holds entries l, l + 32, l + 64,
// l + 96 (rows hold at most 127), each entry's place is the number of the row's entries below it (the
// entries are distinct points), counted over shuffles, and written there once: the thread-a-row insertion
// sort shifts ~c^2/4 entries of global memory a row. The same lists.
__global__ void
encodeWarpKernel (const std::int64_t* offsets, const std::int32_t* nbr, std::size_t begin, std::size_t rows, const std::uint32_t* cw,
                  const std::uint32_t* sn, const std::uint32_t* sw, std::uint16_t narrow, RowHeader* hdr, std::int16_t* n16,
                  std::int32_t* n32)
{
  const std::size_t r = (blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x) / 32;
  const int lane = static_cast<int> (threadIdx.x & 31);
  if (r >= rows) return; // the whole warp
  const std::int64_t i = static_cast<std::int64_t> (begin + r);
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
    if (wide) n32[h.start + rank[a]] = v[a];
    else n16[narrowSlot (h, rank[a])] = static_cast<std::int16_t> (v[a] - i);
  }
}

__global__ void
gatherKernel (const SmoothPoint* __restrict__ src, const std::uint32_t* __restrict__ idx, std::size_t n, SmoothPoint* __restrict__ dst)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t < n) dst[t] = src[idx[t]];
}

__global__ void
unpermuteKernel (const SmoothPoint* __restrict__ in, const std::uint32_t* __restrict__ where, std::size_t n, SmoothPoint* __restrict__ out)
{
  const std::size_t i = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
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
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t < n) dst[idx[t]] = src[t];
}

__global__ void
outsideKernel (const std::int32_t* nbr, std::size_t m, std::uint32_t begin, std::uint32_t end, std::uint32_t* keys, char* flags)
{
  const std::size_t e = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (e >= m) return;
  const std::uint32_t p = static_cast<std::uint32_t> (nbr[e]);
  keys[e] = p;
  flags[e] = (p < begin || p >= end) ? 1 : 0;
}

class CudaSmoothDevice : public SmoothDevice
{
public:
  CudaSmoothDevice (const DevicePool& pool, std::size_t i)
  : device_ (pool.device (i)), stream_ (static_cast<cudaStream_t> (pool.stream (i)))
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
    const float neg_k = -1.4426950408889634f * inv_sigma2; // log2(e)
    // The kernel that reads the rows as encode laid them out (4 lanes where it could not pad them).
    const int lanes = layout_ == kAligned8 || layout_ == kStrided ? (lanes_ == -1 ? -1 : 0) : layout_ == kInterleaved ? -4 : lanes_ <= 0 ? 4 : lanes_;
    switch (lanes) {
    case -4: passLanesRowsKernel<<<smoothBlocks (n * 4), kSmoothBlock, 0, stream_>>> (in, out, begin, n, hdr, n16, n32, scale, neg_k); break;
    case 0: {
      // Block threads a block.
      auto rows = [&] (auto block) {
        constexpr int B = decltype (block)::value;
        passRowsKernel<4, B><<<static_cast<unsigned> ((n + B - 1) / B), B, 0, stream_>>> (in, out, begin, n, hdr, n16, n32, scale, neg_k);
      };
      if (block_ == 64) rows (std::integral_constant<int, 64> ());
      else if (block_ == 256) rows (std::integral_constant<int, 256> ());
      else if (block_ == 512) rows (std::integral_constant<int, 512> ());
      else if (block_ == 1024) rows (std::integral_constant<int, 1024> ());
      else rows (std::integral_constant<int, 128> ());
      break;
    }
    case -1: passRowsKernel<1, kSmoothBlock><<<smoothBlocks (n), kSmoothBlock, 0, stream_>>> (in, out, begin, n, hdr, n16, n32, scale, neg_k); break;
    case 1: passKernel<<<smoothBlocks (n), kSmoothBlock, 0, stream_>>> (in, out, begin, n, hdr, n16, n32, scale, inv_sigma2); break;
    case 2: launchLanes<2> (stream_, in, out, begin, n, hdr, n16, n32, scale, neg_k); break;
    case 8: launchLanes<8> (stream_, in, out, begin, n, hdr, n16, n32, scale, neg_k); break;
    case 16: launchLanes<16> (stream_, in, out, begin, n, hdr, n16, n32, scale, neg_k); break;
    default: launchLanes<4> (stream_, in, out, begin, n, hdr, n16, n32, scale, neg_k); break; // 4 and any other value
    }
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("passKernel");
  }

  void
  encode (const std::int64_t* offsets, const std::int32_t* nbr, std::size_t begin, std::size_t rows, DeviceBuffer<RowHeader>& hdr,
          DeviceBuffer<std::int16_t>& n16, DeviceBuffer<std::int32_t>& n32) override
  {
    hdr.reserve (device_, rows);
    if (!rows) {
      n16.reserve (device_, 0);
      n32.reserve (device_, 0);
      return;
    }
    // For the row-load kernels the narrow rows padded: to 8 entries for lanes 0 and -1 (at most 7 a row
    // more, 0.7 GB at Table 2's size; strided by warps unless PCL_MULTIGPU_SMOOTH_STRIDED=0, each warp's
    // rows then as long as its longest), interleaved for lanes -4 (at most 12 more), unless the 32-bit
    // starts could not hold that; the others read them packed.
    layout_ = kPacked;
    if (lanes_ <= 0) {
      std::int64_t ends[2] = {0, 0};
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&ends[0], offsets, 8, cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&ends[1], offsets + rows, 8, cudaMemcpyDeviceToHost, stream_));
      sync ();
      const std::uint64_t more = lanes_ == -4 ? 12 : 7;
      if (static_cast<std::uint64_t> (ends[1] - ends[0]) + more * static_cast<std::uint64_t> (rows) < (std::uint64_t (1) << 32))
        layout_ = lanes_ == -4 ? kInterleaved : kAligned8;
      // Strided starts count pieces: at most 16 a row (127 entries).
      if (lanes_ != -4 && strided_ && 16 * static_cast<std::uint64_t> (rows + 31) < (std::uint64_t (1) << 32)) layout_ = kStrided;
    }
    DeviceBuffer<std::uint32_t> cn (device_, rows), cw (device_, rows), sn (device_, rows), sw (device_, rows);
    const std::uint32_t pad = layout_ == kAligned8 || layout_ == kStrided ? 8u : layout_ == kInterleaved ? 0u : 1u;
    DeviceBuffer<std::uint32_t> longest (device_, 1);
    PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (longest.data (), 0, sizeof (std::uint32_t), stream_));
    rowKindKernel<<<smoothBlocks (rows), kSmoothBlock, 0, stream_>>> (offsets, nbr, begin, rows, pad, cn.data (), cw.data (), longest.data ());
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
    const std::uint16_t narrow = layout_ == kInterleaved ? kRowInterleaved : layout_ == kStrided ? kRowStrided : kRowNarrow;
    if (warp_encode_)
      encodeWarpKernel<<<smoothBlocks (32 * rows), kSmoothBlock, 0, stream_>>> (offsets, nbr, begin, rows, cw.data (), sn.data (), sw.data (),
                                                                                narrow, hdr.data (), n16.data (), n32.data ());
    else
      encodeKernel<<<smoothBlocks (rows), kSmoothBlock, 0, stream_>>> (offsets, nbr, begin, rows, cw.data (), sn.data (), sw.data (),
                                                                       narrow, hdr.data (), n16.data (), n32.data ());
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
  // Lanes a point in the passes (0, the default: a thread a point reading its row 16 bytes a load, 4 lanes'
  // sums, passRowsKernel<4>; -1: the same with one running sum; -4: 4 lanes reading interleaved rows 8 bytes
  // a load, passLanesRowsKernel; 1: a thread a point, an entry a load; 2, 4, 8, 16: passLanesKernel; lanes
  // 0, -1 and -4 fall back to 4 lanes where encode could not pad the rows; 0, -4 and 4 give the same bits:
  // PassKernelsGiveTheSameBits, PassKernelsAgreeOnEveryRowLength, passed on an H200 in run 24);
  // PCL_MULTIGPU_SMOOTH_LANES for the sweep. Run 19 (H100, Table 2's 100.8M points, rows in kNN order):
  // 1 / 4 / 8 / 16 lanes 8.94 / 8.65 / 12.09 / 14.92 ms a pass; run 22 (rows in position order): 8.13 /
  // 8.34 / 11.87 / 14.58; run 23: the row loads with one running sum (now -1) / 1 / 4: 7.37 / 8.60 / 8.50;
  // run 24 (H200): 0 / -4 / 4: 7.92 / 8.37 / 8.37.
  int lanes_ = [] {
    const double v = envNumber ("PCL_MULTIGPU_SMOOTH_LANES", 0);
    return v == -4 || (v >= -1 && v <= 16) ? static_cast<int> (v) : 0;
  }();
  /// passRowsKernel's threads a block (PCL_MULTIGPU_SMOOTH_BLOCK 64, 128, 256, 512, 1024; 128 by default:
  /// run 25, H100, Table 2's size, 64 / 128 / 256 / 512 / 1024: 7.366 / 7.196 / 7.246 / 7.835 / 11.866 ms a
  /// pass, 128 and 256 twice each, the same to 0.002 ms).
  int block_ = [] {
    const int v = static_cast<int> (envNumber ("PCL_MULTIGPU_SMOOTH_BLOCK", 128));
    return v == 64 || v == 256 || v == 512 || v == 1024 ? v : 128;
  }();
  /// How encode laid the narrow rows out: packed; padded to 8 entries, 16-byte aligned (passRowsKernel);
  /// interleaved (kRowInterleaved, passLanesRowsKernel); padded to 8 entries, strided by warps (kRowStrided,
  /// passRowsKernel).
  enum Layout { kPacked, kAligned8, kInterleaved, kStrided } layout_ = kPacked;
  /// Lanes 0 and -1's rows strided by warps (by default: run 26, H100, Table 2, 5.983 / 5.984 against 6.113 /
  /// 6.113 ms a pass, alternated in one call; PCL_MULTIGPU_SMOOTH_STRIDED=0, each row's pieces consecutive).
  bool strided_ = envNumber ("PCL_MULTIGPU_SMOOTH_STRIDED", 1) != 0;
  /// The rows sorted by encodeWarpKernel (the default since run 24: its test passed, and the build's
  /// exchange plan took 86 ms against encodeKernel's 356-368 ms at Table 2's size, H200);
  /// PCL_MULTIGPU_SMOOTH_ENCODE=0: encodeKernel, a thread a row.
  bool warp_encode_ = envNumber ("PCL_MULTIGPU_SMOOTH_ENCODE", 1) != 0;
};

} // namespace

std::unique_ptr<SmoothDevice>
makeCudaSmoothDevice (const DevicePool& pool, std::size_t i)
{
  return std::make_unique<CudaSmoothDevice> (pool, i);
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
