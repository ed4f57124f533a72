// The CUDA backend: the grid built on the device (keys, CUB radix sort, run-length compaction, optional
// dense table) and the knn_kernel.h functors called from kernels, one thread per query, queries in cell
// order.
#include <cub/cub.cuh>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <string>
#include <type_traits>
#include <vector>

#include "pcl_multigpu/knn/grid_replica.h"
#include "pcl_multigpu/knn/knn_kernel.h"
#include "pcl_multigpu/knn/knn_warp.cuh"
#include "pcl_multigpu/normals/normal_search.h"
#include "pcl_multigpu/smoothing/gabriel_search.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/cuda_check.cuh"
#include "pcl_multigpu/runtime/env.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

constexpr int kBlock = 128;

inline unsigned
blocksFor (std::size_t n)
{
  return static_cast<unsigned> ((n + kBlock - 1) / kBlock);
}

__device__ __forceinline__ const float*
rawPoint (const char* raw, std::size_t stride, std::size_t i)
{
  return reinterpret_cast<const float*> (raw + i * stride);
}

__global__ void
keysKernel (GridView g, const char* raw, std::size_t stride, std::size_t n, std::uint64_t invalid_key, std::uint64_t* keys,
            std::uint32_t* values)
{
  const std::size_t i = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (i >= n) return;
  const float* p = rawPoint (raw, stride, i);
  const float x = p[0], y = p[1], z = p[2];
  keys[i] = finite3 (x, y, z) ? g.pointKey (x, y, z) : invalid_key;
  values[i] = static_cast<std::uint32_t> (i);
}

/** \brief The bounding box and the count of the finite points (the device's hostBoundingBox): per thread over
 *  a grid-stride range, per warp by shuffles, then one atomic per warp and value. box[0..2] minima,
 *  box[3..5] maxima, as orderedBits; box[6] the finite points. */
__global__ void
boundsKernel (const char* raw, std::size_t stride, std::size_t n, unsigned long long* box)
{
  float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  unsigned c = 0;
  for (std::size_t i = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x; i < n;
       i += static_cast<std::size_t> (gridDim.x) * blockDim.x) {
    const float* p = rawPoint (raw, stride, i);
    const float x = p[0], y = p[1], z = p[2];
    if (!finite3 (x, y, z)) continue;
    ++c;
    lo[0] = fminf (lo[0], x);
    lo[1] = fminf (lo[1], y);
    lo[2] = fminf (lo[2], z);
    hi[0] = fmaxf (hi[0], x);
    hi[1] = fmaxf (hi[1], y);
    hi[2] = fmaxf (hi[2], z);
  }
  for (int o = 16; o > 0; o >>= 1) {
    c += __shfl_xor_sync (0xffffffffu, c, o);
    for (int a = 0; a < 3; ++a) {
      lo[a] = fminf (lo[a], __shfl_xor_sync (0xffffffffu, lo[a], o));
      hi[a] = fmaxf (hi[a], __shfl_xor_sync (0xffffffffu, hi[a], o));
    }
  }
  if ((threadIdx.x & 31) != 0 || c == 0) return;
  atomicAdd (box + 6, static_cast<unsigned long long> (c));
  for (int a = 0; a < 3; ++a) {
    atomicMin (box + a, static_cast<unsigned long long> (orderedBits (lo[a])));
    atomicMax (box + 3 + a, static_cast<unsigned long long> (orderedBits (hi[a])));
  }
}

__global__ void
gatherKernel (const char* raw, std::size_t stride, const std::uint32_t* order, std::size_t nv, GridPoint* out)
{
  const std::size_t j = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (j >= nv) return;
  const std::uint32_t i = order[j];
  const float* p = rawPoint (raw, stride, i);
  out[j] = GridPoint{p[0], p[1], p[2], static_cast<std::int32_t> (i)};
}

__global__ void
denseKernel (const std::uint64_t* sorted_keys, std::uint32_t nv, std::uint64_t size, std::uint32_t* dense)
{
  const std::uint64_t m = blockIdx.x * static_cast<std::uint64_t> (blockDim.x) + threadIdx.x;
  if (m > size) return;
  std::uint32_t a = 0, b = nv;
  while (a < b) {
    const std::uint32_t mid = (a + b) >> 1;
    if (sorted_keys[mid] < m) a = mid + 1;
    else b = mid;
  }
  dense[m] = a;
}

__global__ void
iotaKernel (std::uint32_t* v, std::size_t n)
{
  const std::size_t i = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (i < n) v[i] = static_cast<std::uint32_t> (i);
}

__global__ void
rangeFlagsKernel (const GridPoint* points, std::size_t nv, std::size_t begin, std::size_t end, char* flags)
{
  const std::size_t j = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (j >= nv) return;
  const std::size_t i = static_cast<std::size_t> (points[j].index);
  flags[j] = (i >= begin && i < end) ? 1 : 0;
}

/** \brief Where a kernel's queries come from. */
struct QueryArgs
{
  const char* raw = nullptr;          ///< the batch's uploaded queries (host batches)
  std::size_t stride = 0;
  const std::uint32_t* order = nullptr; ///< cell order (host) or selected sorted positions (self); null: identity
  std::size_t n = 0;
  bool self = false;
  std::size_t row_base = 0;            ///< self: first reference index of the batch
  /// self without order: query t is the sorted point sorted_begin + t; sorted_rows: its row is t (the
  /// Gabriel rows' chunks), else its reference index - row_base.
  std::size_t sorted_begin = 0;
  bool sorted_rows = false;
};

__device__ __forceinline__ std::size_t
loadQuery (const GridView& g, const QueryArgs& a, std::size_t t, float q[3])
{
  if (a.self) {
    const GridPoint p = g.points[a.order ? a.order[t] : a.sorted_begin + t];
    q[0] = p.x;
    q[1] = p.y;
    q[2] = p.z;
    return a.sorted_rows ? t : static_cast<std::size_t> (p.index) - a.row_base;
  }
  const std::size_t r = a.order ? a.order[t] : t;
  const float* p = rawPoint (a.raw, a.stride, r);
  q[0] = p[0];
  q[1] = p[1];
  q[2] = p[2];
  return r;
}

