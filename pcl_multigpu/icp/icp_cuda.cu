// The CUDA backend of the ICP sums: one thread per point, a CUDA block per reduction block (warp
// shuffles, then the warps in order: a fixed pattern), then each unit's blocks in order.
#include <vector>

#include "pcl_multigpu/icp/icp_backend.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/cuda_check.cuh"
#include "pcl_multigpu/runtime/launch.cuh"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

static_assert (kIcpBlock == 256, "the block reduction assumes 8 warps");

template <int N>
__global__ void __launch_bounds__ (kIcpBlock)
icpBlockKernel (IcpArgs a, std::size_t begin, std::size_t n, bool reverse, double* block_sums)
{
  __shared__ double sh[kIcpBlock / 32][N];
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (kIcpBlock) + threadIdx.x;
  double v[N];
  for (int c = 0; c < N; ++c) v[c] = 0.0;
  if (t < n) {
    IcpPair pair;
    if (reverse ? icpReverse (a, begin + t, pair) : icpForward (a, begin + t, pair)) icpTerms (pair, N == kIcpPlaneSums, v);
  }
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  for (int c = 0; c < N; ++c) {
    double x = v[c];
    for (int off = 16; off > 0; off >>= 1) x += __shfl_down_sync (0xffffffffu, x, off);
    if (lane == 0) sh[warp][c] = x;
  }
  __syncthreads ();
  if (threadIdx.x < N) {
    double x = 0.0;
    for (int w = 0; w < kIcpBlock / 32; ++w) x += sh[w][threadIdx.x];
    block_sums[blockIdx.x * static_cast<std::size_t> (N) + threadIdx.x] = x;
  }
}

template <int N>
__global__ void
icpUnitKernel (const double* block_sums, std::size_t blocks, std::size_t units, double* unit_sums)
{
  const std::size_t i = threadItem ();
  if (i >= units * N) return;
  const std::size_t u = i / N, c = i % N;
  double x = 0.0;
  for (std::size_t b = u * kIcpUnit; b < blocks && b < (u + 1) * kIcpUnit; ++b) x += block_sums[b * N + c];
  unit_sums[i] = x;
}

template <int N>
void
sumRange (const IcpArgs& a, const Range& r, bool reverse, const Device& dev, cudaStream_t stream, double* host_out, DeviceBuffer<double>& scratch)
{
  const std::size_t blocks = blocksFor (r.size (), kIcpBlock), units = icpUnits (r.size ());
  if (scratch.size () < (blocks + units) * N) scratch.reserve (dev, (blocks + units) * N);
  double* bs = scratch.data ();
  double* us = bs + blocks * N;
  icpBlockKernel<N><<<static_cast<unsigned> (blocks), kIcpBlock, 0, stream>>> (a, r.begin, r.size (), reverse, bs);
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("icpBlockKernel");
  icpUnitKernel<N><<<blocksFor (units * N, kBlock), kBlock, 0, stream>>> (bs, blocks, units, us);
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("icpUnitKernel");
  PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (host_out, us, units * N * sizeof (double), cudaMemcpyDeviceToHost, stream));
  PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream));
}

} // namespace

void
icpSumsCuda (const DevicePool& pool, std::size_t d, const IcpArgs& a, const Range& fwd, const Range& rev, std::vector<double>& out,
             DeviceBuffer<double>& scratch)
{
  const Device& dev = pool.device (d);
  PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev.ordinal));
  cudaStream_t stream = static_cast<cudaStream_t> (pool.stream (d));
  const int sums = a.plane ? kIcpPlaneSums : kIcpPointSums;
  const std::size_t uf = icpUnits (fwd.size ()), ur = icpUnits (rev.size ());
  out.assign ((uf + ur) * static_cast<std::size_t> (sums), 0.0);
  if (fwd.size ()) {
    if (a.plane) sumRange<kIcpPlaneSums> (a, fwd, false, dev, stream, out.data (), scratch);
    else sumRange<kIcpPointSums> (a, fwd, false, dev, stream, out.data (), scratch);
  }
  if (rev.size ()) {
    if (a.plane) sumRange<kIcpPlaneSums> (a, rev, true, dev, stream, out.data () + uf * sums, scratch);
    else sumRange<kIcpPointSums> (a, rev, true, dev, stream, out.data () + uf * sums, scratch);
  }
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
