// The CUDA backend of kNN and radius search: the knn_kernel.h functors (a thread a query) and the warp
// search of knn_warp.cuh (a warp a query) over the staged queries of a CudaGrid, queries in cell order.
#include <cmath>

#include "pcl_multigpu/grid/grid_cuda.cuh"
#include "pcl_multigpu/knn/knn_backend.h"
#include "pcl_multigpu/knn/knn_cuda.cuh"
#include "pcl_multigpu/knn/knn_kernel.h"
#include "pcl_multigpu/knn/knn_warp.cuh"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

__device__ __forceinline__ void
writeRow (const KnnList& list, std::size_t row, std::int32_t* out_i, float* out_d, std::int32_t* out_c)
{
  list.write (out_i + row * static_cast<std::size_t> (list.k), out_d + row * static_cast<std::size_t> (list.k));
  out_c[row] = list.count;
}

/** \brief One thread per query, the candidate list in local memory (K >= k). */
template <int K>
__global__ void __launch_bounds__ (kBlock)
knnKernel (GridView g, StagedQueries a, int k, float cap2, std::int32_t* out_i, float* out_d, std::int32_t* out_c)
{
  const std::size_t t = threadItem ();
  if (t >= a.n) return;
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  std::uint64_t keys[K];
  KnnList list{keys, k, 0};
  knnSearch (g, q[0], q[1], q[2], cap2, list);
  writeRow (list, row, out_i, out_d, out_c);
}

/** \brief One warp per query, the candidate list in registers (32 R >= k): knn_warp.cuh. */
template <int R>
__global__ void __launch_bounds__ (kWarpBlock)
knnWarpKernel (GridView g, StagedQueries a, int k, float cap2, std::int32_t* out_i, float* out_d, std::int32_t* out_c)
{
  const std::size_t t = warpItem ();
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

/** \brief Large k: the candidate list lives in a global scratch row per thread. */
__global__ void __launch_bounds__ (kBlock)
knnKernelGlobal (GridView g, StagedQueries a, int k, float cap2, std::uint64_t* scratch, std::int32_t* out_i, float* out_d,
                 std::int32_t* out_c)
{
  const std::size_t t = threadItem ();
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
  const std::size_t t = threadItem ();
  if (t >= n_invalid) return;
  const std::size_t i = invalid[t];
  if (i < begin || i >= end) return;
  const KnnList empty{nullptr, k, 0};
  writeRow (empty, i - begin, out_i, out_d, out_c);
}

__global__ void
radiusCountKernel (GridView g, StagedQueries a, float radius, std::uint32_t* counts)
{
  const std::size_t t = threadItem ();
  if (t >= a.n) return;
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  counts[row] = radiusCount (g, q[0], q[1], q[2], radius);
}

__global__ void
radiusFillKernel (GridView g, StagedQueries a, float radius, const std::int64_t* offsets, std::int32_t* idx, float* d2)
{
  const std::size_t t = threadItem ();
  if (t >= a.n) return;
  float q[3];
  const std::size_t row = loadQuery (g, a, t, q);
  radiusFill (g, q[0], q[1], q[2], radius, idx + offsets[row], d2 + offsets[row]);
}

/** \brief A host batch staged in cell order (radius queries always go in cell order). */
StagedQueries
stageSorted (CudaGrid& grid, const QueryBatch& b)
{
  QueryBatch sorted = b;
  sorted.cell_order = true;
  StagedQueries a;
  grid.stage (sorted, a);
  return a;
}

/** \brief idx[i] = labels[idx[i]] where idx[i] >= 0. */
struct RelabelOp
{
  std::int32_t* idx;
  const std::int32_t* labels;
  __device__ void
  operator() (std::size_t i) const
  {
    const std::int32_t v = idx[i];
    if (v >= 0) idx[i] = labels[v];
  }
};

} // namespace

void
relabelRowsCuda (DeviceGrid& dg, std::int32_t* idx, std::size_t n, const std::int32_t* labels)
{
  CudaGrid& grid = static_cast<CudaGrid&> (dg);
  parallelFor (grid.stream (), n, RelabelOp{idx, labels});
}