__device__ __forceinline__ void
writeRow (const KnnList& list, std::size_t row, std::int32_t* out_i, float* out_d, std::int32_t* out_c)
{
  list.write (out_i + row * static_cast<std::size_t> (list.k), out_d + row * static_cast<std::size_t> (list.k));
  out_c[row] = list.count;
}

/** \brief One thread per query, the candidate list in local memory (K >= k). */
template <int K>
__global__ void __launch_bounds__ (kBlock)
knnKernel (GridView g, QueryArgs a, int k, float cap2, std::int32_t* out_i, float* out_d, std::int32_t* out_c)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= a.n) return;
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  std::uint64_t keys[K];
  KnnList list{keys, k, 0};
  knnSearch (g, q[0], q[1], q[2], cap2, list);
  writeRow (list, row, out_i, out_d, out_c);
}

/** \brief One warp per query, the candidate list in registers (32 R >= k): knn_warp.cuh. */
constexpr int kWarpBlock = 256;

/** \brief Blocks of kWarpBlock threads for one warp per query. */
inline unsigned
warpBlocksFor (std::size_t n)
{
  constexpr std::size_t per_block = kWarpBlock / 32;
  return static_cast<unsigned> ((n + per_block - 1) / per_block);
}

template <int R>
__global__ void __launch_bounds__ (kWarpBlock)
knnWarpKernel (GridView g, QueryArgs a, int k, float cap2, std::int32_t* out_i, float* out_d, std::int32_t* out_c)
{
  const std::size_t t = (blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x) >> 5;
  const int lane = static_cast<int> (threadIdx.x & 31u);
  if (t >= a.n) return; // the whole warp
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  warpknn::WarpList<R> list;
  list.k = k;
  list.cap2 = cap2;
  warpknn::knnSearchWarp (g, q[0], q[1], q[2], list, lane);
  const std::size_t kk = static_cast<std::size_t> (k);
  list.write (out_i + row * kk, out_d + row * kk, out_c + row, lane);
}

/** \brief The thread-per-query kernels instead of the warp ones (PCL_MULTIGPU_KNN_THREAD=1): for A/B
 *  measurements only; the answers are the same. */
inline bool
threadPerQuery ()
{
  static const bool on = envFlag ("PCL_MULTIGPU_KNN_THREAD");
  return on;
}

/** \brief Elliptic Gabriel rows of n sorted points from position begin: rows of width k, counts, lengths.
 *  K >= k + 1 entries of scratch per thread (local memory). */
template <int K>
__global__ void __launch_bounds__ (kBlock)
gabrielKernel (GridView g, const std::uint32_t* where, std::size_t begin, std::size_t n, int k, float alpha2,
               std::int32_t* rows, std::int64_t* counts, double* lens)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= n) return;
  std::uint64_t keys[K];
  float cx[K], cy[K], cz[K];
  std::int32_t pos[K];
  float len = 0.f;
  const int c = gabrielRow (g, where, begin + t, k, alpha2, GabrielScratch{keys, cx, cy, cz, pos},
                            rows + t * static_cast<std::size_t> (k), len);
  counts[t] = c;
  lens[t] = len;
}

/** \brief The same rows from the chunk's k + 1 nearest found by the warp kNN (nearest[t * (k + 1) ...],
 *  count[t] of them; the default; PCL_MULTIGPU_GABRIEL_WARP=0 for gabrielKernel): the thread-a-point search of gabrielKernel was most of
 *  the build (the thread-per-query kNN is ~4x the warp one's time, bench/NOTES-knn.md). The same rows. */
template <int K>
__global__ void __launch_bounds__ (kBlock)
gabrielListKernel (GridView g, const std::uint32_t* where, std::size_t begin, std::size_t n, int k, float alpha2,
                   const std::int32_t* nearest, const std::int32_t* count, std::int32_t* rows, std::int64_t* counts, double* lens)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= n) return;
  float cx[K], cy[K], cz[K];
  std::int32_t pos[K];
  float len = 0.f;
  const std::size_t kk = static_cast<std::size_t> (k) + 1;
  const int c = gabrielRowFromList (g, where, begin + t, k, alpha2, GabrielScratch{nullptr, cx, cy, cz, pos}, nearest + t * kk,
                                    count[t], rows + t * static_cast<std::size_t> (k), len);
  counts[t] = c;
  lens[t] = len;
}

/** \brief gabrielListKernel's rows by a warp a point (the default; PCL_MULTIGPU_GABRIEL_TEST=thread for
 *  gabrielListKernel): lane l holds the point's candidates e = l, l + 32, ... of its k + 1 nearest (R slots, 32 R >= k +
 *  1), so their coordinates stay in registers where a thread a point keeps 3 x 64 floats in local memory.
 *  The candidates are numbered as gabrielRowFrom numbers them (in list order, the point itself left out,
 *  the first k), and candidate e is tested, with ellipticGabriel's arithmetic, against each candidate
 *  before it, broadcast by shuffles: the same verdicts, so the same rows in the same order, and the same
 *  float sum of the kept lengths (added in row order, alike in every lane; lane 0 writes it). */
