// Borůvka on one CUDA device: the steps of boruvka_kernel.h as kernels, atomicMin / atomicMax for the
// minima, the same rounds as the CPU backend (boruvka_cpu.cpp), so the same forest.
#include <algorithm>
#include <vector>

#include "pcl_multigpu/orientation/boruvka_backend.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/cuda_check.cuh"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

constexpr int kThreads = 256;
inline unsigned
grid (std::int64_t n)
{
  return static_cast<unsigned> ((n + kThreads - 1) / kThreads);
}
__device__ __forceinline__ std::int64_t
tid ()
{
  return blockIdx.x * static_cast<std::int64_t> (blockDim.x) + threadIdx.x;
}

__global__ void
initKernel (OrientGraph g, std::int32_t* comp, std::uint8_t* par)
{
  const std::int64_t x = tid ();
  if (x >= g.n) return;
  comp[x] = g.valid (x) ? static_cast<std::int32_t> (x) : -1;
  par[x] = 0;
}

__global__ void
fillKernel (unsigned long long* a, std::int64_t n, unsigned long long v)
{
  const std::int64_t x = tid ();
  if (x < n) a[x] = v;
}

__global__ void
edgeKernel (OrientGraph g, const std::int32_t* comp, unsigned long long* best)
{
  const std::int64_t e = tid ();
  if (e >= g.n * g.k) return;
  std::int64_t u, v;
  if (!g.edge (e, u, v)) return;
  const std::int32_t cu = comp[u], cv = comp[v];
  if (cu == cv) return;
  const unsigned long long key = g.key (e, u, v);
  atomicMin (best + cu, key);
  atomicMin (best + cv, key);
}

__global__ void
hookKernel (OrientGraph g, const std::int32_t* comp, const std::uint8_t* par, const unsigned long long* best, std::int32_t* hook,
            std::uint8_t* rel, int* hooks)
{
  const std::int64_t c = tid ();
  if (c >= g.n) return;
  hook[c] = static_cast<std::int32_t> (c);
  rel[c] = 0;
  if (comp[c] != c || best[c] == kNoEdge) return;
  const std::int64_t e = static_cast<std::int64_t> (best[c] & 0xffffffffull);
  std::int64_t u, v;
  g.edge (e, u, v);
  hook[c] = comp[u] == c ? comp[v] : comp[u];
  rel[c] = static_cast<std::uint8_t> ((g.dot (u, v) < 0.f) ^ par[u] ^ par[v]);
  atomicAdd (hooks, 1);
}

__global__ void
mutualKernel (std::int64_t n, const std::int32_t* hook, const std::uint8_t* rel, const unsigned long long* best, std::int32_t* hook2,
              std::uint8_t* rel2, unsigned long long* forest, int* n_forest)
{
  const std::int64_t c = tid ();
  if (c >= n) return;
  hook2[c] = hook[c];
  rel2[c] = rel[c];
  if (hook[c] != c && hook[hook[c]] == c && c < hook[c]) {
    hook2[c] = static_cast<std::int32_t> (c);
    rel2[c] = 0;
  }
  if (hook2[c] != c) forest[atomicAdd (n_forest, 1)] = best[c];
}

__global__ void
jumpKernel (std::int64_t n, const std::int32_t* hook2, const std::uint8_t* rel2, std::int32_t* hook, std::uint8_t* rel, int* changed)
{
  const std::int64_t c = tid ();
  if (c >= n) return;
  const std::int32_t h = hook2[c];
  hook[c] = hook2[h];
  rel[c] = rel2[c] ^ (h != c ? rel2[h] : 0);
  if (hook[c] != h) *changed = 1;
}

__global__ void
relabelKernel (std::int64_t n, std::int32_t* comp, std::uint8_t* par, const std::int32_t* hook2, const std::uint8_t* rel2)
{
  const std::int64_t x = tid ();
  if (x >= n) return;
  const std::int32_t c = comp[x];
  if (c < 0) return;
  par[x] ^= rel2[c];
  comp[x] = hook2[c];
}

__global__ void
anchorKernel (OrientGraph g, const std::int32_t* comp, const float* vp, unsigned long long* best)
{
  const std::int64_t x = tid ();
  if (x >= g.n || comp[x] < 0) return;
  atomicMax (best + comp[x], static_cast<unsigned long long> (anchorKey (g, x, vp)));
}

__global__ void
flipKernel (OrientGraph g, const std::int32_t* comp, const std::uint8_t* par, const float* vp, const unsigned long long* best,
            std::uint8_t* flip)
{
  const std::int64_t x = tid ();
  if (x >= g.n) return;
  flip[x] = 0;
  if (comp[x] < 0) return;
  const std::int64_t a = anchorNode (best[comp[x]]);
  flip[x] = static_cast<std::uint8_t> (par[x] ^ par[a] ^ (anchorWrong (g, a, vp) ? 1 : 0));
}

} // namespace

