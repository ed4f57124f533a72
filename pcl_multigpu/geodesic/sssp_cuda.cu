// Near-far shortest paths on one CUDA device (see sssp_backend.h for the algorithm and why its distances
// are the host Dijkstra's bit for bit). Rounds: one thread per queued vertex relaxes its edges; vertices
// improved below the threshold go to the next round's queue (once: a per-round stamp), the others are
// marked far. The state (threshold, queue sizes, mode) lives on the device and the last block of each
// round advances it, so one launch is one round and the host issues groups of rounds without waiting
// (a round after the end returns at once), reading the state back once a group.
#include <algorithm>
#include <iterator>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <string>
#include <vector>

#include <cub/cub.cuh>

#include "pcl_multigpu/geodesic/sssp_cuda.cuh"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

using namespace sssp;
/** \brief The search's state, on the device: the control kernel advances it after every round, so the
 *  host launches many rounds without waiting and reads it back only now and then. Round r relaxes
 *  queue[r & 1] (qn items) and pushes into queue[(r + 1) & 1] (next_n items, each point once a round: a
 *  per-round stamp). */
struct Control
{
  int round;
  int mode; ///< kRelax, kFilter, kDone
  int qn;
  int next_n;
  unsigned long long min_far; ///< bits of the least key left far (filter rounds)
  double T;                   ///< the threshold: keys below it are relaxed now
  double delta;
  double max_distance;
  std::int32_t stop_at;
  int early;     ///< stopped before every reachable point was final (T: the last completed threshold)
  unsigned arrived; ///< blocks done with the current round
  long long rounds, buckets;
};

__device__ __forceinline__ void
push (std::int32_t v, int round, int* stamp, std::int32_t* next, Control* c)
{
  if (atomicExch (stamp + v, round) != round) next[atomicAdd (&c->next_n, 1)] = v;
}

__global__ void
fillKernel (unsigned long long* dist, std::uint8_t* far, int* stamp, std::int32_t* src_pos, std::int64_t n)
{
  const std::int64_t v = tid ();
  if (v >= n) return;
  dist[v] = kInf;
  far[v] = 0;
  stamp[v] = -1;
  src_pos[v] = -1;
}

__global__ void
sourcesKernel (const std::int32_t* q, int qn, unsigned long long* dist, std::int32_t* src_pos)
{
  const std::int64_t i = tid ();
  if (i >= qn) return;
  dist[q[i]] = 0ull; // +0.0
  src_pos[q[i]] = static_cast<std::int32_t> (i);
}

__device__ __forceinline__ void
relaxRound (const Csr& g, Control* c, int round, std::int32_t* q0, std::int32_t* q1, unsigned long long* dist, std::uint8_t* far, int* stamp,
            const Target& t)
{
  const int qn = c->qn;
  const double T = c->T;
  const std::int32_t* q = (round & 1) ? q1 : q0;
  std::int32_t* next = (round & 1) ? q0 : q1;
  for (std::int64_t i = blockIdx.x * static_cast<std::int64_t> (blockDim.x) + threadIdx.x; i < qn;
       i += static_cast<std::int64_t> (gridDim.x) * blockDim.x) {
    forEachCandidate (g, dist, q[i], [&] (std::int32_t v, double nd, unsigned long long nb) {
      if (nb >= atomicMin (dist + v, nb)) return;
      if (nd + t.h (g.xyz, v) < T)
        push (v, round, stamp, next, c);
      else
        far[v] = 1;
    });
  }
}

/** \brief A filter round, this block's share, between buckets: the far vertices now below the threshold
 *  go to the queue; the least key of those left is kept (to jump over empty buckets). */
__device__ __forceinline__ void
filterRound (const Csr& g, Control* c, int round, std::int32_t* q0, std::int32_t* q1, unsigned long long* dist, std::uint8_t* far, int* stamp,
             const Target& t)
{
  const double T = c->T;
  std::int32_t* next = (round & 1) ? q0 : q1;
  unsigned long long least = kInf;
  for (std::int64_t v = blockIdx.x * static_cast<std::int64_t> (blockDim.x) + threadIdx.x; v < g.n;
       v += static_cast<std::int64_t> (gridDim.x) * blockDim.x) {
    if (!far[v]) continue;
    const double key = __longlong_as_double (static_cast<long long> (dist[v])) + t.h (g.xyz, v);
    if (key < T) {
      far[v] = 0;
      push (static_cast<std::int32_t> (v), round, stamp, next, c);
    } else {
      least = min (least, static_cast<unsigned long long> (__double_as_longlong (key)));
    }
  }
  if (least != kInf) atomicMin (&c->min_far, least);
}