template <int R>
__global__ void __launch_bounds__ (kWarpBlock)
gabrielWarpListKernel (GridView g, const std::uint32_t* where, std::size_t begin, std::size_t n, int k, float alpha2,
                       const std::int32_t* nearest, const std::int32_t* count, std::int32_t* rows, std::int64_t* counts, double* lens)
{
  const std::size_t t = (blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x) >> 5;
  const int lane = static_cast<int> (threadIdx.x & 31u);
  if (t >= n) return; // the whole warp
  const GridPoint p = g.points[begin + t];
  const int cnt = count[t];
  const std::int32_t* near = nearest + t * (static_cast<std::size_t> (k) + 1);
  const unsigned below = (1u << lane) - 1u; // the lanes before this one
  float cx[R], cy[R], cz[R], a2[R], lim[R];
  std::int32_t pos[R];
  bool use[R], out[R];
  int m = 0; // candidates numbered so far (the same in every lane)
#pragma unroll
  for (int s = 0; s < R; ++s) {
    const int e = 32 * s + lane;
    const std::int32_t idx = e < cnt ? near[e] : -1;
    const bool cand = e < cnt && idx != p.index;
    const unsigned ballot = __ballot_sync (warpknn::kFull, cand);
    const int number = m + __popc (ballot & below);
    m += __popc (ballot);
    use[s] = cand && number < k;
    out[s] = false;
    cx[s] = cy[s] = cz[s] = a2[s] = lim[s] = 0.f;
    pos[s] = 0;
    if (use[s]) {
      const std::uint32_t q = where[idx];
      const GridPoint c = g.points[q];
      cx[s] = c.x - p.x;
      cy[s] = c.y - p.y;
      cz[s] = c.z - p.z;
      pos[s] = static_cast<std::int32_t> (q);
      a2[s] = cx[s] * cx[s] + cy[s] * cy[s] + cz[s] * cz[s];
      lim[s] = 0.25f * alpha2 * a2[s] * a2[s];
      out[s] = !(a2[s] > 0.f); // coincident with p
    }
  }
  // Candidate (s2, src) against every later one: the candidates are in list order, so "before" is a
  // smaller e among those in use.
#pragma unroll
  for (int s2 = 0; s2 < R; ++s2) {
    const unsigned used = __ballot_sync (warpknn::kFull, use[s2]);
    for (int src = 0; src < 32; ++src) {
      if (!((used >> src) & 1u)) continue; // the same in every lane
      const float lx = __shfl_sync (warpknn::kFull, cx[s2], src), ly = __shfl_sync (warpknn::kFull, cy[s2], src),
                  lz = __shfl_sync (warpknn::kFull, cz[s2], src);
      const int el = 32 * s2 + src;
#pragma unroll
      for (int s = 0; s < R; ++s) {
        if (!use[s] || out[s] || 32 * s + lane <= el) continue;
        const float ax = cx[s], ay = cy[s], az = cz[s];
        if ((lx == 0.f && ly == 0.f && lz == 0.f) || (lx == ax && ly == ay && lz == az)) continue;
        const float ox = 0.5f * ax, oy = 0.5f * ay, oz = 0.5f * az;
        const float ux = lx - ox, uy = ly - oy, uz = lz - oz;
        const float vx = uy * az - uz * ay, vy = uz * ax - ux * az, vz = ux * ay - uy * ax;
        const float tt = ux * ax + uy * ay + uz * az;
        if (vx * vx + vy * vy + vz * vz + alpha2 * tt * tt < lim[s]) out[s] = true;
      }
    }
  }
  // The kept ones in order: their places by ballots, their lengths added in that order.
  int kept = 0;
  float sum = 0.f;
  std::int32_t* row = rows + t * static_cast<std::size_t> (k);
#pragma unroll
  for (int s = 0; s < R; ++s) {
    const bool keep = use[s] && !out[s];
    const unsigned ballot = __ballot_sync (warpknn::kFull, keep);
    if (keep) row[kept + __popc (ballot & below)] = pos[s];
    const float l = keep ? sqrtf (cx[s] * cx[s] + cy[s] * cy[s] + cz[s] * cz[s]) : 0.f;
    for (unsigned b = ballot; b; b &= b - 1u) {
      const float v = __shfl_sync (warpknn::kFull, l, __ffs (b) - 1);
      sum += v;
    }
    kept += __popc (ballot);
  }
  if (lane == 0) {
    counts[t] = kept;
    lens[t] = sum;
  }
}

/** \brief Append the chunk's rows to the CSR: row t's entries go to nbr[base + off[t] ...]. */
__global__ void
compactKernel (const std::int32_t* rows, int k, const std::int64_t* counts, const std::int64_t* off, std::size_t n,
               std::int64_t base, std::int32_t* nbr, std::int64_t* offsets)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= n) return;
  const std::int64_t o = base + off[t];
  const std::int32_t* row = rows + t * static_cast<std::size_t> (k);
  for (std::int64_t e = 0; e < counts[t]; ++e) nbr[o + e] = row[e];
  offsets[t + 1] = o + counts[t];
}

__global__ void
exportKernel (const GridPoint* points, std::size_t nv, float cx, float cy, float cz, SmoothPoint* out)
{
  const std::size_t j = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (j >= nv) return;
  const GridPoint p = points[j];
  out[j] = SmoothPoint{p.x - cx, p.y - cy, p.z - cz, 0.f};
}

__global__ void
indexKernel (const GridPoint* points, std::size_t nv, std::uint32_t* out)
{
  const std::size_t j = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (j < nv) out[j] = static_cast<std::uint32_t> (points[j].index);
}

/** \brief Large k: the candidate list lives in a global scratch row per thread. */
__global__ void __launch_bounds__ (kBlock)
knnKernelGlobal (GridView g, QueryArgs a, int k, float cap2, std::uint64_t* scratch, std::int32_t* out_i, float* out_d,
                 std::int32_t* out_c)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= a.n) return;
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  KnnList list{scratch + t * static_cast<std::size_t> (k), k, 0};
  knnSearch (g, q[0], q[1], q[2], cap2, list);
  writeRow (list, row, out_i, out_d, out_c);
}

__global__ void
invalidRowsKernel (const std::uint32_t* invalid, std::size_t n_invalid, std::size_t begin, std::size_t end, int k,
                   std::int32_t* out_i, float* out_d, std::int32_t* out_c)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= n_invalid) return;
  const std::size_t i = invalid[t];
  if (i < begin || i >= end) return;
  const KnnList empty{nullptr, k, 0};
  writeRow (empty, i - begin, out_i, out_d, out_c);
}

__global__ void
invalidNormalsKernel (const std::uint32_t* invalid, std::size_t n_invalid, std::size_t begin, std::size_t end, float* out)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= n_invalid) return;
  const std::size_t i = invalid[t];
  if (i < begin || i >= end) return;
  reinterpret_cast<float4*> (out)[i - begin] = make_float4 (NAN, NAN, NAN, NAN);
}

__global__ void
whereKernel (const GridPoint* points, std::size_t nv, std::uint32_t* where)
{
  const std::size_t j = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (j < nv) where[points[j].index] = static_cast<std::uint32_t> (j);
}

/** \brief One thread per query: neighbourhood, covariance and eigenvector fused (K >= k). */
template <int K>
__global__ void __launch_bounds__ (kBlock)
normalsKernel (GridView g, const std::uint32_t* where, QueryArgs a, int k, float radius, float vx, float vy, float vz, float* out)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= a.n) return;
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  std::uint64_t keys[K];
  KnnList list{keys, k, 0};
  const float vp[3] = {vx, vy, vz};
  float r[4];
  normalOfQuery (g, where, q[0], q[1], q[2], k, radius, vp, list, r);
  reinterpret_cast<float4*> (out)[row] = make_float4 (r[0], r[1], r[2], r[3]);
}