void
boruvkaCuda (const DevicePool& pool, const OrientGraph& host, const float* vp_host, BoruvkaOutput& out)
{
  const Device dev = pool.device (0);
  cudaStream_t stream = nullptr;
  // Runs on the first logical device's own thread, on its stream.
  pool.run ([&] (std::size_t i) {
    if (i != 0) return;
    stream = static_cast<cudaStream_t> (pool.stream (0));
    const std::int64_t n = host.n, m = host.n * host.k;
    auto up = [&] (void* d, const void* h, std::size_t bytes) {
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (d, h, bytes, cudaMemcpyHostToDevice, stream));
    };
    DeviceBuffer<std::int32_t> nbr (dev, static_cast<std::size_t> (m)), comp (dev, n), hook (dev, n), hook2 (dev, n);
    DeviceBuffer<float> normals (dev, 3 * n), points (dev, 3 * n), vp (dev, 3);
    DeviceBuffer<std::uint8_t> par (dev, n), rel (dev, n), rel2 (dev, n), flip (dev, n);
    DeviceBuffer<unsigned long long> best (dev, n), forest (dev, n);
    DeviceBuffer<int> counters (dev, 3);
    up (nbr.data (), host.nbr, m * sizeof (std::int32_t));
    up (normals.data (), host.normals, 3 * n * sizeof (float));
    up (points.data (), host.points, 3 * n * sizeof (float));
    if (vp_host) up (vp.data (), vp_host, 3 * sizeof (float));
    OrientGraph g = host;
    g.nbr = nbr.data ();
    g.normals = normals.data ();
    g.points = points.data ();
    const float* vpd = vp_host ? vp.data () : nullptr;
    initKernel<<<grid (n), kThreads, 0, stream>>> (g, comp.data (), par.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("initKernel");
    PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counters.data (), 0, 3 * sizeof (int), stream));
    out.rounds = 0;
    for (;;) {
      fillKernel<<<grid (n), kThreads, 0, stream>>> (best.data (), n, kNoEdge);
      edgeKernel<<<grid (m), kThreads, 0, stream>>> (g, comp.data (), best.data ());
      PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counters.data (), 0, sizeof (int), stream));
      hookKernel<<<grid (n), kThreads, 0, stream>>> (g, comp.data (), par.data (), best.data (), hook.data (), rel.data (),
                                                     counters.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("hookKernel");
      int hooks = 0;
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&hooks, counters.data (), sizeof (int), cudaMemcpyDeviceToHost, stream));
      PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream));
      if (hooks == 0) break;
      ++out.rounds;
      mutualKernel<<<grid (n), kThreads, 0, stream>>> (n, hook.data (), rel.data (), best.data (), hook2.data (), rel2.data (),
                                                       forest.data (), counters.data () + 1);
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("mutualKernel");
      for (int changed = 1; changed;) {
        PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counters.data () + 2, 0, sizeof (int), stream));
        jumpKernel<<<grid (n), kThreads, 0, stream>>> (n, hook2.data (), rel2.data (), hook.data (), rel.data (), counters.data () + 2);
        PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("jumpKernel");
        std::swap (hook, hook2);
        std::swap (rel, rel2);
        PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&changed, counters.data () + 2, sizeof (int), cudaMemcpyDeviceToHost, stream));
        PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream));
      }
      relabelKernel<<<grid (n), kThreads, 0, stream>>> (n, comp.data (), par.data (), hook2.data (), rel2.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("relabelKernel");
    }
    fillKernel<<<grid (n), kThreads, 0, stream>>> (best.data (), n, 0ull);
    anchorKernel<<<grid (n), kThreads, 0, stream>>> (g, comp.data (), vpd, best.data ());
    flipKernel<<<grid (n), kThreads, 0, stream>>> (g, comp.data (), par.data (), vpd, best.data (), flip.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("flipKernel");
    int n_forest = 0;
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&n_forest, counters.data () + 1, sizeof (int), cudaMemcpyDeviceToHost, stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream));
    out.comp.resize (static_cast<std::size_t> (n));
    out.flip.resize (static_cast<std::size_t> (n));
    out.forest.resize (static_cast<std::size_t> (n_forest));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out.comp.data (), comp.data (), n * sizeof (std::int32_t), cudaMemcpyDeviceToHost, stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out.flip.data (), flip.data (), n, cudaMemcpyDeviceToHost, stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out.forest.data (), forest.data (), n_forest * sizeof (std::uint64_t),
                                            cudaMemcpyDeviceToHost, stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream));
  });
  std::sort (out.forest.begin (), out.forest.end ());
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
