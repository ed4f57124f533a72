// Borůvka on the pool's CUDA devices: the steps of boruvka_kernel.h as kernels, atomicMin / atomicMax for
// the minima, the same rounds as the CPU backend (boruvka_cpu.cpp), so the same forest. Multi-device (the
// paper's future work): each logical device finds the lightest edge of every component over its range of
// the edge list; device 0 merges the minima (an elementwise min, the same whatever the split), hooks,
// jumps and relabels, and sends the new component labels back to the others for the next round.
#include <cub/cub.cuh>

#include <algorithm>
#include <vector>

#include "pcl_multigpu/orientation/boruvka_backend.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/cuda_check.cuh"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/launch.cuh"
#include "pcl_multigpu/runtime/host_memory.h"
#include "pcl_multigpu/runtime/trace.h"
#include "pcl_multigpu/grid/device_grid.h" // nowMs
#include "pcl_multigpu/knn/knn_index_access.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

constexpr int kThreads = 256;
inline unsigned
grid (std::int64_t n)
{
  return blocksFor (static_cast<std::size_t> (n), kThreads);
}
__device__ __forceinline__ std::int64_t
tid ()
{
  return static_cast<std::int64_t> (threadItem ());
}

__global__ void
fillKernel (unsigned long long* a, std::int64_t n, unsigned long long v)
{
  const std::int64_t x = tid ();
  if (x < n) a[x] = v;
}

/** \brief The grid's sorted points back in their input order (xyz rows). */
__global__ void
scatterPointsKernel (const GridPoint* sorted, std::int64_t nv, float* points)
{
  const std::int64_t j = tid ();
  if (j >= nv) return;
  const GridPoint q = sorted[j];
  float* o = points + 3 * static_cast<std::int64_t> (q.index);
  o[0] = q.x;
  o[1] = q.y;
  o[2] = q.z;
}

__global__ void
initCompKernel (OrientGraph g, std::int32_t* comp)
{
  const std::int64_t x = tid ();
  if (x < g.n) comp[x] = g.valid (x) ? static_cast<std::int32_t> (x) : -1;
}

__global__ void
minKernel (unsigned long long* a, const unsigned long long* b, std::int64_t n)
{
  const std::int64_t x = tid ();
  if (x < n && b[x] < a[x]) a[x] = b[x];
}

/** \brief Once: the weight bits of every edge [begin, end) (rows[e - begin] its other end), ~0 for no edge
 *  (no neighbour, a self loop, an invalid end). The rounds then read 4 sequential bytes an edge instead of
 *  both ends' normals. */
__global__ void
weightKernel (OrientGraph g, const std::int32_t* rows, std::int64_t begin, std::int64_t end, std::uint32_t* w)
{
  const std::int64_t e = begin + tid ();
  if (e >= end) return;
  const std::int64_t u = e / g.k, v = rows[e - begin];
  w[e - begin] = g.isEdge (u, v) ? static_cast<std::uint32_t> (g.key (e, u, v) >> 32) : ~0u;
}

/** \brief The lightest outgoing edge of every component over this device's edges [begin, end), whose rows
 *  are rows[l] and weight bits w[l] (l = e - begin). The edges visited: live[i] for i < n_live, or with
 *  live null every l < n_live (the first round). A plain read first: best only decreases, so a stale value
 *  costs an atomic, never a missed minimum (most edges lose to the component's current best). With `next`
 *  the edges still between two components are written to it, in order within a block, their count added to
 *  *n_next: the edges inside a component never count again, so a later round reads only those (the list
 *  written in round r, read in round r + 1 and written again, holds the edges between the components of
 *  round r: one round stale, a superset of those that matter). */