/** \brief After a round (one thread, the last block to finish it): the next round's mode, queue and
 *  threshold; the stops. */
__device__ void
controlStep (Control* c, const unsigned long long* dist)
{
  const bool pushed = c->next_n > 0;
  if (c->mode == kRelax) {
    ++c->rounds;
    if (pushed) {
      c->qn = c->next_n;
      c->next_n = 0;
      ++c->round;
      return;
    }
    // The bucket is complete: every point whose key is below T is final.
    ++c->buckets;
    if (c->stop_at >= 0 && dist[c->stop_at] != kInf) {
      const double d = __longlong_as_double (static_cast<long long> (dist[c->stop_at]));
      if (d + 1e-6 * c->T < c->T) { // a margin for the A* key's rounding
        c->mode = kDone;
        c->early = 1;
        return;
      }
    }
    if (isfinite (c->max_distance) && c->T > c->max_distance * (1 + 1e-6)) {
      c->mode = kDone;
      c->early = 1;
      return;
    }
    c->T += c->delta;
    c->mode = kFilter;
    c->min_far = kInf;
    ++c->round;
    return;
  }
  // After a filter round.
  if (pushed) {
    c->qn = c->next_n;
    c->next_n = 0;
    c->mode = kRelax;
  } else if (c->min_far == kInf) {
    c->mode = kDone; // nothing far: every reachable point is final
    c->early = 0;
    return;
  } else {
    c->T = __longlong_as_double (static_cast<long long> (c->min_far)) + c->delta; // over the empty buckets
    c->min_far = kInf;
  }
  ++c->round;
}

/** \brief One round, fused: every block does its share of the relax or filter work, and the last block
 *  to finish (an arrival counter, with fences: the threadFenceReduction pattern) advances the state.
 *  Every block reads the state before it arrives, so none reads it while it changes. */
__global__ void __launch_bounds__ (kThreads, 4) // 4 blocks an SM (grid_blocks_ = 4 x SMs: one wave)
roundKernel (Csr g, Control* c, std::int32_t* q0, std::int32_t* q1, unsigned long long* dist, std::uint8_t* far, int* stamp, const Target* target)
{
  const Target t = *target;
  const int mode = c->mode, round = c->round;
  if (mode == kDone) return;
  if (mode == kRelax) relaxRound (g, c, round, q0, q1, dist, far, stamp, t);
  else filterRound (g, c, round, q0, q1, dist, far, stamp, t);
  __shared__ bool last;
  __threadfence (); // this block's pushes, counts and distances, before its arrival
  __syncthreads ();
  if (threadIdx.x == 0) last = atomicAdd (&c->arrived, 1u) == gridDim.x - 1;
  __syncthreads ();
  if (last && threadIdx.x == 0) {
    __threadfence ();
    c->arrived = 0;
    controlStep (c, dist);
  }
}

/** \brief After an early stop: points whose key is not below the last completed threshold are not final. */
__global__ void
unsettleKernel (Csr g, unsigned long long* dist, double T, Target t)
{
  const std::int64_t v = tid ();
  if (v >= g.n || dist[v] == kInf) return;
  if (!(__longlong_as_double (static_cast<long long> (dist[v])) + t.h (g.xyz, v) < T)) dist[v] = kInf;
}


__global__ void
predKernel (Csr g, const unsigned long long* dist, const std::int32_t* src_pos, std::int32_t* pred, std::int32_t* root)
{
  const std::int64_t v = tid ();
  if (v >= g.n) return;
  std::int32_t best = -1;
  if (dist[v] != kInf && src_pos[v] < 0) {
    const double dv = __longlong_as_double (static_cast<long long> (dist[v]));
    for (std::int64_t e = g.off[v], end = g.off[v + 1]; e < end; ++e) {
      const std::int32_t u = g.nbr[e];
      if ((best < 0 || u < best) && tight (dist, u, static_cast<std::int32_t> (v), dv, g.len[e])) best = u;
    }
  }
  pred[v] = best;
  root[v] = best < 0 ? static_cast<std::int32_t> (v) : best;
}

__global__ void
jumpKernel (std::int64_t n, std::int32_t* root, int* changed)
{
  const std::int64_t v = tid ();
  if (v >= n) return;
  const std::int32_t r = root[v], rr = root[r];
  if (rr != r) {
    root[v] = rr;
    *changed = 1;
  }
}