void
launchKnnRows (CudaGrid& grid, const StagedQueries& a, int k, float cap2, KnnKernel kernel, std::int32_t* idx, float* d2,
               std::int32_t* counts)
{
  if (a.n == 0) return;
  const GridView g = grid.view ();
  const cudaStream_t s = grid.stream ();
  const unsigned blocks = blocksFor (a.n);
  const unsigned wblocks = warpBlocksFor (a.n);
  const bool warp = kernel == KnnKernel::Warp;
  if (warp && k <= 32) knnWarpKernel<1><<<wblocks, kWarpBlock, 0, s>>> (g, a, k, cap2, idx, d2, counts);
  else if (warp && k <= 64) knnWarpKernel<2><<<wblocks, kWarpBlock, 0, s>>> (g, a, k, cap2, idx, d2, counts);
  else if (warp && k <= 128) knnWarpKernel<4><<<wblocks, kWarpBlock, 0, s>>> (g, a, k, cap2, idx, d2, counts);
  else if (k <= 8) knnKernel<8><<<blocks, kBlock, 0, s>>> (g, a, k, cap2, idx, d2, counts);
  else if (k <= 16) knnKernel<16><<<blocks, kBlock, 0, s>>> (g, a, k, cap2, idx, d2, counts);
  else if (k <= 32) knnKernel<32><<<blocks, kBlock, 0, s>>> (g, a, k, cap2, idx, d2, counts);
  else if (k <= 64) knnKernel<64><<<blocks, kBlock, 0, s>>> (g, a, k, cap2, idx, d2, counts);
  else if (k <= 128) knnKernel<128><<<blocks, kBlock, 0, s>>> (g, a, k, cap2, idx, d2, counts);
  else {
    std::uint64_t* scratch = grid.workspace<std::uint64_t> (a.n * static_cast<std::size_t> (k));
    knnKernelGlobal<<<blocks, kBlock, 0, s>>> (g, a, k, cap2, scratch, idx, d2, counts);
  }
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("knnKernel");
}

std::size_t
knnBytesPerQueryCuda (const DeviceGrid& g, std::size_t stride, int k)
{
  // The staged queries and their sort, CUB's temporary storage; the scratch list for k > 128.
  return g.queryBytesPerQuery (stride, true) + 24 + (k > 128 ? 8 * static_cast<std::size_t> (k) : 0);
}

void
knnRowsCuda (DeviceGrid& dg, const QueryBatch& b, int k, float cap2, KnnKernel kernel, std::int32_t* idx, float* d2, std::int32_t* counts)
{
  CudaGrid& grid = static_cast<CudaGrid&> (dg);
  grid.timings = GridTimings{};
  if (b.size () == 0) return;
  const double t0 = nowMs ();
  StagedQueries a;
  grid.stage (b, a);
  launchKnnRows (grid, a, k, cap2, kernel, idx, d2, counts);
  if (b.self && grid.invalidCount () > 0) {
    invalidRowsKernel<<<blocksFor (grid.invalidCount ()), kBlock, 0, grid.stream ()>>> (grid.invalid (), grid.invalidCount (), b.begin,
                                                                                         b.end, k, idx, d2, counts);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("invalidRowsKernel");
  }
  grid.sync ();
  grid.timings.search_ms = nowMs () - t0 - grid.timings.upload_ms;
  grid.timings.scratch_bytes = grid.scratchBytes ();
}

void
radiusCountsCuda (DeviceGrid& dg, const QueryBatch& b, float radius, std::uint32_t* counts)
{
  CudaGrid& grid = static_cast<CudaGrid&> (dg);
  if (b.size () == 0) return;
  const StagedQueries a = stageSorted (grid, b);
  radiusCountKernel<<<blocksFor (a.n), kBlock, 0, grid.stream ()>>> (grid.view (), a, radius, counts);
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("radiusCountKernel");
  grid.sync ();
}

void
radiusRowsCuda (DeviceGrid& dg, const QueryBatch& b, float radius, const std::int64_t* offsets, std::int32_t* idx, float* d2)
{
  CudaGrid& grid = static_cast<CudaGrid&> (dg);
  if (b.size () == 0) return;
  const StagedQueries a = stageSorted (grid, b);
  radiusFillKernel<<<blocksFor (a.n), kBlock, 0, grid.stream ()>>> (grid.view (), a, radius, offsets, idx, d2);
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("radiusFillKernel");
  grid.sync ();
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