__global__ void
edgeKernel (OrientGraph g, const std::int32_t* rows, const std::uint32_t* w, const std::int32_t* comp, unsigned long long* best,
            std::int64_t begin, const std::uint32_t* live, std::uint32_t n_live, std::uint32_t* next, unsigned* n_next)
{
  const std::int64_t i = tid ();
  int keep = 0;
  std::uint32_t l = 0;
  if (i < n_live) {
    l = live ? live[i] : static_cast<std::uint32_t> (i);
    const std::uint32_t wb = w[l];
    if (wb != ~0u) {
      const std::int64_t e = begin + l;
      const std::int64_t u = e / g.k, v = rows[l];
      const std::int32_t cu = comp[u], cv = comp[v];
      if (cu != cv) {
        keep = 1;
        const unsigned long long key = (static_cast<unsigned long long> (wb) << 32) | static_cast<std::uint32_t> (e);
        if (key < best[cu]) atomicMin (best + cu, key);
        if (key < best[cv]) atomicMin (best + cv, key);
      }
    }
  }
  if (!next) return;
  using Scan = cub::BlockScan<int, kThreads>;
  __shared__ typename Scan::TempStorage scan;
  __shared__ unsigned base;
  int at = 0, total = 0;
  Scan (scan).ExclusiveSum (keep, at, total);
  if (threadIdx.x == 0) base = total ? atomicAdd (n_next, static_cast<unsigned> (total)) : 0u;
  __syncthreads ();
  if (keep) next[base + static_cast<unsigned> (at)] = l;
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
  rel[c] = static_cast<std::uint8_t> (g.disagree (u, v) ^ par[u] ^ par[v]);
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

/** \brief Negate the normal rows (4 floats: nx ny nz curvature) where flip is set. */
__global__ void
applyFlipKernel (float* rows, const std::uint8_t* flip, std::int64_t n)
{
  const std::int64_t x = tid ();
  if (x >= n || !flip[x]) return;
  for (int a = 0; a < 3; ++a) rows[4 * x + a] = -rows[4 * x + a];
}

__global__ void
anchorKernel (OrientGraph g, const std::int32_t* comp, const float* vp, unsigned long long* best)
{
  const std::int64_t x = tid ();
  if (x >= g.n || comp[x] < 0) return;
  // A plain read first (best only grows): a component of millions of nodes has one address, and only
  // the first wave of threads finds it low.
  const unsigned long long key = anchorKey (g, x, vp);
  if (key > best[comp[x]]) atomicMax (best + comp[x], key);
}

/** \brief Every node's flip, and the counts of valid nodes and of flips (counts[0], counts[1]). */
__global__ void
flipKernel (OrientGraph g, const std::int32_t* comp, const std::uint8_t* par, const float* vp, const unsigned long long* best,
            std::uint8_t* flip, int* counts)
{
  const std::int64_t x = tid ();
  bool valid = false, flipped = false;
  if (x < g.n) {
    flip[x] = 0;
    if (comp[x] >= 0) {
      const std::int64_t a = anchorNode (best[comp[x]]);
      valid = true;
      flipped = (par[x] ^ par[a] ^ (anchorWrong (g, a, vp) ? 1 : 0)) != 0;
      flip[x] = flipped ? 1 : 0;
    }
  }
  const unsigned nv = __popc (__ballot_sync (0xffffffffu, valid)), nf = __popc (__ballot_sync (0xffffffffu, flipped));
  if ((threadIdx.x & 31) == 0) {
    if (nv) atomicAdd (counts, static_cast<int> (nv));
    if (nf) atomicAdd (counts + 1, static_cast<int> (nf));
  }
}

} // namespace

