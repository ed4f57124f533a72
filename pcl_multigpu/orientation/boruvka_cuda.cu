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

/** \brief One device's share: its rows of the graph (where the kNN left them), the labels, normals and
 *  points of all nodes (an edge's other end is anywhere), its minima. Device 0 also every row (for the
 *  hooks). */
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

/** \brief One call of boruvkaCuda: the uploads, the rounds (each device's edge pass, device 0's
 *  contraction, the labels sent back), then the anchors, flips and downloads on device 0. */
class BoruvkaRun
{
public:
  BoruvkaRun (const DevicePool& pool, const OrientGraph& host, const DeviceKnnResult& graph, const float* vp_host, BoruvkaOutput& out,
              DeviceNormals* dnormals, const KnnIndex* index, const BoruvkaRoundDone& round_done)
  : pool_ (pool), host_ (host), graph_ (graph), vp_host_ (vp_host), out_ (out), dnormals_ (dnormals), index_ (index), round_done_ (round_done),
    D_ (pool.size ()), n_ (host.n), m_ (host.n * host.k), per_ (pool.size ())
  {
    checkShapes ();
  }

  void
  run ()
  {
    double t_phase = nowMs ();
    pool_.run ([&] (std::size_t d) { setUp (d); });
    trace ("boruvka: %lld nodes, %lld edge slots; uploads + weights %.1f ms", static_cast<long long> (n_), static_cast<long long> (m_),
           nowMs () - t_phase);
    out_.rounds = 0;
    for (;;) {
      double t_round = nowMs ();
      pool_.run ([&] (std::size_t d) { edgePass (d); });
      t_edges_ += nowMs () - t_round;
      t_round = nowMs ();
      int hooks = 0, jumps = 0, forest_edges = 0;
      pool_.run ([&] (std::size_t d) {
        if (d == 0) contract (hooks, jumps, round_done_ ? &forest_edges : nullptr);
      });
      t_contract_ += nowMs () - t_round;
      trace ("boruvka: round %d: %d hooks, %d jumps, %u edges listed on device 0; edge pass %.2f ms, contraction %.2f ms (so far)",
             out_.rounds, hooks, jumps, per_[0].n_live, t_edges_, t_contract_);
      if (hooks == 0) break;
      ++out_.rounds;
      if (round_done_) round_done_ (forest_edges);
      if (D_ > 1) pool_.run ([&] (std::size_t d) { sendLabels (d); });
    }
    pool_.run ([&] (std::size_t d) {
      if (d == 0) finish ();
    });
  }

private:
  void
  checkShapes () const
  {
    for (std::size_t d = 0; d < D_; ++d)
      if (!pool_.device (d).isCuda ()) throw InvalidArgument ("pcl_multigpu: boruvkaCuda needs CUDA devices only");
    if (graph_.parts.size () != D_ || graph_.n_queries != static_cast<std::size_t> (n_) || graph_.k != host_.k)
      throw InvalidArgument ("pcl_multigpu: boruvkaCuda given a graph of another shape");
    if (dnormals_ && (dnormals_->parts.size () != D_ || dnormals_->n_queries != static_cast<std::size_t> (n_) || host_.ns != 4))
      throw InvalidArgument ("pcl_multigpu: boruvkaCuda given device normals of another shape");
    if (index_ && (index_->size () != static_cast<std::size_t> (n_) || index_->getDevicePool ()->size () != D_))
      throw InvalidArgument ("pcl_multigpu: boruvkaCuda given an index of other points");
  }