__global__ void
sourceKernel (std::int64_t n, const unsigned long long* dist, const std::int32_t* root, const std::int32_t* src_pos, std::int32_t* src)
{
  const std::int64_t v = tid ();
  if (v < n) src[v] = dist[v] == kInf ? -1 : src_pos[root[v]];
}

/** \brief The host's tie rule on the fixed point: source = the least over the tight predecessors' sources,
 *  predecessor = the least such u. Repeated until nothing changes (once, without ties). */
__global__ void
tieKernel (Csr g, const unsigned long long* dist, const std::int32_t* src_pos, std::int32_t* src, std::int32_t* pred, int* changed)
{
  const std::int64_t v = tid ();
  if (v >= g.n || dist[v] == kInf || src_pos[v] >= 0) return;
  const double dv = __longlong_as_double (static_cast<long long> (dist[v]));
  std::int32_t bs = -1, bu = -1;
  for (std::int64_t e = g.off[v], end = g.off[v + 1]; e < end; ++e) {
    const std::int32_t u = g.nbr[e];
    if (!tight (dist, u, static_cast<std::int32_t> (v), dv, g.len[e])) continue;
    const std::int32_t su = src[u];
    if (su < 0) continue;
    if (bs < 0 || su < bs || (su == bs && u < bu)) {
      bs = su;
      bu = u;
    }
  }
  if (bs >= 0 && (bs != src[v] || bu != pred[v])) {
    src[v] = bs;
    pred[v] = bu;
    *changed = 1;
  }
}

/** \brief One thread: the predecessor chain from `to` back to `from`, written to path (to first). */
__global__ void
walkKernel (const std::int32_t* pred, std::int32_t from, std::int32_t to, std::int64_t cap, std::int32_t* path, int* count)
{
  int c = 0;
  for (std::int32_t v = to; v >= 0 && c < cap; v = pred[v]) {
    path[c++] = v;
    if (v == from) break;
  }
  *count = (c > 0 && path[c - 1] == from) ? c : -c;
}