void
boruvkaCuda (const DevicePool& pool, const OrientGraph& host, const DeviceKnnResult& graph, const float* vp_host, BoruvkaOutput& out,
             DeviceNormals* dnormals, const KnnIndex* index)
{
  const std::size_t D = pool.size ();
  for (std::size_t d = 0; d < D; ++d)
    if (!pool.device (d).isCuda ()) throw InvalidArgument ("pcl_multigpu: boruvkaCuda needs CUDA devices only");
  const std::int64_t n = host.n, m = host.n * host.k;
  if (graph.parts.size () != D || graph.n_queries != static_cast<std::size_t> (n) || graph.k != host.k)
    throw InvalidArgument ("pcl_multigpu: boruvkaCuda given a graph of another shape");
  if (dnormals && (dnormals->parts.size () != D || dnormals->n_queries != static_cast<std::size_t> (n) || host.ns != 4))
    throw InvalidArgument ("pcl_multigpu: boruvkaCuda given device normals of another shape");
  if (index && (index->size () != static_cast<std::size_t> (n) || index->getDevicePool ()->size () != D))
    throw InvalidArgument ("pcl_multigpu: boruvkaCuda given an index of other points");
  // Every device: its rows of the graph (where the kNN left them), the labels, normals and points of all
  // nodes (an edge's other end is anywhere), its minima. Device 0 also every row (for the hooks).
  struct PerDevice
  {
    const std::int32_t* rows = nullptr;
    std::int64_t e0 = 0, e1 = 0; // its edges
    DeviceBuffer<std::int32_t> all_rows, comp;
    DeviceBuffer<std::uint32_t> weights; // of its edges
    DeviceBuffer<float> normals, points;
    DeviceBuffer<unsigned long long> best;
    DeviceBuffer<std::uint32_t> live[2]; // the edge lists (edgeKernel), read one, written the other
    DeviceBuffer<unsigned> n_next;
    std::uint32_t n_live = 0;            // entries of the list read next round (all edges while unlisted)
    int listed = 0;                      // 0: no list yet; 1 or 2: live[listed - 1] is the one to read
    OrientGraph g;
    cudaStream_t stream = nullptr;
  };
  std::vector<PerDevice> per (D);
  double t_phase = nowMs (), t_edges = 0, t_contract = 0;
  // Device 0's own: the hooks, parities, forest, the other devices' minima.
  DeviceBuffer<std::int32_t> hook, hook2;
  DeviceBuffer<float> vp;
  DeviceBuffer<std::uint8_t> par, rel, rel2, flip;
  DeviceBuffer<unsigned long long> forest, other;
  DeviceBuffer<int> counters;
  pool.run ([&] (std::size_t d) {
    const Device dev = pool.device (d);
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev.ordinal));
    PerDevice& p = per[d];
    p.stream = static_cast<cudaStream_t> (pool.stream (d));
    auto up = [&] (void* dst, const void* src, std::size_t bytes) {
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (dst, src, bytes, cudaMemcpyHostToDevice, p.stream));
    };
    const DeviceKnnResult::Part& part = graph.parts[d];
    p.rows = part.indices.data ();
    p.e0 = static_cast<std::int64_t> (part.queries.begin) * host.k;
    p.e1 = static_cast<std::int64_t> (part.queries.end) * host.k;
    p.comp.reserve (dev, static_cast<std::size_t> (n));
    p.best.reserve (dev, static_cast<std::size_t> (n));
    p.n_next.reserve (dev, 1);
    p.n_live = static_cast<std::uint32_t> (p.e1 - p.e0);
    p.g = host;
    // Every node's normal: where the normals kernel left them (one device: in place; several: every
    // device's part copied to each), or uploaded.
    const std::size_t ns = static_cast<std::size_t> (host.ns);
    if (dnormals && D == 1) {
      p.g.normals = dnormals->parts[0].rows.data ();
    } else {
      p.normals.reserve (dev, ns * static_cast<std::size_t> (n));
      if (dnormals) {
        for (std::size_t j = 0; j < D; ++j) {
          const DeviceNormals::Part& pj = dnormals->parts[j];
          if (pj.queries.size ())
            PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyPeerAsync (p.normals.data () + 4 * pj.queries.begin, dev.ordinal, pj.rows.data (),
                                                          pool.device (j).ordinal, 4 * pj.queries.size () * sizeof (float), p.stream));
        }
      } else {
        up (p.normals.data (), host.normals, ns * n * sizeof (float));
      }
      p.g.normals = p.normals.data ();
    }
    // Every node's point: from the index's device-resident grid (its sorted points scattered back to the
    // input order, NaN where invalid), or uploaded.
    p.points.reserve (dev, static_cast<std::size_t> (3 * n));
    if (index) {
      PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (p.points.data (), 0xff, 3 * n * sizeof (float), p.stream)); // all bits set: NaN
      const std::int64_t nv = static_cast<std::int64_t> (index->validSize ());
      if (nv > 0) {
        scatterPointsKernel<<<grid (nv), kThreads, 0, p.stream>>> (detail::KnnIndexAccess::grid (*index, d).view ().points, nv, p.points.data ());
        PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("scatterPointsKernel");
      }
    } else {
      up (p.points.data (), host.points, 3 * n * sizeof (float));
    }
    p.g.points = p.points.data ();
    if (d == 0) {
      if (D == 1) {
        p.g.nbr = p.rows;
      } else { // every device's rows, once
        p.all_rows.reserve (dev, static_cast<std::size_t> (m));
        for (std::size_t j = 0; j < D; ++j) {
          const DeviceKnnResult::Part& pj = graph.parts[j];
          const std::size_t bytes = pj.queries.size () * static_cast<std::size_t> (host.k) * sizeof (std::int32_t);
          if (bytes)
            PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyPeerAsync (p.all_rows.data () + pj.queries.begin * static_cast<std::size_t> (host.k), dev.ordinal,
                                                          pj.indices.data (), pool.device (j).ordinal, bytes, p.stream));
        }
        p.g.nbr = p.all_rows.data ();
      }
    } else {
      p.g.nbr = nullptr; // only device 0 reads rows by edge id
    }
    p.weights.reserve (dev, static_cast<std::size_t> (std::max<std::int64_t> (p.e1 - p.e0, 1)));
    if (p.e1 > p.e0) {
      weightKernel<<<grid (p.e1 - p.e0), kThreads, 0, p.stream>>> (p.g, p.rows, p.e0, p.e1, p.weights.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("weightKernel");
    }
    initCompKernel<<<grid (n), kThreads, 0, p.stream>>> (p.g, p.comp.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("initCompKernel");
    if (d == 0) {
      hook.reserve (dev, n);
      hook2.reserve (dev, n);
      vp.reserve (dev, 3);
      par.reserve (dev, n);
      rel.reserve (dev, n);
      rel2.reserve (dev, n);
      flip.reserve (dev, n);
      forest.reserve (dev, n);
      if (D > 1) other.reserve (dev, n);
      counters.reserve (dev, 5);
      if (vp_host) up (vp.data (), vp_host, 3 * sizeof (float));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (par.data (), 0, static_cast<std::size_t> (n), p.stream));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counters.data (), 0, 5 * sizeof (int), p.stream));
    }
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
  });
  const float* vpd = vp_host ? vp.data () : nullptr;
  trace ("boruvka: %lld nodes, %lld edge slots; uploads + weights %.1f ms", static_cast<long long> (n), static_cast<long long> (m),
         nowMs () - t_phase);
  out.rounds = 0;
  for (;;) {
    double t_round = nowMs ();
    // The lightest outgoing edge of every component over each device's edge range.
    pool.run ([&] (std::size_t d) {
      PerDevice& p = per[d];
      PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (pool.device (d).ordinal));
      fillKernel<<<grid (n), kThreads, 0, p.stream>>> (p.best.data (), n, kNoEdge);
      if (p.n_live > 0) {
        // From the second round on, the pass also lists the edges left between components (the first
        // round's would be nearly all of them).
        const Device dev = pool.device (d);
        const std::uint32_t* in = p.listed ? p.live[p.listed - 1].data () : nullptr;
        std::uint32_t* next = nullptr;
        if (out.rounds > 0) {
          DeviceBuffer<std::uint32_t>& o = p.live[p.listed == 1 ? 1 : 0];
          o.reserve (dev, p.n_live); // capacity only grows: no reallocation once large enough
          next = o.data ();
          PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (p.n_next.data (), 0, sizeof (unsigned), p.stream));
        }
        edgeKernel<<<grid (p.n_live), kThreads, 0, p.stream>>> (p.g, p.rows, p.weights.data (), p.comp.data (), p.best.data (), p.e0, in,
                                                                 p.n_live, next, p.n_next.data ());
        PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("edgeKernel");
        if (next) {
          unsigned count = 0;
          PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&count, p.n_next.data (), sizeof (unsigned), cudaMemcpyDeviceToHost, p.stream));
          PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
          p.listed = p.listed == 1 ? 2 : 1;
          p.n_live = count;
        }
      }
      PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
    });
    t_edges += nowMs () - t_round;
    t_round = nowMs ();
    // Device 0: the minima merged, the hooks.
    int hooks = 0, jumps = 0;
    pool.run ([&] (std::size_t d) {
      if (d != 0) return;
      PerDevice& p = per[0];
      PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (pool.device (0).ordinal));
      for (std::size_t j = 1; j < D; ++j) {
        PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyPeerAsync (other.data (), pool.device (0).ordinal, per[j].best.data (), pool.device (j).ordinal,
                                                      n * sizeof (unsigned long long), p.stream));
        minKernel<<<grid (n), kThreads, 0, p.stream>>> (p.best.data (), other.data (), n);
        PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("minKernel");
      }
      PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counters.data (), 0, sizeof (int), p.stream));
      hookKernel<<<grid (n), kThreads, 0, p.stream>>> (p.g, p.comp.data (), par.data (), p.best.data (), hook.data (), rel.data (),
                                                       counters.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("hookKernel");
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&hooks, counters.data (), sizeof (int), cudaMemcpyDeviceToHost, p.stream));
      PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
      if (hooks == 0) return;
      mutualKernel<<<grid (n), kThreads, 0, p.stream>>> (n, hook.data (), rel.data (), p.best.data (), hook2.data (), rel2.data (),
                                                         forest.data (), counters.data () + 1);
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("mutualKernel");
      for (int changed = 1; changed;) {
        PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counters.data () + 2, 0, sizeof (int), p.stream));
        jumpKernel<<<grid (n), kThreads, 0, p.stream>>> (n, hook2.data (), rel2.data (), hook.data (), rel.data (), counters.data () + 2);
        PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("jumpKernel");
        std::swap (hook, hook2);
        std::swap (rel, rel2);
        PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&changed, counters.data () + 2, sizeof (int), cudaMemcpyDeviceToHost, p.stream));
        PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
        ++jumps;
      }
      relabelKernel<<<grid (n), kThreads, 0, p.stream>>> (n, p.comp.data (), par.data (), hook2.data (), rel2.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("relabelKernel");
      PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
    });
    t_contract += nowMs () - t_round;
    trace ("boruvka: round %d: %d hooks, %d jumps, %u edges listed on device 0; edge pass %.2f ms, contraction %.2f ms (so far)",
           out.rounds, hooks, jumps, per[0].n_live, t_edges, t_contract);
    if (hooks == 0) break;
    ++out.rounds;
    // The new labels to the other devices.
    if (D > 1)
      pool.run ([&] (std::size_t d) {
        if (d == 0) return;
        PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (pool.device (d).ordinal));
        PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyPeerAsync (per[d].comp.data (), pool.device (d).ordinal, per[0].comp.data (), pool.device (0).ordinal,
                                                      n * sizeof (std::int32_t), per[d].stream));
        PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (per[d].stream));
      });
  }
  // One anchor per component fixes its sign (device 0), then the results to the host.
  t_phase = nowMs ();
  pool.run ([&] (std::size_t d) {
    if (d != 0) return;
    PerDevice& p = per[0];
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (pool.device (0).ordinal));
    fillKernel<<<grid (n), kThreads, 0, p.stream>>> (p.best.data (), n, 0ull);
    anchorKernel<<<grid (n), kThreads, 0, p.stream>>> (p.g, p.comp.data (), vpd, p.best.data ());
    flipKernel<<<grid (n), kThreads, 0, p.stream>>> (p.g, p.comp.data (), par.data (), vpd, p.best.data (), flip.data (), counters.data () + 3);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("flipKernel");
    int counts[5] = {0, 0, 0, 0, 0};
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (counts, counters.data (), sizeof counts, cudaMemcpyDeviceToHost, p.stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
    const int n_forest = counts[1];
    out.tree_edges = n_forest;
    out.valid = counts[3];
    out.flipped = counts[4];
    trace ("boruvka: anchors + flips %.2f ms", nowMs () - t_phase);
    t_phase = nowMs ();
    // With the normals on this one device, the flips applied there (they come down flipped); the flags
    // themselves only when asked for.
    out.flips_applied = dnormals && D == 1;
    if (out.flips_applied) {
      applyFlipKernel<<<grid (n), kThreads, 0, p.stream>>> (dnormals->parts[0].rows.data (), flip.data (), n);
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("applyFlipKernel");
    }
    if (!out.flips_applied || out.per_point) {
      growForWrite (out.flip, static_cast<std::size_t> (n));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out.flip.data (), flip.data (), n, cudaMemcpyDeviceToHost, p.stream));
    }
    if (out.per_point) {
      // The forest's keys sorted here (CUB radix sort), not on the host.
      DeviceBuffer<unsigned long long> sorted (pool.device (0), static_cast<std::size_t> (std::max (n_forest, 1)));
      if (n_forest > 0) {
        std::size_t temp = 0;
        PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRadixSort::SortKeys (nullptr, temp, forest.data (), sorted.data (), n_forest, 0, 64, p.stream));
        DeviceBuffer<char> scratch (pool.device (0), std::max<std::size_t> (temp, 1));
        PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRadixSort::SortKeys (scratch.data (), temp, forest.data (), sorted.data (), n_forest, 0, 64, p.stream));
        PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
      }
      growForWrite (out.comp, static_cast<std::size_t> (n));
      growForWrite (out.forest, static_cast<std::size_t> (n_forest));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out.comp.data (), p.comp.data (), n * sizeof (std::int32_t), cudaMemcpyDeviceToHost, p.stream));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out.forest.data (), sorted.data (), n_forest * sizeof (std::uint64_t),
                                              cudaMemcpyDeviceToHost, p.stream));
      PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream)); // before `sorted` goes
    }
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
    trace ("boruvka: downloads (flips%s) %.2f ms", out.per_point ? ", labels, sorted forest" : "", nowMs () - t_phase);
  });
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
