// The CUDA backend of the Gabriel rows: the k + 1 nearest by the warp kNN (knn_cuda.cuh), then the
// elliptic Gabriel test of gabriel_kernel.h by a warp or a thread a point, compacted into CSR rows.
#include <cub/cub.cuh>

#include <algorithm>
#include <cmath>
#include <type_traits>

#include "pcl_multigpu/grid/grid_cuda.cuh"
#include "pcl_multigpu/knn/knn_cuda.cuh"
#include "pcl_multigpu/knn/knn_warp.cuh"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/smoothing/gabriel_rows.h"
#include "pcl_multigpu/smoothing/gabriel_search.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

/** \brief Elliptic Gabriel rows of n sorted points from position begin: rows of width k, counts, lengths.
 *  K >= k + 1 entries of scratch per thread (local memory). */
template <int K>
__global__ void __launch_bounds__ (kBlock)
gabrielKernel (GridView g, const std::uint32_t* where, std::size_t begin, std::size_t n, int k, float alpha2,
               std::int32_t* rows, std::int64_t* counts, float* lens)
{
  const std::size_t t = threadItem ();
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
 *  count[t] of them; GabrielKernel::ThreadTest): the thread-a-point search of gabrielKernel is most of the
 *  build (the thread-per-query kNN takes ~4x the warp one's time, bench/NOTES-knn.md). The same rows. */
template <int K>
__global__ void __launch_bounds__ (kBlock)
gabrielListKernel (GridView g, const std::uint32_t* where, std::size_t begin, std::size_t n, int k, float alpha2,
                   const std::int32_t* nearest, const std::int32_t* count, std::int32_t* rows, std::int64_t* counts, float* lens)
{
  const std::size_t t = threadItem ();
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

/** \brief gabrielListKernel's rows by a warp a point (GabrielKernel::WarpTest, the default): lane l holds the point's candidates e = l, l + 32, ... of its k + 1 nearest (R slots, 32 R >= k +
 *  1), so their coordinates stay in registers where a thread a point keeps 3 x 64 floats in local memory.
 *  The candidates are numbered as gabrielRowFrom numbers them (in list order, the point itself left out,
 *  the first k), and candidate e is tested, with ellipticGabriel's arithmetic, against each candidate
 *  before it, broadcast by shuffles: the same verdicts, so the same rows in the same order, and the same
 *  float sum of the kept lengths (added in row order, alike in every lane; lane 0 writes it). */
template <int R>
__global__ void __launch_bounds__ (kWarpBlock)
gabrielWarpListKernel (GridView g, const std::uint32_t* where, std::size_t begin, std::size_t n, int k, float alpha2,
                       const std::int32_t* nearest, const std::int32_t* count, std::int32_t* rows, std::int64_t* counts, float* lens)
{
  const std::size_t t = warpItem ();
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
  const std::size_t t = threadItem ();
  if (t >= n) return;
  const std::int64_t o = base + off[t];
  const std::int32_t* row = rows + t * static_cast<std::size_t> (k);
  for (std::int64_t e = 0; e < counts[t]; ++e) nbr[o + e] = row[e];
  offsets[t + 1] = o + counts[t];
}

__global__ void
exportKernel (const GridPoint* points, std::size_t begin, std::size_t own, const std::uint32_t* halo, std::size_t halo_n, float cx, float cy,
              float cz, SmoothPoint* out)
{
  const std::size_t t = threadItem ();
  if (t >= own + halo_n) return;
  const GridPoint p = points[t < own ? begin + t : halo[t - own]];
  out[t] = SmoothPoint{p.x - cx, p.y - cy, p.z - cz, 0.f};
}

/** \brief The row lengths lens[0, m) binned as ExactFloatSum::add bins them (each float's 24-bit mantissa
 *  into its exponent's 64-bit integer), added into bins: integer additions, so the bins are the host's
 *  whatever the order. A warp's lanes of one exponent add their mantissas first (at most 32 x 2^24 < 2^32),
 *  its leader into the block's bins, then the block's bins into the chunk's. Every lane of a warp takes the
 *  same number of steps (the warp-wide intrinsics see all 32); a lane past m, a negative, infinite or NaN
 *  length adds nothing, as on the host. */
__global__ void
lengthBinsKernel (const float* __restrict__ lens, std::size_t m, unsigned long long* __restrict__ bins)
{
  constexpr unsigned kNone = 255; // ExactFloatSum::kBins: no bin
  __shared__ unsigned long long sb[ExactFloatSum::kBins];
  for (unsigned e = threadIdx.x; e < ExactFloatSum::kBins; e += blockDim.x) sb[e] = 0;
  __syncthreads ();
  const unsigned lane = threadIdx.x & 31u;
  const std::size_t stride = static_cast<std::size_t> (gridDim.x) * blockDim.x;
  for (std::size_t i0 = static_cast<std::size_t> (blockIdx.x) * blockDim.x + (threadIdx.x & ~31u); i0 < m; i0 += stride) {
    const std::size_t i = i0 + lane;
    unsigned e = kNone, v = 0;
    if (i < m) {
      const unsigned u = __float_as_uint (lens[i]);
      const unsigned ex = u >> 23; // with the sign bit: >= 256 for a negative value
      if (ex < kNone) {
        e = ex;
        v = ex ? ((u & 0x7fffffu) | 0x800000u) : (u & 0x7fffffu);
      }
    }
    const unsigned peers = __match_any_sync (0xffffffffu, e);
    const unsigned sum = __reduce_add_sync (peers, v);
    if (e != kNone && sum && lane == static_cast<unsigned> (__ffs (peers) - 1)) atomicAdd (&sb[e], static_cast<unsigned long long> (sum));
  }
  __syncthreads ();
  for (unsigned e = threadIdx.x; e < ExactFloatSum::kBins; e += blockDim.x)
    if (sb[e]) atomicAdd (&bins[e], sb[e]);
}

} // namespace

namespace {

/** \brief The rows of sorted positions [b, b + m) into rows / counts / lens (a chunk of gabrielRowsCuda):
 *  the k + 1 nearest by the warp kNN into near_* first, then the test by a warp or a thread a point
 *  (kernel), or the thread-a-point search and test at once (ThreadSearch). */
void
gabrielChunk (CudaGrid& grid, std::size_t b, std::size_t m, int k, float alpha2, GabrielKernel kernel, DeviceBuffer<std::int32_t>& near_i,
              DeviceBuffer<float>& near_d, DeviceBuffer<std::int32_t>& near_c, DeviceBuffer<std::int32_t>& rows,
              DeviceBuffer<std::int64_t>& counts, DeviceBuffer<float>& lens)
{
  const cudaStream_t stream = grid.stream ();
  const std::uint32_t* where = grid.positions ();
  const GridView g = grid.view ();
  const bool lists = kernel != GabrielKernel::ThreadSearch;
  const bool warp_test = kernel == GabrielKernel::WarpTest;
  const unsigned blocks = blocksFor (m);
  // The kernels' scratch for K >= k + 1 entries.
  auto byK = [k] (auto launch) {
    if (k < 16) launch (std::integral_constant<int, 16> ());
    else if (k < 32) launch (std::integral_constant<int, 32> ());
    else if (k < 64) launch (std::integral_constant<int, 64> ());
    else launch (std::integral_constant<int, 128> ());
  };
  if (lists) {
    const int k1 = k + 1;
    const unsigned wblocks = warpBlocksFor (m);
    launchKnnRows (grid, sortedRange (b, m), k1, INFINITY, KnnKernel::Warp, near_i.data (), near_d.data (), near_c.data ());
    if (warp_test) {
      auto test = [&] (auto R) {
        gabrielWarpListKernel<decltype (R)::value><<<wblocks, kWarpBlock, 0, stream>>> (g, where, b, m, k, alpha2, near_i.data (),
                                                                                           near_c.data (), rows.data (), counts.data (), lens.data ());
      };
      if (k1 <= 32) test (std::integral_constant<int, 1> ());
      else if (k1 <= 64) test (std::integral_constant<int, 2> ());
      else test (std::integral_constant<int, 4> ());
    } else
      byK ([&] (auto K) {
        gabrielListKernel<decltype (K)::value><<<blocks, kBlock, 0, stream>>> (g, where, b, m, k, alpha2, near_i.data (), near_c.data (),
                                                                                rows.data (), counts.data (), lens.data ());
      });
  } else {
    byK ([&] (auto K) {
      gabrielKernel<decltype (K)::value><<<blocks, kBlock, 0, stream>>> (g, where, b, m, k, alpha2, rows.data (), counts.data (), lens.data ());
    });
  }
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("gabrielKernel");
}

} // namespace

ExactFloatSum
gabrielRowsCuda (DeviceGrid& dg, std::size_t begin, std::size_t end, int k, float alpha, std::size_t budget, GabrielKernel kernel,
                 DeviceBuffer<std::int64_t>& offsets, DeviceBuffer<std::int32_t>& nbr)
{
  CudaGrid& grid = static_cast<CudaGrid&> (dg);
  const cudaStream_t stream = grid.stream ();
  DeviceBuffer<char> temp;
  const std::size_t n = end - begin, kk = static_cast<std::size_t> (std::max (k, 0));
  if (k > 127) throw InvalidArgument ("pcl_multigpu: elliptic Gabriel neighbourhoods support k <= 127 on CUDA");
  offsets.reserve (grid.device (), n + 1);
  PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (offsets.data (), 0, sizeof (std::int64_t), stream));
  const float alpha2 = alpha * alpha;
  // The k + 1 nearest by the warp kNN first, then the test: the same rows, and 8 (k + 1) + 4 bytes a point
  // more for the lists (bench/NOTES-smoothing.md has the times of the three ways).
  const bool lists = kernel != GabrielKernel::ThreadSearch;
  const std::size_t per_point = 4 * kk + 40 + (lists ? 8 * (kk + 1) + 4 : 0);
  const std::size_t chunk = std::min<std::size_t> (std::max<std::size_t> (1 << 16, budget / per_point), std::size_t (1) << 28);
  DeviceBuffer<std::int32_t> near_i, near_c;
  DeviceBuffer<float> near_d;
  if (lists && k > 0) {
    const std::size_t rows_max = std::min (chunk, std::max<std::size_t> (n, 1));
    near_i.reserve (grid.device (), rows_max * (kk + 1));
    near_d.reserve (grid.device (), rows_max * (kk + 1));
    near_c.reserve (grid.device (), rows_max);
  }
  DeviceBuffer<std::int32_t> rows (grid.device (), std::min (chunk, std::max<std::size_t> (n, 1)) * std::max<std::size_t> (kk, 1));
  DeviceBuffer<std::int64_t> counts (grid.device (), std::min (chunk, std::max<std::size_t> (n, 1)));
  DeviceBuffer<std::int64_t> off (grid.device (), std::min (chunk, std::max<std::size_t> (n, 1)));
  DeviceBuffer<float> lens (grid.device (), std::min (chunk, std::max<std::size_t> (n, 1)));
  // The rows' lengths binned exactly on the device (lengthBinsKernel), the bins brought back once.
  DeviceBuffer<unsigned long long> bins (grid.device (), ExactFloatSum::kBins);
  PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (bins.data (), 0, ExactFloatSum::kBins * sizeof (unsigned long long), stream));
  nbr.release (); // sized from the first chunk's count (every chunk's, when one holds every row)
  std::size_t used = 0;
  ExactFloatSum total;
  for (std::size_t c0 = 0; c0 < n && k > 0; c0 += chunk) {
    const std::size_t m = std::min (chunk, n - c0);
    const std::size_t b = begin + c0;
    gabrielChunk (grid, b, m, k, alpha2, kernel, near_i, near_d, near_c, rows, counts, lens);
    std::size_t temp_bytes = 0;
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (nullptr, temp_bytes, counts.data (), off.data (), static_cast<int> (m), stream));
    temp.reserve (grid.device (), temp_bytes);
    PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (temp.data (), temp_bytes, counts.data (), off.data (), static_cast<int> (m), stream));
    std::int64_t last[2] = {0, 0};
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&last[0], off.data () + m - 1, sizeof (std::int64_t), cudaMemcpyDeviceToHost, stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&last[1], counts.data () + m - 1, sizeof (std::int64_t), cudaMemcpyDeviceToHost, stream));
    lengthBinsKernel<<<static_cast<unsigned> (std::min<std::size_t> (blocksFor (m), 2048)), kBlock, 0, stream>>> (lens.data (), m, bins.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("lengthBinsKernel");
    grid.sync ();
    const std::size_t added = static_cast<std::size_t> (last[0] + last[1]);
    if (used + added > nbr.size ()) {
      // Grow, keeping what is there: to what the rows so far say the whole range needs (2% more), or
      // exactly on the last chunk. (Doubling took up to twice the edges, beside the old array.)
      const std::size_t done = c0 + m;
      const std::size_t guess = done >= n ? used + added
                                          : static_cast<std::size_t> (1.02 * static_cast<double> (used + added) * static_cast<double> (n) /
                                                                      static_cast<double> (done));
      DeviceBuffer<std::int32_t> bigger (grid.device (), std::max (used + added, guess));
      if (used) PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (bigger.data (), nbr.data (), used * sizeof (std::int32_t), cudaMemcpyDeviceToDevice, stream));
      grid.sync ();
      nbr = std::move (bigger);
    }
    compactKernel<<<blocksFor (m), kBlock, 0, stream>>> (rows.data (), k, counts.data (), off.data (), m,
                                                   static_cast<std::int64_t> (used), nbr.data (), offsets.data () + c0);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("compactKernel");
    used += added;
  }
  if (k <= 0 && n) PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (offsets.data (), 0, (n + 1) * sizeof (std::int64_t), stream));
  std::uint64_t host_bins[ExactFloatSum::kBins];
  PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (host_bins, bins.data (), sizeof host_bins, cudaMemcpyDeviceToHost, stream));
  grid.sync ();
  for (std::size_t e = 0; e < ExactFloatSum::kBins; ++e) total.bins ()[e] += host_bins[e];
  nbr.reserve (grid.device (), used); // size() = the edges (no reallocation)
  return total;
}

void
exportPointsCuda (DeviceGrid& dg, const float centre[3], std::size_t begin, std::size_t end, const std::uint32_t* halo, std::size_t halo_n,
                  SmoothPoint* out)
{
  CudaGrid& grid = static_cast<CudaGrid&> (dg);
  const std::size_t m = end - begin + halo_n;
  if (!m) return;
  exportKernel<<<blocksFor (m), kBlock, 0, grid.stream ()>>> (grid.view ().points, begin, end - begin, halo, halo_n, centre[0], centre[1],
                                                              centre[2], out);
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("exportKernel");
  grid.sync ();
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