class CudaSssp : public SsspDevice
{
public:
  explicit CudaSssp (std::shared_ptr<CudaGraph> graph) : graph_ (std::move (graph)), dev_ (graph_->dev), n_ (graph_->n)
  {
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev_.ordinal));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamCreateWithFlags (&stream_, cudaStreamNonBlocking));
    const std::size_t n = static_cast<std::size_t> (n_);
    dist_.reserve (dev_, std::max<std::size_t> (n, 1));
    far_.reserve (dev_, std::max<std::size_t> (n, 1));
    stamp_.reserve (dev_, std::max<std::size_t> (n, 1));
    src_pos_.reserve (dev_, std::max<std::size_t> (n, 1));
    pred_.reserve (dev_, std::max<std::size_t> (n, 1));
    root_.reserve (dev_, std::max<std::size_t> (n, 1));
    q_.reserve (dev_, std::max<std::size_t> (n, 1));
    next_.reserve (dev_, std::max<std::size_t> (n, 1));
    control_.reserve (dev_, 1);
    target_.reserve (dev_, 1);
    host_target_ = PinnedBuffer<Target> (1, true);
    int sms = 0;
    PCL_MULTIGPU_CUDA_CHECK (cudaDeviceGetAttribute (&sms, cudaDevAttrMultiProcessorCount, dev_.ordinal));
    grid_blocks_ = static_cast<unsigned> (std::max (1, 4 * sms)); // rounds are small: a few blocks an SM
    flag_.reserve (dev_, 2);
    host_ = PinnedBuffer<Control> (1, true);
    small_ = PinnedBuffer<unsigned long long> (2, true);
  }
  ~CudaSssp () override
  {
    if (stream_) {
      cudaSetDevice (dev_.ordinal);
      cudaStreamSynchronize (stream_);
      cudaStreamDestroy (stream_);
    }
  }

  void
  field (const std::int32_t* sources, std::size_t n_sources, GeodesicField& out, std::int32_t stop_at, double max_distance) override
  {
    const std::size_t n = static_cast<std::size_t> (n_);
    std::vector<char> seen (n, 0);
    for (std::size_t s = 0; s < n_sources; ++s) {
      const std::int32_t v = sources[s];
      if (v < 0 || static_cast<std::size_t> (v) >= n) throw InvalidArgument ("pcl_multigpu: geodesic source index out of range: " + std::to_string (v));
      if (seen[static_cast<std::size_t> (v)]) throw InvalidArgument ("pcl_multigpu: geodesic source given twice: " + std::to_string (v));
      seen[static_cast<std::size_t> (v)] = 1;
    }
    if (stop_at >= n_) stop_at = -1; // as the host's: a point that is never settled
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev_.ordinal));
    const Target none{0.f, 0.f, 0.f, 0};
    predecessors (search (sources, n_sources, none, 0.0, stop_at, max_distance), none);
    const Csr g = csr ();
    untilStable ([&] (int* changed) { jumpKernel<<<blocks (n_), kThreads, 0, stream_>>> (n_, root_.data (), changed); });
    // The sources (by pointer jumping) into root_'s place: root_ is free once read.
    std::int32_t* src = next_.data ();
    sourceKernel<<<blocks (n_), kThreads, 0, stream_>>> (n_, dist_.data (), root_.data (), src_pos_.data (), src);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("sourceKernel");
    if (n_sources > 1)
      untilStable ([&] (int* changed) {
        tieKernel<<<blocks (n_), kThreads, 0, stream_>>> (g, dist_.data (), src_pos_.data (), src, pred_.data (), changed);
      });
    out.distance.resize (n);
    out.source.resize (n);
    out.predecessor.resize (n);
    if (n) {
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out.distance.data (), dist_.data (), n * sizeof (double), cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out.source.data (), src, n * sizeof (std::int32_t), cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out.predecessor.data (), pred_.data (), n * sizeof (std::int32_t), cudaMemcpyDeviceToHost, stream_));
    }
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream_));
  }

  std::vector<std::int32_t>
  path (std::int32_t from, std::int32_t to, double& length) override
  {
    length = std::numeric_limits<double>::infinity ();
    if (from < 0 || to < 0 || from >= n_ || to >= n_) throw InvalidArgument ("pcl_multigpu: geodesic path endpoint out of range");
    double key0 = 0;
    const Target t = graph_->targetOf (from, to, key0);
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev_.ordinal));
    predecessors (search (&from, 1, t, key0, to, std::numeric_limits<double>::infinity ()), t);
    walkKernel<<<1, 1, 0, stream_>>> (pred_.data (), from, to, n_, q_.data (), flag_.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("walkKernel");
    int count = 0;
    unsigned long long dbits = kInf;
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&small_.data ()[0], flag_.data (), sizeof (int), cudaMemcpyDeviceToHost, stream_));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&small_.data ()[1], dist_.data () + to, sizeof (unsigned long long), cudaMemcpyDeviceToHost, stream_));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream_));
    std::memcpy (&count, &small_.data ()[0], sizeof count);
    dbits = small_.data ()[1];
    std::vector<std::int32_t> ids;
    if (dbits == kInf || count <= 0) return ids; // unreachable (a chain that does not reach `from` cannot happen on a fixed point)
    ids.resize (static_cast<std::size_t> (count));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (ids.data (), q_.data (), ids.size () * sizeof (std::int32_t), cudaMemcpyDeviceToHost, stream_));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream_));
    std::reverse (ids.begin (), ids.end ());
    std::memcpy (&length, &dbits, sizeof length);
    return ids;
  }

  void
  lastCounts (std::int64_t& rounds, std::int64_t& buckets) const override
  {
    rounds = rounds_;
    buckets = buckets_;
  }