  void
  up (PerDevice& p, void* dst, const void* src, std::size_t bytes) const
  {
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (dst, src, bytes, cudaMemcpyHostToDevice, p.stream));
  }

  /** \brief Device d's arrays: its rows, every node's normal and point, its edges' weights, the labels;
   *  on device 0 also the contraction's arrays. */
  void
  setUp (std::size_t d)
  {
    const Device dev = pool_.device (d);
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev.ordinal));
    PerDevice& p = per_[d];
    p.stream = static_cast<cudaStream_t> (pool_.stream (d));
    const DeviceKnnResult::Part& part = graph_.parts[d];
    p.rows = part.indices.data ();
    p.e0 = static_cast<std::int64_t> (part.queries.begin) * host_.k;
    p.e1 = static_cast<std::int64_t> (part.queries.end) * host_.k;
    p.comp.reserve (dev, static_cast<std::size_t> (n_));
    p.best.reserve (dev, static_cast<std::size_t> (n_));
    p.n_next.reserve (dev, 1);
    p.n_live = static_cast<std::uint32_t> (p.e1 - p.e0);
    p.g = host_;
    setUpNormals (d, p);
    setUpPoints (d, p);
    setUpRows (d, p);
    p.weights.reserve (dev, static_cast<std::size_t> (std::max<std::int64_t> (p.e1 - p.e0, 1)));
    if (p.e1 > p.e0) {
      weightKernel<<<grid (p.e1 - p.e0), kThreads, 0, p.stream>>> (p.g, p.rows, p.e0, p.e1, p.weights.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("weightKernel");
    }
    initCompKernel<<<grid (n_), kThreads, 0, p.stream>>> (p.g, p.comp.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("initCompKernel");
    if (d == 0) setUpContraction (dev, p);
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
  }

  /** \brief Every node's normal: where the normals kernel left them (one device: in place; several: every
   *  device's part copied to each), or uploaded. */
  void
  setUpNormals (std::size_t d, PerDevice& p)
  {
    const Device dev = pool_.device (d);
    const std::size_t ns = static_cast<std::size_t> (host_.ns);
    if (dnormals_ && D_ == 1) {
      p.g.normals = dnormals_->parts[0].rows.data ();
      return;
    }
    p.normals.reserve (dev, ns * static_cast<std::size_t> (n_));
    if (dnormals_) {
      for (std::size_t j = 0; j < D_; ++j) {
        const DeviceNormals::Part& pj = dnormals_->parts[j];
        if (pj.queries.size ())
          PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyPeerAsync (p.normals.data () + 4 * pj.queries.begin, dev.ordinal, pj.rows.data (),
                                                        pool_.device (j).ordinal, 4 * pj.queries.size () * sizeof (float), p.stream));
      }
    } else {
      up (p, p.normals.data (), host_.normals, ns * n_ * sizeof (float));
    }
    p.g.normals = p.normals.data ();
  }

  /** \brief Every node's point: from the index's device-resident grid (its sorted points scattered back to
   *  the input order, NaN where invalid), or uploaded. */
  void
  setUpPoints (std::size_t d, PerDevice& p)
  {
    p.points.reserve (pool_.device (d), static_cast<std::size_t> (3 * n_));
    if (index_) {
      PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (p.points.data (), 0xff, 3 * n_ * sizeof (float), p.stream)); // all bits set: NaN
      const std::int64_t nv = static_cast<std::int64_t> (index_->validSize ());
      if (nv > 0) {
        scatterPointsKernel<<<grid (nv), kThreads, 0, p.stream>>> (detail::KnnIndexAccess::grid (*index_, d).view ().points, nv, p.points.data ());
        PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("scatterPointsKernel");
      }
    } else {
      up (p, p.points.data (), host_.points, 3 * n_ * sizeof (float));
    }
    p.g.points = p.points.data ();
  }

  /** \brief Device 0 reads rows by edge id: its own (one device) or every device's, copied once. */
  void
  setUpRows (std::size_t d, PerDevice& p)
  {
    if (d != 0) {
      p.g.nbr = nullptr;
      return;
    }
    if (D_ == 1) {
      p.g.nbr = p.rows;
      return;
    }
    const Device dev = pool_.device (d);
    p.all_rows.reserve (dev, static_cast<std::size_t> (m_));
    for (std::size_t j = 0; j < D_; ++j) {
      const DeviceKnnResult::Part& pj = graph_.parts[j];
      const std::size_t bytes = pj.queries.size () * static_cast<std::size_t> (host_.k) * sizeof (std::int32_t);
      if (bytes)
        PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyPeerAsync (p.all_rows.data () + pj.queries.begin * static_cast<std::size_t> (host_.k), dev.ordinal,
                                                      pj.indices.data (), pool_.device (j).ordinal, bytes, p.stream));
    }
    p.g.nbr = p.all_rows.data ();
  }

  /** \brief Device 0's own: the hooks, parities, forest, the other devices' minima. */
  void
  setUpContraction (const Device& dev, PerDevice& p)
  {
    hook_.reserve (dev, n_);
    hook2_.reserve (dev, n_);
    vp_.reserve (dev, 3);
    par_.reserve (dev, n_);
    rel_.reserve (dev, n_);
    rel2_.reserve (dev, n_);
    flip_.reserve (dev, n_);
    forest_.reserve (dev, n_);
    if (D_ > 1) other_.reserve (dev, n_);
    counters_.reserve (dev, 5);
    if (vp_host_) up (p, vp_.data (), vp_host_, 3 * sizeof (float));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (par_.data (), 0, static_cast<std::size_t> (n_), p.stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counters_.data (), 0, 5 * sizeof (int), p.stream));
  }

  /** \brief The lightest outgoing edge of every component over device d's edge range; from the second
   *  round on, the pass also lists the edges left between components (the first round's would be nearly
   *  all of them). */
  void
  edgePass (std::size_t d)
  {
    PerDevice& p = per_[d];
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (pool_.device (d).ordinal));
    fillKernel<<<grid (n_), kThreads, 0, p.stream>>> (p.best.data (), n_, kNoEdge);
    if (p.n_live > 0) {
      const Device dev = pool_.device (d);
      const std::uint32_t* in = p.listed ? p.live[p.listed - 1].data () : nullptr;
      std::uint32_t* next = nullptr;
      if (out_.rounds > 0) {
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
  }

  /** \brief Device 0: the minima merged, the hooks, their pointer jumping and the relabelling; with
   *  forest_edges (a progress callback), the forest's edges so far. */
  void
  contract (int& hooks, int& jumps, int* forest_edges)
  {
    PerDevice& p = per_[0];
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (pool_.device (0).ordinal));
    for (std::size_t j = 1; j < D_; ++j) {
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyPeerAsync (other_.data (), pool_.device (0).ordinal, per_[j].best.data (), pool_.device (j).ordinal,
                                                    n_ * sizeof (unsigned long long), p.stream));
      minKernel<<<grid (n_), kThreads, 0, p.stream>>> (p.best.data (), other_.data (), n_);
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("minKernel");
    }
    PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counters_.data (), 0, sizeof (int), p.stream));
    hookKernel<<<grid (n_), kThreads, 0, p.stream>>> (p.g, p.comp.data (), par_.data (), p.best.data (), hook_.data (), rel_.data (),
                                                      counters_.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("hookKernel");
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&hooks, counters_.data (), sizeof (int), cudaMemcpyDeviceToHost, p.stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
    if (hooks == 0) return;
    mutualKernel<<<grid (n_), kThreads, 0, p.stream>>> (n_, hook_.data (), rel_.data (), p.best.data (), hook2_.data (), rel2_.data (),
                                                        forest_.data (), counters_.data () + 1);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("mutualKernel");
    for (int changed = 1; changed;) {
      PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counters_.data () + 2, 0, sizeof (int), p.stream));
      jumpKernel<<<grid (n_), kThreads, 0, p.stream>>> (n_, hook2_.data (), rel2_.data (), hook_.data (), rel_.data (), counters_.data () + 2);
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("jumpKernel");
      std::swap (hook_, hook2_);
      std::swap (rel_, rel2_);
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&changed, counters_.data () + 2, sizeof (int), cudaMemcpyDeviceToHost, p.stream));
      PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
      ++jumps;
    }
    relabelKernel<<<grid (n_), kThreads, 0, p.stream>>> (n_, p.comp.data (), par_.data (), hook2_.data (), rel2_.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("relabelKernel");
    if (forest_edges)
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (forest_edges, counters_.data () + 1, sizeof (int), cudaMemcpyDeviceToHost, p.stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
  }

  /** \brief Device 0's new labels to device d (d > 0). */
  void
  sendLabels (std::size_t d)
  {
    if (d == 0) return;
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (pool_.device (d).ordinal));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyPeerAsync (per_[d].comp.data (), pool_.device (d).ordinal, per_[0].comp.data (), pool_.device (0).ordinal,
                                                  n_ * sizeof (std::int32_t), per_[d].stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (per_[d].stream));
  }

  /** \brief Device 0: one anchor per component fixes its sign, then the flips and, when asked for, the
   *  labels and the sorted forest to the host. */
  void
  finish ()
  {
    double t_phase = nowMs ();
    PerDevice& p = per_[0];
    const float* vpd = vp_host_ ? vp_.data () : nullptr;
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (pool_.device (0).ordinal));
    fillKernel<<<grid (n_), kThreads, 0, p.stream>>> (p.best.data (), n_, 0ull);
    anchorKernel<<<grid (n_), kThreads, 0, p.stream>>> (p.g, p.comp.data (), vpd, p.best.data ());
    flipKernel<<<grid (n_), kThreads, 0, p.stream>>> (p.g, p.comp.data (), par_.data (), vpd, p.best.data (), flip_.data (), counters_.data () + 3);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("flipKernel");
    int counts[5] = {0, 0, 0, 0, 0};
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (counts, counters_.data (), sizeof counts, cudaMemcpyDeviceToHost, p.stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
    const int n_forest = counts[1];
    out_.tree_edges = n_forest;
    out_.valid = counts[3];
    out_.flipped = counts[4];
    trace ("boruvka: anchors + flips %.2f ms", nowMs () - t_phase);
    t_phase = nowMs ();
    // With the normals on this one device, the flips applied there (they come down flipped); the flags
    // themselves only when asked for.
    out_.flips_applied = dnormals_ && D_ == 1;
    if (out_.flips_applied) {
      applyFlipKernel<<<grid (n_), kThreads, 0, p.stream>>> (dnormals_->parts[0].rows.data (), flip_.data (), n_);
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("applyFlipKernel");
    }
    if (!out_.flips_applied || out_.per_point) {
      growForWrite (out_.flip, static_cast<std::size_t> (n_));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out_.flip.data (), flip_.data (), n_, cudaMemcpyDeviceToHost, p.stream));
    }
    if (out_.per_point) downloadForest (p, n_forest);
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
    trace ("boruvka: downloads (flips%s) %.2f ms", out_.per_point ? ", labels, sorted forest" : "", nowMs () - t_phase);
  }

  /** \brief The labels and the forest's keys, sorted here (CUB radix sort, not on the host), to the host. */
  void
  downloadForest (PerDevice& p, int n_forest)
  {
    DeviceBuffer<unsigned long long> sorted (pool_.device (0), static_cast<std::size_t> (std::max (n_forest, 1)));
    if (n_forest > 0) {
      std::size_t temp = 0;
      PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRadixSort::SortKeys (nullptr, temp, forest_.data (), sorted.data (), n_forest, 0, 64, p.stream));
      DeviceBuffer<char> scratch (pool_.device (0), std::max<std::size_t> (temp, 1));
      PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRadixSort::SortKeys (scratch.data (), temp, forest_.data (), sorted.data (), n_forest, 0, 64, p.stream));
      PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream));
    }
    growForWrite (out_.comp, static_cast<std::size_t> (n_));
    growForWrite (out_.forest, static_cast<std::size_t> (n_forest));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out_.comp.data (), p.comp.data (), n_ * sizeof (std::int32_t), cudaMemcpyDeviceToHost, p.stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out_.forest.data (), sorted.data (), n_forest * sizeof (std::uint64_t), cudaMemcpyDeviceToHost,
                                            p.stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (p.stream)); // before `sorted` goes
  }

  const DevicePool& pool_;
  const OrientGraph& host_;
  const DeviceKnnResult& graph_;
  const float* vp_host_;
  BoruvkaOutput& out_;
  DeviceNormals* dnormals_;
  const KnnIndex* index_;
  const BoruvkaRoundDone& round_done_;
  const std::size_t D_;
  const std::int64_t n_, m_;
  std::vector<PerDevice> per_;
  double t_edges_ = 0, t_contract_ = 0;
  DeviceBuffer<std::int32_t> hook_, hook2_;
  DeviceBuffer<float> vp_;
  DeviceBuffer<std::uint8_t> par_, rel_, rel2_, flip_;
  DeviceBuffer<unsigned long long> forest_, other_;
  DeviceBuffer<int> counters_;
};

} // namespace

void
boruvkaCuda (const DevicePool& pool, const OrientGraph& host, const DeviceKnnResult& graph, const float* vp_host, BoruvkaOutput& out,
             DeviceNormals* dnormals, const KnnIndex* index, const BoruvkaRoundDone& round_done)
{
  BoruvkaRun (pool, host, graph, vp_host, out, dnormals, index, round_done).run ();
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