/** \brief One warp per query for kNN neighbourhoods (k > 0, 32 R >= k): the warp's list (knn_warp.cuh),
 *  each lane summing the covariance of its entries, the sums reduced over the lanes, lane 0 solving. The
 *  same neighbours as normalOfQuery; the sums in another order (rounding only). */
template <int R>
__global__ void __launch_bounds__ (kWarpBlock)
normalsWarpKernel (GridView g, const std::uint32_t* where, QueryArgs a, int k, float radius, float vx, float vy, float vz, float* out)
{
  const std::size_t t = (blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x) >> 5;
  const int lane = static_cast<int> (threadIdx.x & 31u);
  if (t >= a.n) return; // the whole warp
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  warpknn::WarpList<R> list;
  list.k = k;
  list.cap2 = radius < INFINITY ? radius * radius : INFINITY;
  CovarianceSums s;
  if (finite3 (q[0], q[1], q[2]) && g.p.n_valid > 0) {
    warpknn::knnSearchWarp (g, q[0], q[1], q[2], list, lane);
    const int c = list.count < k ? list.count : k;
#pragma unroll
    for (int r = 0; r < R; ++r) {
      const int j = 32 * r + lane;
      if (j < c) {
        const GridPoint& p = g.points[where[static_cast<std::uint32_t> (list.e[r])]];
        s.add (static_cast<double> (p.x) - q[0], static_cast<double> (p.y) - q[1], static_cast<double> (p.z) - q[2]);
      }
    }
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) {
      s.sx += __shfl_xor_sync (warpknn::kFull, s.sx, o);
      s.sy += __shfl_xor_sync (warpknn::kFull, s.sy, o);
      s.sz += __shfl_xor_sync (warpknn::kFull, s.sz, o);
      s.sxx += __shfl_xor_sync (warpknn::kFull, s.sxx, o);
      s.sxy += __shfl_xor_sync (warpknn::kFull, s.sxy, o);
      s.sxz += __shfl_xor_sync (warpknn::kFull, s.sxz, o);
      s.syy += __shfl_xor_sync (warpknn::kFull, s.syy, o);
      s.syz += __shfl_xor_sync (warpknn::kFull, s.syz, o);
      s.szz += __shfl_xor_sync (warpknn::kFull, s.szz, o);
      s.n += __shfl_xor_sync (warpknn::kFull, s.n, o);
    }
  }
  if (lane != 0) return;
  const float vp[3] = {vx, vy, vz};
  float r4[4];
  normalFromSums (s, q, vp, r4);
  reinterpret_cast<float4*> (out)[row] = make_float4 (r4[0], r4[1], r4[2], r4[3]);
}

/** \brief Large k: the candidate list in a global scratch row per thread. */
__global__ void __launch_bounds__ (kBlock)
normalsKernelGlobal (GridView g, const std::uint32_t* where, QueryArgs a, int k, float radius, float vx, float vy, float vz,
                     std::uint64_t* scratch, float* out)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= a.n) return;
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  KnnList list{scratch + t * static_cast<std::size_t> (k), k, 0};
  const float vp[3] = {vx, vy, vz};
  float r[4];
  normalOfQuery (g, where, q[0], q[1], q[2], k, radius, vp, list, r);
  reinterpret_cast<float4*> (out)[row] = make_float4 (r[0], r[1], r[2], r[3]);
}

__global__ void
radiusCountKernel (GridView g, QueryArgs a, float radius, std::uint32_t* counts)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= a.n) return;
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  counts[row] = radiusCount (g, q[0], q[1], q[2], radius);
}

__global__ void
radiusFillKernel (GridView g, QueryArgs a, float radius, const std::int64_t* offsets, std::int32_t* idx, float* d2)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= a.n) return;
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  radiusFill (g, q[0], q[1], q[2], radius, idx + offsets[row], d2 + offsets[row]);
}