private:
  Csr csr () const { return graph_->csr (); }

  /** \brief After search(): the points it did not settle cleared (an early stop at threshold T, finite),
   *  then every settled point's predecessor (and root_ = predecessor or itself). */
  void
  predecessors (double T, const Target& t)
  {
    const Csr g = csr ();
    if (T < std::numeric_limits<double>::infinity ()) {
      unsettleKernel<<<blocks (n_), kThreads, 0, stream_>>> (g, dist_.data (), T, t);
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("unsettleKernel");
    }
    predKernel<<<blocks (n_), kThreads, 0, stream_>>> (g, dist_.data (), src_pos_.data (), pred_.data (), root_.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("predKernel");
  }

  /** \brief Run `launch(changed)` until a launch leaves *changed at 0. */
  template <typename Launch>
  void
  untilStable (Launch launch)
  {
    for (int guard = 0; guard < 1 << 20; ++guard) {
      PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (flag_.data (), 0, sizeof (int), stream_));
      launch (flag_.data ());
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("fixed point round");
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&small_.data ()[0], flag_.data (), sizeof (int), cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream_));
      int changed = 0;
      std::memcpy (&changed, &small_.data ()[0], sizeof changed);
      if (changed == 0) return;
    }
    throw DeviceError ("untilStable", __FILE__, __LINE__, "pcl_multigpu: a shortest-path fixed point did not settle");
  }

  /** \brief Near-far from the given sources (key = distance + t.h, key0 the sources' key): rounds of
   *  relax / filter / control kernels issued in groups without waiting, the state read back after each
   *  group. Returns the last completed threshold when it stopped early (stop_at settled, or max_distance
   *  passed), +inf when every reachable point is final. */
  double
  search (const std::int32_t* sources, std::size_t n_sources, const Target& t, double key0, std::int32_t stop_at, double max_distance)
  {
    const Csr g = csr ();
    fillKernel<<<blocks (n_), kThreads, 0, stream_>>> (dist_.data (), far_.data (), stamp_.data (), src_pos_.data (), n_);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("fillKernel");
    const int qn = static_cast<int> (n_sources);
    if (qn)
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (q_.data (), sources, n_sources * sizeof (std::int32_t), cudaMemcpyHostToDevice, stream_));
    sourcesKernel<<<blocks (qn), kThreads, 0, stream_>>> (q_.data (), qn, dist_.data (), src_pos_.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("sourcesKernel");
    Control& h = *host_.data ();
    h = Control{};
    h.mode = qn ? kRelax : kFilter;
    h.qn = qn;
    h.min_far = kInf;
    h.T = key0 + graph_->delta;
    h.delta = graph_->delta;
    h.max_distance = max_distance;
    h.stop_at = stop_at;
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (control_.data (), &h, sizeof (Control), cudaMemcpyHostToDevice, stream_));
    *host_target_.data () = t;
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (target_.data (), host_target_.data (), sizeof (Target), cudaMemcpyHostToDevice, stream_));
    const unsigned grid = grid_blocks_;
    for (int group = 4;; group = std::min (group * 2, 64)) { // short groups first: most paths are short
      for (int r = 0; r < group; ++r) {
        roundKernel<<<grid, kThreads, 0, stream_>>> (g, control_.data (), q_.data (), next_.data (), dist_.data (), far_.data (), stamp_.data (),
                                                     target_.data ());
      }
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("near-far rounds");
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (&h, control_.data (), sizeof (Control), cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream_));
      if (h.mode == kDone) break;
    }
    rounds_ = h.rounds;
    buckets_ = h.buckets;
    return h.early ? h.T : std::numeric_limits<double>::infinity ();
  }

  std::shared_ptr<CudaGraph> graph_;
  Device dev_;
  cudaStream_t stream_ = nullptr;
  std::int64_t n_ = 0;
  std::int64_t rounds_ = 0, buckets_ = 0;
  DeviceBuffer<std::int32_t> stamp_, src_pos_, pred_, root_, q_, next_;
  DeviceBuffer<unsigned long long> dist_;
  DeviceBuffer<std::uint8_t> far_;
  DeviceBuffer<Control> control_;
  DeviceBuffer<Target> target_;
  PinnedBuffer<Target> host_target_;
  unsigned grid_blocks_ = 1;
  DeviceBuffer<int> flag_;
  PinnedBuffer<Control> host_;              ///< the state, read back
  PinnedBuffer<unsigned long long> small_; ///< [0] an int result, [1] an 8-byte result
};

} // namespace

using sssp::CudaGraph;

std::shared_ptr<SsspGraph>
makeCudaSsspGraph (const DevicePool& pool, std::size_t i, const GeodesicGraph& g, const float* xyz,
                   const SsspOptions& options)
{
  return std::make_shared<CudaGraph> (pool, i, g, xyz, options);
}

std::unique_ptr<SsspDevice>
makeCudaSsspLane (const std::shared_ptr<SsspGraph>& graph)
{
  auto g = std::dynamic_pointer_cast<CudaGraph> (graph);
  if (!g) throw InvalidArgument ("pcl_multigpu: makeCudaSsspLane given no CUDA graph");
  return std::unique_ptr<SsspDevice> (new CudaSssp (std::move (g)));
}

std::size_t
cudaSsspFreeMemory (const SsspGraph& graph)
{
  const auto& g = dynamic_cast<const CudaGraph&> (graph);
  PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (g.dev.ordinal));
  std::size_t free = 0, total = 0;
  PCL_MULTIGPU_CUDA_CHECK (cudaMemGetInfo (&free, &total));
  return free;
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
