// The CUDA backend of the normals: normalOfQuery (normal_search.h) a thread a query, or for kNN
// neighbourhoods a warp a query over the warp kNN's list (knn_warp.cuh), over a CudaGrid's staged queries.
#include <cmath>

#include "pcl_multigpu/grid/grid_cuda.cuh"
#include "pcl_multigpu/knn/knn_warp.cuh"
#include "pcl_multigpu/normals/normal_search.h"
#include "pcl_multigpu/normals/normals_backend.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

__global__ void
invalidNormalsKernel (const std::uint32_t* invalid, std::size_t n_invalid, std::size_t begin, std::size_t end, float* out)
{
  const std::size_t t = threadItem ();
  if (t >= n_invalid) return;
  const std::size_t i = invalid[t];
  if (i < begin || i >= end) return;
  reinterpret_cast<float4*> (out)[i - begin] = make_float4 (NAN, NAN, NAN, NAN);
}

/** \brief One thread per query: neighbourhood, covariance and eigenvector fused (K >= k). */
template <int K>
__global__ void __launch_bounds__ (kBlock)
normalsKernel (GridView g, const std::uint32_t* where, StagedQueries a, int k, float radius, float vx, float vy, float vz, float* out)
{
  const std::size_t t = threadItem ();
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
normalsWarpKernel (GridView g, const std::uint32_t* where, StagedQueries a, int k, float radius, float vx, float vy, float vz, float* out)
{
  const std::size_t t = warpItem ();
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
normalsKernelGlobal (GridView g, const std::uint32_t* where, StagedQueries a, int k, float radius, float vx, float vy, float vz,
                     std::uint64_t* scratch, float* out)
{
  const std::size_t t = threadItem ();
  if (t >= a.n) return;
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  KnnList list{scratch + t * static_cast<std::size_t> (k), k, 0};
  const float vp[3] = {vx, vy, vz};
  float r[4];
  normalOfQuery (g, where, q[0], q[1], q[2], k, radius, vp, list, r);
  reinterpret_cast<float4*> (out)[row] = make_float4 (r[0], r[1], r[2], r[3]);
}

} // namespace

void
normalRowsCuda (DeviceGrid& dg, const QueryBatch& b, int k, float radius, const float vp[3], float* out)
{
  CudaGrid& grid = static_cast<CudaGrid&> (dg);
  grid.timings = GridTimings{};
  if (b.size () == 0) return;
  const double t0 = nowMs ();
  const cudaStream_t s = grid.stream ();
  QueryBatch sorted = b; // host normals always go in cell order
  sorted.cell_order = true;
  StagedQueries a;
  grid.stage (sorted, a);
  if (b.self && grid.invalidCount () > 0) { // rows of the non-finite points: NaN
    invalidNormalsKernel<<<blocksFor (grid.invalidCount ()), kBlock, 0, s>>> (grid.invalid (), grid.invalidCount (), b.begin, b.end, out);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("invalidNormalsKernel");
  }
  const GridView g = grid.view ();
  const std::uint32_t* where = grid.positions ();
  const unsigned blocks = blocksFor (a.n);
  const unsigned wblocks = warpBlocksFor (a.n);
  if (a.n > 0) {
    const bool warp = k > 0;
    if (warp && k <= 32) normalsWarpKernel<1><<<wblocks, kWarpBlock, 0, s>>> (g, where, a, k, radius, vp[0], vp[1], vp[2], out);
    else if (warp && k <= 64) normalsWarpKernel<2><<<wblocks, kWarpBlock, 0, s>>> (g, where, a, k, radius, vp[0], vp[1], vp[2], out);
    else if (warp && k <= 128) normalsWarpKernel<4><<<wblocks, kWarpBlock, 0, s>>> (g, where, a, k, radius, vp[0], vp[1], vp[2], out);
    else if (k <= 16) normalsKernel<16><<<blocks, kBlock, 0, s>>> (g, where, a, k, radius, vp[0], vp[1], vp[2], out);
    else if (k <= 32) normalsKernel<32><<<blocks, kBlock, 0, s>>> (g, where, a, k, radius, vp[0], vp[1], vp[2], out);
    else if (k <= 64) normalsKernel<64><<<blocks, kBlock, 0, s>>> (g, where, a, k, radius, vp[0], vp[1], vp[2], out);
    else if (k <= 128) normalsKernel<128><<<blocks, kBlock, 0, s>>> (g, where, a, k, radius, vp[0], vp[1], vp[2], out);
    else {
      std::uint64_t* scratch = grid.workspace<std::uint64_t> (a.n * static_cast<std::size_t> (k));
      normalsKernelGlobal<<<blocks, kBlock, 0, s>>> (g, where, a, k, radius, vp[0], vp[1], vp[2], scratch, out);
    }
  }
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("normalsKernel");
  grid.sync ();
  grid.timings.search_ms = nowMs () - t0 - grid.timings.upload_ms;
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