class CudaReplica : public GridReplica
{
public:
  CudaReplica (const DevicePool& pool, std::size_t i)
  : device_ (pool.device (i)), stream_ (static_cast<cudaStream_t> (pool.stream (i)))
  {
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (device_.ordinal));
  }

  const Device& device () const override { return device_; }
  std::size_t cells () const override { return n_cells_; }
  std::size_t bytesPerQuery (std::size_t stride, int k) const override
  {
    // Query copy, two key and two value buffers of the query sort, its temporary storage; the scratch
    // list for k > 128.
    return stride + 2 * 8 + 2 * 4 + 24 + (k > 128 ? 8 * static_cast<std::size_t> (k) : 0);
  }

  std::size_t queryBytesPerQuery (std::size_t stride, bool sorted) const override { return stride + (sorted ? 2 * 8 + 2 * 4 : 0); }

  void
  build (const char* xyz, std::size_t n, std::size_t stride, GridParams& params, bool refine, double target, const BoundsRule* rule) override
  {
    timings = KnnTimings{};
    double t0 = nowMs ();
    DeviceBuffer<char> raw (device_, n * stride);
    copyIn (raw.data (), xyz, n * stride);
    timings.upload_ms = nowMs () - t0;
    t0 = nowMs ();
    if (rule) {
      float bmin[3], bmax[3];
      std::size_t n_valid = 0;
      deviceBounds (raw.data (), n, stride, bmin, bmax, n_valid);
      params = rule->params (bmin, bmax, n_valid);
    }
    buildOnce (raw.data (), n, stride, params);
    for (int pass = 0; refine && pass < 2 && n_cells_ > 0; ++pass) {
      const double factor = refineFactor (params, n_cells_, target);
      if (factor == 1.0) break;
      params = rescaleGrid (params, factor);
      buildOnce (raw.data (), n, stride, params);
    }
    sync ();
    timings.build_ms = nowMs () - t0;
  }

  void
  knn (const QueryBatch& b, int k, float cap2, std::int32_t* idx, float* d2, std::int32_t* counts) override
  {
    timings = KnnTimings{};
    const std::size_t m = b.size ();
    if (m == 0) return;
    QueryArgs a;
    double t0 = nowMs ();
    if (b.self) {
      prepareSelf (b, a);
    } else {
      upload (b, a);
      timings.upload_ms = nowMs () - t0;
      t0 = nowMs ();
      if (b.cell_order) sortQueries (a); // else a.order stays null: the given order
    }
    const GridView g = view ();
    if (a.n > 0) {
      const unsigned blocks = blocksFor (a.n);
      const unsigned wblocks = warpBlocksFor (a.n);
      const bool warp = !threadPerQuery ();
      if (warp && k <= 32) knnWarpKernel<1><<<wblocks, kWarpBlock, 0, stream_>>> (g, a, k, cap2, idx, d2, counts);
      else if (warp && k <= 64) knnWarpKernel<2><<<wblocks, kWarpBlock, 0, stream_>>> (g, a, k, cap2, idx, d2, counts);
      else if (warp && k <= 128) knnWarpKernel<4><<<wblocks, kWarpBlock, 0, stream_>>> (g, a, k, cap2, idx, d2, counts);
      else if (k <= 8) knnKernel<8><<<blocks, kBlock, 0, stream_>>> (g, a, k, cap2, idx, d2, counts);
      else if (k <= 16) knnKernel<16><<<blocks, kBlock, 0, stream_>>> (g, a, k, cap2, idx, d2, counts);
      else if (k <= 32) knnKernel<32><<<blocks, kBlock, 0, stream_>>> (g, a, k, cap2, idx, d2, counts);
      else if (k <= 64) knnKernel<64><<<blocks, kBlock, 0, stream_>>> (g, a, k, cap2, idx, d2, counts);
      else if (k <= 128) knnKernel<128><<<blocks, kBlock, 0, stream_>>> (g, a, k, cap2, idx, d2, counts);
      else {
        scratch_.reserve (device_, a.n * static_cast<std::size_t> (k));
        knnKernelGlobal<<<blocks, kBlock, 0, stream_>>> (g, a, k, cap2, scratch_.data (), idx, d2, counts);
      }
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("knnKernel");
    }
    if (b.self && n_invalid_ > 0) {
      invalidRowsKernel<<<blocksFor (n_invalid_), kBlock, 0, stream_>>> (invalid_.data (), n_invalid_, b.begin, b.end, k, idx,
                                                                          d2, counts);
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("invalidRowsKernel");
    }
    sync ();
    timings.search_ms = nowMs () - t0;
    timings.scratch_bytes = qraw_.bytes () + keys_[0].bytes () + keys_[1].bytes () + values_[0].bytes () + values_[1].bytes () +
                            flags_.bytes () + runs_.bytes () + temp_.bytes () + scratch_.bytes ();
  }

  void
  radiusCount (const QueryBatch& b, float radius, std::uint32_t* counts) override
  {
    if (b.size () == 0) return;
    QueryArgs a;
    upload (b, a);
    sortQueries (a);
    radiusCountKernel<<<blocksFor (a.n), kBlock, 0, stream_>>> (view (), a, radius, counts);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("radiusCountKernel");
    sync ();
  }

  void
  radiusFill (const QueryBatch& b, float radius, const std::int64_t* offsets, std::int32_t* idx, float* d2) override
  {
    if (b.size () == 0) return;
    QueryArgs a;
    upload (b, a);
    sortQueries (a);
    radiusFillKernel<<<blocksFor (a.n), kBlock, 0, stream_>>> (view (), a, radius, offsets, idx, d2);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("radiusFillKernel");
    sync ();
  }

  void
  normals (const QueryBatch& b, int k, float radius, const float vp[3], float* out) override
  {
    timings = KnnTimings{};
    if (b.size () == 0) return;
    QueryArgs a;
    double t0 = nowMs ();
    if (b.self) {
      prepareSelf (b, a);
      if (n_invalid_ > 0) { // rows of the non-finite points: NaN
        invalidNormalsKernel<<<blocksFor (n_invalid_), kBlock, 0, stream_>>> (invalid_.data (), n_invalid_, b.begin, b.end, out);
        PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("invalidNormalsKernel");
      }
    } else {
      upload (b, a);
      timings.upload_ms = nowMs () - t0;
      t0 = nowMs ();
      sortQueries (a);
    }
    const GridView g = view ();
    const unsigned blocks = blocksFor (a.n);
    const unsigned wblocks = warpBlocksFor (a.n);
    if (a.n > 0) {
      const bool warp = k > 0 && !threadPerQuery ();
      if (warp && k <= 32) normalsWarpKernel<1><<<wblocks, kWarpBlock, 0, stream_>>> (g, where_.data (), a, k, radius, vp[0], vp[1], vp[2], out);
      else if (warp && k <= 64) normalsWarpKernel<2><<<wblocks, kWarpBlock, 0, stream_>>> (g, where_.data (), a, k, radius, vp[0], vp[1], vp[2], out);
      else if (warp && k <= 128) normalsWarpKernel<4><<<wblocks, kWarpBlock, 0, stream_>>> (g, where_.data (), a, k, radius, vp[0], vp[1], vp[2], out);
      else if (k <= 16) normalsKernel<16><<<blocks, kBlock, 0, stream_>>> (g, where_.data (), a, k, radius, vp[0], vp[1], vp[2], out);
      else if (k <= 32) normalsKernel<32><<<blocks, kBlock, 0, stream_>>> (g, where_.data (), a, k, radius, vp[0], vp[1], vp[2], out);
      else if (k <= 64) normalsKernel<64><<<blocks, kBlock, 0, stream_>>> (g, where_.data (), a, k, radius, vp[0], vp[1], vp[2], out);
      else if (k <= 128) normalsKernel<128><<<blocks, kBlock, 0, stream_>>> (g, where_.data (), a, k, radius, vp[0], vp[1], vp[2], out);
      else {
        scratch_.reserve (device_, a.n * static_cast<std::size_t> (k));
        normalsKernelGlobal<<<blocks, kBlock, 0, stream_>>> (g, where_.data (), a, k, radius, vp[0], vp[1], vp[2], scratch_.data (), out);
      }
    }
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("normalsKernel");
    sync ();
    timings.search_ms = nowMs () - t0;
  }

  double
  gabriel (std::size_t begin, std::size_t end, int k, float alpha, std::size_t budget, DeviceBuffer<std::int64_t>& offsets,
           DeviceBuffer<std::int32_t>& nbr) override
  {
    const std::size_t n = end - begin, kk = static_cast<std::size_t> (std::max (k, 0));
    if (k > 127) throw InvalidArgument ("pcl_multigpu: elliptic Gabriel neighbourhoods support k <= 127 on CUDA");
    offsets.reserve (device_, n + 1);
    PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (offsets.data (), 0, sizeof (std::int64_t), stream_));
    const float alpha2 = alpha * alpha;
    // The k + 1 nearest by the warp kNN first, then the test (the default since run 24: the same rows, and
    // kNN + EGN 998 ms against 1,443 at Table 2's size on an H200); 8 (k + 1) + 4 bytes a point more.
    // PCL_MULTIGPU_GABRIEL_WARP=0: gabrielKernel's thread-a-point search.
    const bool lists = !threadPerQuery () && envNumber ("PCL_MULTIGPU_GABRIEL_WARP", 1) != 0;
    // The test on those lists by a warp a point (gabrielWarpListKernel, the default: the same rows, kNN +
    // EGN 1,100 ms against 1,127 at Table 2's size, run 25, H100); PCL_MULTIGPU_GABRIEL_TEST=thread:
    // gabrielListKernel, a thread a point.
    const char* test_knob = std::getenv ("PCL_MULTIGPU_GABRIEL_TEST");
    const bool warp_test = lists && !(test_knob && std::string (test_knob) == "thread");
    const std::size_t per_point = 4 * kk + 40 + (lists ? 8 * (kk + 1) + 4 : 0);
    const std::size_t chunk = std::min<std::size_t> (std::max<std::size_t> (1 << 16, budget / per_point), std::size_t (1) << 28);
    DeviceBuffer<std::int32_t> near_i, near_c;
    DeviceBuffer<float> near_d;
    if (lists && k > 0) {
      const std::size_t rows_max = std::min (chunk, std::max<std::size_t> (n, 1));
      near_i.reserve (device_, rows_max * (kk + 1));
      near_d.reserve (device_, rows_max * (kk + 1));
      near_c.reserve (device_, rows_max);
    }
    DeviceBuffer<std::int32_t> rows (device_, std::min (chunk, std::max<std::size_t> (n, 1)) * std::max<std::size_t> (kk, 1));
    DeviceBuffer<std::int64_t> counts (device_, std::min (chunk, std::max<std::size_t> (n, 1)));
    DeviceBuffer<std::int64_t> off (device_, std::min (chunk, std::max<std::size_t> (n, 1)));
    DeviceBuffer<double> lens (device_, std::min (chunk, std::max<std::size_t> (n, 1)));
    DeviceBuffer<double> sum (device_, 1);
    nbr.reserve (device_, std::max<std::size_t> (1, n * std::min<std::size_t> (kk, 12)));
    std::size_t used = 0;
    double total = 0.0;
    const GridView g = view ();
    for (std::size_t c0 = 0; c0 < n && k > 0; c0 += chunk) {
      const std::size_t m = std::min (chunk, n - c0);
      const unsigned blocks = blocksFor (m);
      const std::size_t b = begin + c0;
      // The kernels' scratch for K >= k + 1 entries.
      auto byK = [k] (auto launch) {
        if (k < 16) launch (std::integral_constant<int, 16> ());
        else if (k < 32) launch (std::integral_constant<int, 32> ());
        else if (k < 64) launch (std::integral_constant<int, 64> ());
        else launch (std::integral_constant<int, 128> ());
      };
      if (lists) {
        QueryArgs a;
        a.self = true;
        a.n = m;
        a.sorted_begin = b;
        a.sorted_rows = true;
        const int k1 = k + 1;
        const unsigned wblocks = warpBlocksFor (m);
        if (k1 <= 32) knnWarpKernel<1><<<wblocks, kWarpBlock, 0, stream_>>> (g, a, k1, INFINITY, near_i.data (), near_d.data (), near_c.data ());
        else if (k1 <= 64) knnWarpKernel<2><<<wblocks, kWarpBlock, 0, stream_>>> (g, a, k1, INFINITY, near_i.data (), near_d.data (), near_c.data ());
        else knnWarpKernel<4><<<wblocks, kWarpBlock, 0, stream_>>> (g, a, k1, INFINITY, near_i.data (), near_d.data (), near_c.data ());
        PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("knnWarpKernel (Gabriel)");
        if (warp_test) {
          auto test = [&] (auto R) {
            gabrielWarpListKernel<decltype (R)::value><<<wblocks, kWarpBlock, 0, stream_>>> (g, where_.data (), b, m, k, alpha2, near_i.data (),
                                                                                               near_c.data (), rows.data (), counts.data (), lens.data ());
          };
          if (k1 <= 32) test (std::integral_constant<int, 1> ());
          else if (k1 <= 64) test (std::integral_constant<int, 2> ());
          else test (std::integral_constant<int, 4> ());
        } else
          byK ([&] (auto K) {
            gabrielListKernel<decltype (K)::value><<<blocks, kBlock, 0, stream_>>> (g, where_.data (), b, m, k, alpha2, near_i.data (), near_c.data (),
                                                                                    rows.data (), counts.data (), lens.data ());
          });
      } else {
        byK ([&] (auto K) {
          gabrielKernel<decltype (K)::value><<<blocks, kBlock, 0, stream_>>> (g, where_.data (), b, m, k, alpha2, rows.data (), counts.data (), lens.data ());
        });
      }
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("gabrielKernel");
      std::size_t temp = 0;
      PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (nullptr, temp, counts.data (), off.data (), static_cast<int> (m), stream_));
      std::size_t temp2 = 0;
      PCL_MULTIGPU_CUDA_CHECK (cub::DeviceReduce::Sum (nullptr, temp2, lens.data (), sum.data (), static_cast<int> (m), stream_));
      temp_.reserve (device_, std::max (temp, temp2));
      PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (temp_.data (), temp, counts.data (), off.data (), static_cast<int> (m), stream_));
      std::int64_t last[2] = {0, 0};
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&last[0], off.data () + m - 1, sizeof (std::int64_t), cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&last[1], counts.data () + m - 1, sizeof (std::int64_t), cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cub::DeviceReduce::Sum (temp_.data (), temp2, lens.data (), sum.data (), static_cast<int> (m), stream_));
      double s = 0.0;
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&s, sum.data (), sizeof (double), cudaMemcpyDeviceToHost, stream_));
      sync ();
      total += s;
      const std::size_t added = static_cast<std::size_t> (last[0] + last[1]);
      if (used + added > nbr.size ()) {
        // Grow, keeping what is there.
        DeviceBuffer<std::int32_t> bigger (device_, std::max (2 * nbr.size (), used + added));
        if (used) PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (bigger.data (), nbr.data (), used * sizeof (std::int32_t), cudaMemcpyDeviceToDevice, stream_));
        sync ();
        nbr = std::move (bigger);
      }
      compactKernel<<<blocks, kBlock, 0, stream_>>> (rows.data (), k, counts.data (), off.data (), m,
                                                     static_cast<std::int64_t> (used), nbr.data (), offsets.data () + c0);
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("compactKernel");
      used += added;
    }
    if (k <= 0 && n) PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (offsets.data (), 0, (n + 1) * sizeof (std::int64_t), stream_));
    sync ();
    nbr.reserve (device_, used); // size() = the edges (no reallocation)
    temp_.release ();
    return total;
  }

  void
  exportPoints (const float centre[3], SmoothPoint* out) override
  {
    const std::size_t nv = params_.n_valid;
    if (!nv) return;
    exportKernel<<<blocksFor (nv), kBlock, 0, stream_>>> (points_.data (), nv, centre[0], centre[1], centre[2], out);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("exportKernel");
    sync ();
  }

  void
  sortedIndices (std::uint32_t* host) override
  {
    const std::size_t nv = params_.n_valid;
    if (!nv) return;
    DeviceBuffer<std::uint32_t> idx (device_, nv);
    indexKernel<<<blocksFor (nv), kBlock, 0, stream_>>> (points_.data (), nv, idx.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("indexKernel");
    copy (host, idx.data (), nv * sizeof (std::uint32_t));
  }

  GridView gridView () const override { return view (); }
  const std::uint32_t* positions () const override { return where_.data (); }

  void
  copy (void* dst, const void* src, std::size_t bytes) override
  {
    if (!bytes) return;
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (dst, src, bytes, cudaMemcpyDefault, stream_));
    sync ();
  }

