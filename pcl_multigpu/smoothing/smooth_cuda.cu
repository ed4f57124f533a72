// The CUDA backend of the Taubin smoother: one thread per point for the passes (memory-bound: the points
// are in cell order, so a point's neighbours are mostly in the same cache lines), CUB for the halo lists.
#include <cub/cub.cuh>

#include <vector>

#include "pcl_multigpu/knn/grid_replica.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/cuda_check.cuh"
#include "pcl_multigpu/smoothing/smooth_backend.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

constexpr int kSmoothBlock = 256;

inline unsigned
smoothBlocks (std::size_t n)
{
  return static_cast<unsigned> ((n + kSmoothBlock - 1) / kSmoothBlock);
}

__global__ void __launch_bounds__ (kSmoothBlock)
passKernel (const SmoothPoint* __restrict__ in, SmoothPoint* __restrict__ out, std::size_t begin, std::size_t n,
            const std::int64_t* __restrict__ offsets, const std::int32_t* __restrict__ nbr, float scale, float inv_sigma2)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t >= n) return;
  out[begin + t] = taubinUpdate (in, begin + t, nbr, offsets[t], offsets[t + 1], scale, inv_sigma2);
}

__global__ void
gatherKernel (const SmoothPoint* __restrict__ src, const std::uint32_t* __restrict__ idx, std::size_t n, SmoothPoint* __restrict__ dst)
{
  const std::size_t t = blockIdx.x * static_cast<std::size_t> (blockDim.x) + threadIdx.x;
  if (t < n) dst[t] = src[idx[t]];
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
  pass (const SmoothPoint* in, SmoothPoint* out, std::size_t begin, std::size_t end, const std::int64_t* offsets,
        const std::int32_t* nbr, float scale, float inv_sigma2) override
  {
    const std::size_t n = end - begin;
    if (!n) return;
    passKernel<<<smoothBlocks (n), kSmoothBlock, 0, stream_>>> (in, out, begin, n, offsets, nbr, scale, inv_sigma2);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("passKernel");
  }

  void
  gather (const SmoothPoint* src, const std::uint32_t* idx, std::size_t n, SmoothPoint* dst) override
  {
    if (!n) return;
    gatherKernel<<<smoothBlocks (n), kSmoothBlock, 0, stream_>>> (src, idx, n, dst);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("gatherKernel");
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
    if (!m) return;
    if (m >= (std::size_t (1) << 31)) throw InvalidArgument ("pcl_multigpu: too many Gabriel edges on one device (>= 2^31)");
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