private:
  void sync () { PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream_)); }

  void
  copyIn (void* dst, const void* src, std::size_t bytes)
  {
    if (!bytes) return;
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (dst, src, bytes, cudaMemcpyHostToDevice, stream_));
    sync ();
  }

  GridView
  view () const
  {
    GridView g;
    g.p = params_;
    g.inv_h = 1.f / params_.h;
    g.points = points_.data ();
    g.cell_keys = cell_keys_.data ();
    g.cell_start = cell_start_.data ();
    g.n_cells = static_cast<std::uint32_t> (n_cells_);
    g.dense_start = dense_.empty () ? nullptr : dense_.data ();
    g.dense_size = dense_.empty () ? 0 : dense_.size () - 1;
    return g;
  }

  /** \brief Keys of n raw points, sorted with their indices into keys_/values_ (first buffers). */
  void
  sortKeys (const char* raw, std::size_t n, std::size_t stride, const GridParams& p)
  {
    const int bits = mortonBitsPerAxis (p); // non-finite points get key 1 << 3 bits: sorted last
    const std::uint64_t invalid_key = std::uint64_t (1) << (3 * bits);
    const int end_bit = 3 * bits + 1;
    keys_[0].reserve (device_, n);
    keys_[1].reserve (device_, n);
    values_[0].reserve (device_, n);
    values_[1].reserve (device_, n);
    GridView g;
    g.p = p;
    g.inv_h = 1.f / p.h;
    keysKernel<<<blocksFor (n), kBlock, 0, stream_>>> (g, raw, stride, n, invalid_key, keys_[0].data (), values_[0].data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("keysKernel");
    cub::DoubleBuffer<std::uint64_t> k (keys_[0].data (), keys_[1].data ());
    cub::DoubleBuffer<std::uint32_t> v (values_[0].data (), values_[1].data ());
    std::size_t temp = 0;
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRadixSort::SortPairs (nullptr, temp, k, v, static_cast<int> (n), 0, end_bit, stream_));
    temp_.reserve (device_, temp);
    PCL_MULTIGPU_CUDA_CHECK (
        cub::DeviceRadixSort::SortPairs (temp_.data (), temp, k, v, static_cast<int> (n), 0, end_bit, stream_));
    if (k.Current () != keys_[0].data ()) std::swap (keys_[0], keys_[1]);
    if (v.Current () != values_[0].data ()) std::swap (values_[0], values_[1]);
  }

  /** \brief hostBoundingBox over the device's copy: the same box (minima and maxima do not depend on the
   *  order), zero bounds as +0. 56 bytes back. */
  void
  deviceBounds (const char* raw, std::size_t n, std::size_t stride, float bmin[3], float bmax[3], std::size_t& n_valid)
  {
    // Minima start above every ordered float, maxima below, the count at 0.
    unsigned long long h[7] = {~0ull, ~0ull, ~0ull, 0, 0, 0, 0};
    DeviceBuffer<unsigned long long> d (device_, 7);
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (d.data (), h, sizeof h, cudaMemcpyHostToDevice, stream_));
    if (n > 0) {
      boundsKernel<<<static_cast<unsigned> (std::min<std::size_t> (blocksFor (n), 4096)), kBlock, 0, stream_>>> (raw, stride, n, d.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("boundsKernel");
    }
    copy (h, d.data (), sizeof h);
    n_valid = static_cast<std::size_t> (h[6]);
    for (int a = 0; a < 3; ++a) {
      bmin[a] = n_valid ? orderedBitsFloat (static_cast<std::uint32_t> (h[a])) + 0.f : 0.f;
      bmax[a] = n_valid ? orderedBitsFloat (static_cast<std::uint32_t> (h[3 + a])) + 0.f : 0.f;
    }
  }

  void
  buildOnce (const char* raw, std::size_t n, std::size_t stride, const GridParams& params)
  {
    params_ = params;
    const std::size_t nv = params.n_valid;
    n_cells_ = 0;
    points_.reserve (device_, nv);
    if (n == 0) return;
    sortKeys (raw, n, stride, params);
    where_.reserve (device_, n);
    // The invalid points' entries ~0, as on the host grid (TaubinSmoother::result reads them).
    PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (where_.data (), 0xff, n * sizeof (std::uint32_t), stream_));
    if (nv) {
      gatherKernel<<<blocksFor (nv), kBlock, 0, stream_>>> (raw, stride, values_[0].data (), nv, points_.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("gatherKernel");
      whereKernel<<<blocksFor (nv), kBlock, 0, stream_>>> (points_.data (), nv, where_.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("whereKernel");
    }
    // Invalid points: sorted last; their indices, ascending, for the self-query rows.
    n_invalid_ = n - nv;
    invalid_.reserve (device_, n_invalid_);
    if (n_invalid_) {
      std::vector<std::uint32_t> inv (n_invalid_);
      copy (inv.data (), values_[0].data () + nv, n_invalid_ * sizeof (std::uint32_t));
      std::sort (inv.begin (), inv.end ());
      copyIn (invalid_.data (), inv.data (), n_invalid_ * sizeof (std::uint32_t));
    }
    if (nv == 0) return;
    // Occupied cells: run-length encode the sorted keys, then an exclusive scan of the run lengths.
    cell_keys_.reserve (device_, nv);
    counts_.reserve (device_, nv + 1);
    cell_start_.reserve (device_, nv + 1);
    runs_.reserve (device_, 1);
    std::size_t temp = 0;
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRunLengthEncode::Encode (nullptr, temp, keys_[0].data (), cell_keys_.data (), counts_.data (),
                                                               runs_.data (), static_cast<int> (nv), stream_));
    temp_.reserve (device_, std::max (temp, temp_.size ()));
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRunLengthEncode::Encode (temp_.data (), temp, keys_[0].data (), cell_keys_.data (),
                                                               counts_.data (), runs_.data (), static_cast<int> (nv), stream_));
    int runs = 0;
    copy (&runs, runs_.data (), sizeof (int));
    n_cells_ = static_cast<std::size_t> (runs);
    PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counts_.data () + n_cells_, 0, sizeof (std::uint32_t), stream_));
    temp = 0;
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (nullptr, temp, counts_.data (), cell_start_.data (),
                                                          static_cast<int> (n_cells_ + 1), stream_));
    temp_.reserve (device_, std::max (temp, temp_.size ()));
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (temp_.data (), temp, counts_.data (), cell_start_.data (),
                                                          static_cast<int> (n_cells_ + 1), stream_));
    dense_.release ();
    if (useDenseTable (params)) {
      const std::uint64_t size = denseTableSize (params);
      dense_.reserve (device_, size + 1);
      denseKernel<<<blocksFor (size + 1), kBlock, 0, stream_>>> (keys_[0].data (), static_cast<std::uint32_t> (nv), size,
                                                                  dense_.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("denseKernel");
    }
    sync ();
    // The build's scratch is not needed by the queries: give it back.
    keys_[0].release ();
    keys_[1].release ();
    values_[0].release ();
    values_[1].release ();
    counts_.release ();
    temp_.release ();
  }

  void
  upload (const QueryBatch& b, QueryArgs& a)
  {
    const std::size_t m = b.size ();
    qraw_.reserve (device_, m * b.stride);
    PCL_MULTIGPU_CUDA_CHECK (
        cudaMemcpyAsync (qraw_.data (), b.host + b.begin * b.stride, m * b.stride, cudaMemcpyHostToDevice, stream_));
    sync (); // so that the upload and the search are timed apart
    a.raw = qraw_.data ();
    a.stride = b.stride;
    a.n = m;
    a.self = false;
  }

  /** \brief Put the uploaded queries in cell order (same keys as the reference points). */
  void
  sortQueries (QueryArgs& a)
  {
    sortKeys (a.raw, a.n, a.stride, params_);
    a.order = values_[0].data ();
  }

  void
  prepareSelf (const QueryBatch& b, QueryArgs& a)
  {
    const std::size_t nv = params_.n_valid;
    a.self = true;
    a.row_base = b.begin;
    a.order = nullptr;
    a.n = nv;
    if (nv == 0 || (b.begin == 0 && b.end >= n_invalid_ + nv)) return; // none, or every sorted point in order
    // A sub-range: select the sorted positions whose reference index falls in it.
    values_[0].reserve (device_, nv);
    values_[1].reserve (device_, nv);
    flags_.reserve (device_, nv);
    runs_.reserve (device_, 1);
    iotaKernel<<<blocksFor (nv), kBlock, 0, stream_>>> (values_[0].data (), nv);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("iotaKernel");
    rangeFlagsKernel<<<blocksFor (nv), kBlock, 0, stream_>>> (points_.data (), nv, b.begin, b.end, flags_.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("rangeFlagsKernel");
    std::size_t temp = 0;
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceSelect::Flagged (nullptr, temp, values_[0].data (), flags_.data (), values_[1].data (),
                                                       runs_.data (), static_cast<int> (nv), stream_));
    temp_.reserve (device_, temp);
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceSelect::Flagged (temp_.data (), temp, values_[0].data (), flags_.data (),
                                                       values_[1].data (), runs_.data (), static_cast<int> (nv), stream_));
    int selected = 0;
    copy (&selected, runs_.data (), sizeof (int));
    a.order = values_[1].data ();
    a.n = static_cast<std::size_t> (selected);
  }

  Device device_;
  cudaStream_t stream_;
  GridParams params_;
  std::size_t n_cells_ = 0;
  std::size_t n_invalid_ = 0;
  DeviceBuffer<GridPoint> points_;
  DeviceBuffer<std::uint64_t> cell_keys_;
  DeviceBuffer<std::uint32_t> cell_start_;
  DeviceBuffer<std::uint32_t> dense_;
  DeviceBuffer<std::uint32_t> invalid_;
  DeviceBuffer<std::uint32_t> where_; ///< position in points_ of each input index
  // scratch, reused between calls
  DeviceBuffer<std::uint64_t> keys_[2];
  DeviceBuffer<std::uint32_t> values_[2];
  DeviceBuffer<std::uint32_t> counts_;
  DeviceBuffer<int> runs_;
  DeviceBuffer<char> temp_;
  DeviceBuffer<char> qraw_;
  DeviceBuffer<char> flags_;
  DeviceBuffer<std::uint64_t> scratch_;
};

} // namespace

std::unique_ptr<GridReplica>
makeCudaReplica (const DevicePool& pool, std::size_t i)
{
  return std::make_unique<CudaReplica> (pool, i);
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
