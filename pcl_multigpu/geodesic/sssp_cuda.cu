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

#include "pcl_multigpu/geodesic/sssp_backend.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/cuda_check.cuh"
#include "pcl_multigpu/runtime/env.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

constexpr int kThreads = 256;
constexpr int kEdgeChunk = 4; ///< a queued point's edges whose loads a relaxing thread issues together
constexpr unsigned long long kInf = 0x7ff0000000000000ull; ///< +inf's bits: above every finite distance's

inline unsigned
blocks (std::int64_t n)
{
  return static_cast<unsigned> (std::max<std::int64_t> (1, (n + kThreads - 1) / kThreads));
}
__device__ __forceinline__ std::int64_t
tid ()
{
  return blockIdx.x * static_cast<std::int64_t> (blockDim.x) + threadIdx.x;
}

struct Csr
{
  const std::int64_t* off;
  const std::int32_t* nbr;
  const float* len;
  const float* xyz;
  std::int64_t n;
};

/** \brief The A* term: the Euclidean distance to the target (as the host computes it), 0 without one. */
struct Target
{
  float x, y, z;
  int on;
  // Landmarks (GeodesicLandmarks, L > 0): the table on the device, the target's row in it.
  const std::uint16_t* table = nullptr;
  const std::uint16_t* trow = nullptr;
  int L = 0;
  double unit = 1.0;
  __device__ __forceinline__ double
  h (const float* xyz, std::int64_t v) const
  {
    if (!on) return 0.0;
    const double dx = double (xyz[3 * v]) - x, dy = double (xyz[3 * v + 1]) - y, dz = double (xyz[3 * v + 2]) - z;
    const double e = sqrt (dx * dx + dy * dy + dz * dz);
    if (L == 0) return e;
    const double lb = landmarkBound (table + v * L, trow, static_cast<std::size_t> (L), unit); // the host's arithmetic
    return lb > e ? lb : e;
  }
};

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
constexpr int kRelax = 0, kFilter = 1, kDone = 2;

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

/** \brief kEdgeChunk edges [e0, end) of a point at distance du, their loads issued together before any
 *  atomic (a relax round is otherwise a chain of dependent loads an edge): the neighbours, the folded
 *  distances du + l, and the neighbours' distances as they read now (a plain read: distances only fall,
 *  so an edge whose fold is not below it cannot improve). */
struct EdgeChunk
{
  std::int32_t v[kEdgeChunk];
  double nd[kEdgeChunk];
  unsigned long long cur[kEdgeChunk];

  __device__ __forceinline__ void
  load (const Csr& g, const unsigned long long* dist, double du, std::int64_t e0, std::int64_t end)
  {
#pragma unroll
    for (int j = 0; j < kEdgeChunk; ++j) {
      const bool in = e0 + j < end;
      v[j] = in ? g.nbr[e0 + j] : 0;
      nd[j] = in ? du + static_cast<double> (g.len[e0 + j]) : 0.0;
    }
#pragma unroll
    for (int j = 0; j < kEdgeChunk; ++j) cur[j] = e0 + j < end ? dist[v[j]] : 0ull;
  }
  /** \brief Edge j's fold as bits when it may improve its neighbour, else kInf (also past the end). */
  __device__ __forceinline__ unsigned long long
  candidate (int j, std::int64_t e0, std::int64_t end) const
  {
    if (e0 + j >= end) return kInf;
    const unsigned long long nb = static_cast<unsigned long long> (__double_as_longlong (nd[j]));
    return nb < cur[j] ? nb : kInf;
  }
};

/** \brief f(v, d, bits of d) for every edge (u, v) whose fold d = d(u) + l may improve v, kEdgeChunk
 *  edges' loads at a time (the relax loop of both kinds of rounds). */
template <typename F>
__device__ __forceinline__ void
forEachCandidate (const Csr& g, const unsigned long long* dist, std::int32_t u, F f)
{
  const double du = __longlong_as_double (static_cast<long long> (dist[u]));
  for (std::int64_t e0 = g.off[u], end = g.off[u + 1]; e0 < end; e0 += kEdgeChunk) {
    EdgeChunk c;
    c.load (g, dist, du, e0, end);
#pragma unroll
    for (int j = 0; j < kEdgeChunk; ++j) {
      const unsigned long long nb = c.candidate (j, e0, end);
      if (nb != kInf) f (c.v[j], c.nd[j], nb);
    }
  }
}

/** \brief A relax round, this block's share (stride: the grid): every edge of the queued vertices. */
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

/** \brief Whether u is a tight predecessor of v: the fold reaches d(v) through u, and u comes first in
 *  (distance, index) order: the host Dijkstra's settling order (its heap of (distance, index) pairs), so
 *  no cycle either (zero-length edges). Not the A* key's order: h(u) <= l(u, v) + h(v) holds only to
 *  rounding (l is a float), so along a straight run toward the target the true predecessor may come
 *  after v by a last bit. */
__device__ __forceinline__ bool
tight (const unsigned long long* dist, std::int32_t u, std::int32_t v, double dv, float len)
{
  const unsigned long long bu = dist[u];
  if (bu == kInf) return false;
  const double du = __longlong_as_double (static_cast<long long> (bu));
  if (du + static_cast<double> (len) != dv) return false;
  return du < dv || (du == dv && u < v);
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

/** \brief A batch's work arrays: `slots` searches at once, one block each, every array `n` entries a slot
 *  (far_bits: (n + 31) / 32 words). Between searches every entry is at rest (distance +inf, stamp -1, far
 *  bit clear): a search puts back only the points it touched (its touched list). */
struct BatchSlots
{
  unsigned long long* dist;
  double* hv;         ///< the A* term of each touched point, kept for the filter rounds
  int* stamp;         ///< the round a point was last queued in
  unsigned* far_bits; ///< a point waits in the far pile
  std::int32_t *q0, *q1, *far, *touched;
  std::int64_t n, words;
};

/** \brief The searches of one call, and where their paths go (a pool that the blocks share out). */
struct BatchJob
{
  const std::int32_t* from;
  const std::int32_t* to;
  const Target* ts;
  const double* key0;
  int m;
  double delta;
  int* next;                     ///< the next search to take
  std::int32_t* pool;            ///< the paths, `to` first, each where its block reserved it
  unsigned long long pool_cap;   ///< entries
  unsigned long long* pool_used; ///< entries reserved (over pool_cap: those paths did not fit)
  unsigned long long* offset;    ///< search s: its path at pool[offset[s]] ...
  int* count;                    ///< ... of count[s] points (0: unreachable; negative: it did not fit)
  unsigned long long* length;    ///< its length's bits (kInf: unreachable)
  unsigned long long* stats;     ///< [0] rounds, [1] buckets, summed over the searches
  // Distances to a target set instead of paths (n_targets > 0): no A* term, each search stopped once
  // every target is final, their distances into tdist[s * n_targets + j] (+inf: unreachable).
  const std::int32_t* targets;
  int n_targets;
  double* tdist;
  int upper_from = -1; ///< >= 0: search s wants only targets j > upper_from + s (SsspBatch::distancesTo)
};

/** \brief Persistent blocks, one search at a time each: the same near-far as roundKernel (keys, bucket
 *  rule, stop rule: the same final points, so the same paths) with the block as the grid and
 *  __syncthreads as the round's barrier, the far set a pile of the points waiting (compacted at every
 *  filter) instead of a scan of all n, and a search's arrays reset through its touched list. A round
 *  costs a block barrier (~1 us) instead of a grid-wide arrival (~25 us), and the searches of a batch run
 *  side by side without waiting for each other's rounds. */
template <int kBlock>
__global__ void __launch_bounds__ (kBlock, 1024 / kBlock) blockSearchKernel (Csr g, BatchSlots sl, BatchJob job)
{
  using Scan = cub::BlockScan<int, kBlock>;
  __shared__ typename Scan::TempStorage scan_tmp;
  // s_nn[r & 1]: the points queued by round r (the other counter is the next round's, zeroed by thread
  // 0 while the others may still read this one).
  __shared__ int s_search, s_mode, s_round, s_qn, s_nn[2], s_fn, s_tn, s_early, s_count;
  __shared__ double s_T;
  __shared__ unsigned long long s_min, s_rounds, s_buckets, s_at;

  const std::int64_t base = static_cast<std::int64_t> (blockIdx.x) * sl.n;
  unsigned long long* dist = sl.dist + base;
  double* hv = sl.hv + base;
  int* stamp = sl.stamp + base;
  unsigned* far_bits = sl.far_bits + static_cast<std::int64_t> (blockIdx.x) * sl.words;
  std::int32_t *q0 = sl.q0 + base, *q1 = sl.q1 + base, *far = sl.far + base, *touched = sl.touched + base;
  const int tid = threadIdx.x, lane = tid & 31;

  for (;;) {
    if (tid == 0) s_search = atomicAdd (job.next, 1);
    __syncthreads ();
    const int s = s_search;
    if (s >= job.m) return;
    const Target t = job.ts[s];
    const std::int32_t from = job.from[s], to = job.to[s];
    const int first_target = job.upper_from >= 0 ? job.upper_from + s + 1 : 0; // the targets this search waits for
    if (tid == 0) {
      dist[from] = 0ull;
      hv[from] = t.h (g.xyz, from);
      touched[0] = from;
      q0[0] = from;
      s_tn = 1;
      s_qn = 1;
      s_nn[0] = s_nn[1] = 0;
      s_fn = 0;
      s_round = 0;
      s_mode = kRelax;
      s_T = job.key0[s] + job.delta;
      s_early = 0;
      s_rounds = 0;
      s_buckets = 0;
    }
    __syncthreads ();
    for (;;) {
      const int mode = s_mode, round = s_round;
      const double T = s_T;
      if (mode == kDone) break;
      std::int32_t* next = (round & 1) ? q0 : q1;
      if (mode == kRelax) {
        const std::int32_t* q = (round & 1) ? q1 : q0;
        const int qn = s_qn;
        for (int i = tid; i < qn; i += kBlock) {
          forEachCandidate (g, dist, q[i], [&] (std::int32_t v, double nd, unsigned long long nb) {
            const unsigned long long old = atomicMin (dist + v, nb);
            if (nb >= old) return;
            const double h = t.h (g.xyz, v);
            if (old == kInf) { // first touched: remembered for the reset, its term for the filters
              touched[atomicAdd (&s_tn, 1)] = v;
              hv[v] = h;
            }
            if (nd + h < T) {
              if (atomicExch (stamp + v, round) != round) next[atomicAdd (s_nn + (round & 1), 1)] = v;
            } else {
              const unsigned bit = 1u << (v & 31);
              if (!(atomicOr (far_bits + (v >> 5), bit) & bit)) far[atomicAdd (&s_fn, 1)] = v;
            }
          });
        }
        __syncthreads ();
        const int nn = s_nn[round & 1];
        bool stop = false;
        if (nn == 0) { // the bucket is complete: every point whose key is below T is final
          auto settled = [&] (std::int32_t v) {
            const unsigned long long b = dist[v];
            return b != kInf && __longlong_as_double (static_cast<long long> (b)) + 1e-6 * T < T;
          };
          if (job.n_targets > 0) {
            int all = 1;
            for (int i = first_target + tid; i < job.n_targets; i += kBlock) all &= settled (job.targets[i]) ? 1 : 0;
            stop = __syncthreads_and (all) != 0;
          } else {
            stop = settled (to);
          }
        }
        if (tid == 0) {
          ++s_rounds;
          s_nn[(round + 1) & 1] = 0;
          if (nn > 0) {
            s_qn = nn;
            s_round = round + 1;
          } else {
            ++s_buckets;
            if (stop) {
              s_mode = kDone;
              s_early = 1;
            } else {
              s_T = T + job.delta;
              s_mode = kFilter;
              s_min = kInf;
              s_round = round + 1;
            }
          }
        }
        __syncthreads ();
      } else {
        // Filter: the pile's points now below T are queued, the others kept (in order, compacted in
        // place: a kept point moves only toward the front, to an entry already read).
        const int fn = s_fn;
        int kept = 0;
        unsigned long long least = kInf;
        for (int b = 0; b < fn; b += kBlock) {
          const int i = b + tid;
          int keep = 0;
          std::int32_t v = -1;
          if (i < fn) {
            v = far[i];
            const double key = __longlong_as_double (static_cast<long long> (dist[v])) + hv[v];
            if (key < T) {
              atomicAnd (far_bits + (v >> 5), ~(1u << (v & 31)));
              if (atomicExch (stamp + v, round) != round) next[atomicAdd (s_nn + (round & 1), 1)] = v;
            } else {
              keep = 1;
              const unsigned long long kb = static_cast<unsigned long long> (__double_as_longlong (key));
              least = kb < least ? kb : least;
            }
          }
          int pos = 0, total = 0;
          Scan (scan_tmp).ExclusiveSum (keep, pos, total);
          if (keep) far[kept + pos] = v;
          kept += total;
          __syncthreads (); // scan_tmp reused
        }
        if (least != kInf) atomicMin (&s_min, least);
        __syncthreads ();
        if (tid == 0) {
          s_fn = kept;
          const int nn = s_nn[round & 1];
          s_nn[(round + 1) & 1] = 0;
          if (nn > 0) {
            s_qn = nn;
            s_mode = kRelax;
          } else if (kept == 0) {
            s_mode = kDone; // nothing far: every reachable point is final
          } else {
            s_T = __longlong_as_double (static_cast<long long> (s_min)) + job.delta; // over the empty buckets
            s_min = kInf;
          }
          s_round = round + 1;
        }
        __syncthreads ();
      }
    }
    // The path, walked back from `to` by warp 0 (lanes over the edges): at each point the least tight
    // predecessor among the final points (the rule of predKernel after unsettleKernel).
    const bool early = s_early != 0;
    const double T = s_T;
    auto final_ = [&] (std::int32_t u, unsigned long long bu) {
      return bu != kInf && (!early || __longlong_as_double (static_cast<long long> (bu)) + hv[u] < T);
    };
    if (job.n_targets > 0) {
      for (int i = tid; i < job.n_targets; i += kBlock) {
        const std::int32_t v = job.targets[i];
        const unsigned long long b = dist[v];
        job.tdist[static_cast<std::int64_t> (s) * job.n_targets + i] = i >= first_target && final_ (v, b)
                                                                           ? __longlong_as_double (static_cast<long long> (b))
                                                                           : __longlong_as_double (static_cast<long long> (kInf));
      }
    } else if (tid < 32) {
      const unsigned long long bt = dist[to];
      int c = 0;
      if (final_ (to, bt)) {
        std::int32_t v = to;
        for (; c < sl.n;) {
          if (lane == 0) q0[c] = v;
          ++c;
          if (v == from) break;
          const double dv = __longlong_as_double (static_cast<long long> (dist[v]));
          std::int32_t best = 0x7fffffff;
          for (std::int64_t e = g.off[v] + lane, end = g.off[v + 1]; e < end; e += 32) {
            const std::int32_t u = g.nbr[e];
            const unsigned long long bu = dist[u];
            if (u < best && final_ (u, bu) && tight (dist, u, v, dv, g.len[e])) best = u;
          }
          for (int o = 16; o > 0; o >>= 1) best = min (best, __shfl_xor_sync (0xffffffffu, best, o));
          if (best == 0x7fffffff) break; // cannot happen on a fixed point
          v = best;
        }
        if (lane == 0 && (c == 0 || q0[c - 1] != from)) c = -c;
      }
      if (lane == 0) {
        s_count = c;
        s_at = 0;
        if (c > 0) s_at = atomicAdd (job.pool_used, static_cast<unsigned long long> (c));
        job.length[s] = c > 0 ? bt : kInf;
        job.offset[s] = s_at;
        const bool fits = c > 0 && s_at + static_cast<unsigned long long> (c) <= job.pool_cap;
        job.count[s] = c > 0 ? (fits ? c : -1) : 0;
        if (c > 0 && !fits) s_count = 0;
      }
      __syncwarp ();
      const int cc = s_count;
      const unsigned long long at = s_at;
      for (int i = lane; i < cc; i += 32) job.pool[at + i] = q0[i];
    }
    __syncthreads ();
    // Back to rest: the touched points only.
    const int tn = s_tn;
    for (int i = tid; i < tn; i += kBlock) {
      const std::int32_t v = touched[i];
      dist[v] = kInf;
      stamp[v] = -1;
      far_bits[v >> 5] = 0u; // every far bit belongs to a touched point, all of which are cleared here
    }
    if (tid == 0) {
      atomicAdd (job.stats, s_rounds);
      atomicAdd (job.stats + 1, s_buckets);
    }
    __syncthreads ();
  }
}

__global__ void
restKernel (BatchSlots sl, std::int64_t slots)
{
  const std::int64_t i = tid ();
  if (i < slots * sl.n) {
    sl.dist[i] = kInf;
    sl.stamp[i] = -1;
  }
  if (i < slots * sl.words) sl.far_bits[i] = 0u;
}

/** \brief The graph's arrays on one GPU. */
class CudaGraph : public SsspGraph
{
public:
  CudaGraph (const DevicePool& pool, std::size_t i, const GeodesicGraph& g, const float* xyz, double delta)
      : dev (pool.device (i)), n (static_cast<std::int64_t> (g.n))
  {
    if (!dev.isCuda ()) throw InvalidArgument ("pcl_multigpu: makeCudaSsspGraph needs a CUDA device");
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev.ordinal));
    const std::size_t m = g.nbr.size ();
    off.reserve (dev, g.n + 1);
    nbr.reserve (dev, std::max<std::size_t> (m, 1));
    len.reserve (dev, std::max<std::size_t> (m, 1));
    pts.reserve (dev, std::max<std::size_t> (3 * g.n, 1));
    auto up = [&] (void* dst, const void* src, std::size_t bytes) {
      if (bytes) PCL_MULTIGPU_CUDA_CHECK (cudaMemcpy (dst, src, bytes, cudaMemcpyHostToDevice));
    };
    up (off.data (), g.offsets.data (), (g.n + 1) * sizeof (std::int64_t));
    up (nbr.data (), g.nbr.data (), m * sizeof (std::int32_t));
    up (len.data (), g.length.data (), m * sizeof (float));
    if (xyz) up (pts.data (), xyz, 3 * g.n * sizeof (float));
    host_xyz = xyz;
    double mean = 0;
    for (float l : g.length) mean += l;
    mean = m ? mean / static_cast<double> (m) : 1.0;
    if (!(delta > 0)) {
      double factor = 16.0; // runs 9-10 (1M sphere): full field 30.1 / 26.6 / 24.0 / 22.4 ms at 4 / 8 / 16 / 32, A* 8.5-9.3 ms at all
      factor = std::max (0.01, envNumber ("PCL_MULTIGPU_SSSP_DELTA", factor));
      delta = factor * mean;
    }
    this->delta = delta > 0 ? delta : 1.0;
    mean_edge = mean > 0 ? mean : this->delta;
  }
  std::size_t
  laneBytes () const override
  {
    return static_cast<std::size_t> (std::max<std::int64_t> (n, 1)) * (8 + 1 + 6 * 4) + 4096;
  }
  Csr csr () const { return Csr{off.data (), nbr.data (), len.data (), pts.data (), n}; }
  /** \brief The A* term toward `to` and the key of `from` (its Euclidean distance to `to`). */
  Target
  targetOf (std::int32_t from, std::int32_t to, double& key0) const
  {
    if (!host_xyz) throw InvalidArgument ("pcl_multigpu: the CUDA shortest paths need the points (A*)");
    const float* pt = host_xyz + 3 * static_cast<std::size_t> (to);
    const float* pf = host_xyz + 3 * static_cast<std::size_t> (from);
    Target t{pt[0], pt[1], pt[2], 1};
    const double dx = double (pf[0]) - t.x, dy = double (pf[1]) - t.y, dz = double (pf[2]) - t.z;
    key0 = std::sqrt (dx * dx + dy * dy + dz * dz);
    if (landmarks) { // the device's h(from), computed here the same way
      t.table = lm_table.data ();
      t.trow = lm_table.data () + static_cast<std::size_t> (to) * landmarks->count;
      t.L = static_cast<int> (landmarks->count);
      t.unit = landmarks->unit;
      key0 = std::max (key0, landmarks->bound (static_cast<std::size_t> (to), static_cast<std::size_t> (from)));
    }
    return t;
  }
  void
  setLandmarks (const GeodesicLandmarks* lm) override
  {
    landmarks = lm && lm->count > 0 ? lm : nullptr;
    if (!landmarks) {
      lm_table.release ();
      return;
    }
    if (lm->table.size () != static_cast<std::size_t> (n) * lm->count)
      throw InvalidArgument ("pcl_multigpu: landmarks of another graph given to the CUDA search");
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev.ordinal));
    lm_table.reserve (dev, lm->table.size ());
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpy (lm_table.data (), lm->table.data (), lm->table.size () * sizeof (std::uint16_t), cudaMemcpyHostToDevice));
  }

  Device dev;
  std::int64_t n = 0;
  double delta = 1.0;
  double mean_edge = 1.0; ///< the mean edge length (the batch engine's bucket unit)
  const float* host_xyz = nullptr; ///< the caller's packed points (GeodesicSearch keeps them)
  const GeodesicLandmarks* landmarks = nullptr; ///< the caller's (GeodesicSearch keeps them), or none
  DeviceBuffer<std::uint16_t> lm_table;         ///< their table on this device
  DeviceBuffer<std::int64_t> off;
  DeviceBuffer<std::int32_t> nbr;
  DeviceBuffer<float> len, pts;
};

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

/** \brief Batches of A* searches on one device: persistent blocks (blockSearchKernel), each taking the
 *  next search of the call until none is left; as many blocks as fit the device at once and its memory
 *  (36 bytes a point a block). The paths come back through a pool that grows (and the searches that did
 *  not fit run again) when a call needs more. */
class CudaSsspBatch : public SsspBatch
{
  /** \brief Bucket widths of the path searches, in mean edge lengths. Narrow: inside a bucket the search
   *  is Bellman-Ford (a point improved again each time a shorter, many-hop path reaches it), and an A*
   *  key varies little across its lens (landmarks: even less), so wide buckets multiply the work; a
   *  filter round costs only its pile. Counted on the 1M sphere by bench/geodesic --bucket-work (the
   *  engine emulated on the host, 40 pairs): edges scanned a path 3.89M / 0.98M / 0.87M / 0.78M at 32 /
   *  1 / 0.5 / 0.25 edges (313 / 402 / 517 / 712 rounds) Euclidean, 7.07M / 0.66M / 0.35M / 0.23M / 0.17M
   *  at 32 / 1 / 0.5 / 0.25 / 0.125 (314 / 420 / 503 / 635 / 834 rounds) with 32 landmarks (run 18 ran
   *  32: 7.2 s / 21.1 s for 10,000 paths). */
  static constexpr double kWidthEuclidean = 0.5, kWidthLandmarks = 0.25;
  static constexpr int kMaxCall = 1 << 16; ///< searches a call (host arrays grow to the call's size)

public:
  CudaSsspBatch (std::shared_ptr<CudaGraph> graph, int slots) : graph_ (std::move (graph)), dev_ (graph_->dev), n_ (graph_->n)
  {
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev_.ordinal));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamCreateWithFlags (&stream_, cudaStreamNonBlocking));
    int sms = 0, per_sm = 0;
    PCL_MULTIGPU_CUDA_CHECK (cudaDeviceGetAttribute (&sms, cudaDevAttrMultiProcessorCount, dev_.ordinal));
    block_ = 256;
    const double block = envNumber ("PCL_MULTIGPU_SSSP_BLOCK", 256);
    block_ = block >= 512 ? 512 : block <= 128 ? 128 : 256;
    if (block_ == 128) PCL_MULTIGPU_CUDA_CHECK (cudaOccupancyMaxActiveBlocksPerMultiprocessor (&per_sm, blockSearchKernel<128>, 128, 0));
    else if (block_ == 512) PCL_MULTIGPU_CUDA_CHECK (cudaOccupancyMaxActiveBlocksPerMultiprocessor (&per_sm, blockSearchKernel<512>, 512, 0));
    else PCL_MULTIGPU_CUDA_CHECK (cudaOccupancyMaxActiveBlocksPerMultiprocessor (&per_sm, blockSearchKernel<256>, 256, 0));
    max_slots_ = std::max (1, std::min (slots, std::max (1, sms) * std::max (1, per_sm)));
    batch_width_ = envNumber ("PCL_MULTIGPU_SSSP_BATCH_DELTA", 0); // 0: the defaults kWidth*
    if (batch_width_ > 0) batch_width_ = std::max (1e-3, batch_width_);
    // For the tests: fewer blocks (several searches a block) and a small first pool (paths that do not fit).
    max_slots_ = std::max (1, std::min (max_slots_, static_cast<int> (envNumber ("PCL_MULTIGPU_SSSP_SLOTS", max_slots_))));
    first_pool_ = static_cast<std::size_t> (std::max (0.0, envNumber ("PCL_MULTIGPU_SSSP_POOL", 0))); // 0: sized by the call
    counters_.reserve (dev_, 4);
    h_counters_ = PinnedBuffer<unsigned long long> (4, true);
  }
  ~CudaSsspBatch () override
  {
    if (stream_) {
      cudaSetDevice (dev_.ordinal);
      cudaStreamSynchronize (stream_);
      cudaStreamDestroy (stream_);
    }
  }
  int capacity () const override { return kMaxCall; }

  void
  paths (const std::pair<std::int32_t, std::int32_t>* pairs, int m, std::vector<std::vector<std::int32_t>>& out, double* lengths) override
  {
    if (m > kMaxCall) throw InvalidArgument ("pcl_multigpu: a shortest-path batch over its capacity");
    if (!graph_->host_xyz) throw InvalidArgument ("pcl_multigpu: the CUDA shortest paths need the points (A*)");
    for (int s = 0; s < m; ++s)
      if (pairs[s].first < 0 || pairs[s].second < 0 || pairs[s].first >= n_ || pairs[s].second >= n_)
        throw InvalidArgument ("pcl_multigpu: geodesic path endpoint out of range");
    out.assign (static_cast<std::size_t> (m), {});
    for (int s = 0; s < m; ++s) lengths[s] = std::numeric_limits<double>::infinity ();
    if (m == 0) return;
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev_.ordinal));
    ready (m);
    grow (m);
    if (pool_cap_ == 0) growPool (first_pool_ ? first_pool_ : std::max<std::size_t> (std::size_t (1) << 22, static_cast<std::size_t> (m) * 1024));
    std::vector<int> todo (static_cast<std::size_t> (m));
    for (int s = 0; s < m; ++s) todo[static_cast<std::size_t> (s)] = s;
    rounds_ = buckets_ = 0;
    while (!todo.empty ()) { // after the first pass: the searches whose paths did not fit, into a pool that holds them
      const int k = static_cast<int> (todo.size ());
      for (int i = 0; i < k; ++i) {
        const auto& pr = pairs[todo[static_cast<std::size_t> (i)]];
        h_ends_.data ()[i] = pr.first;
        h_ends_.data ()[cap_ + i] = pr.second;
        h_target_.data ()[i] = graph_->targetOf (pr.first, pr.second, h_key0_.data ()[i]);
      }
      uploadSearches (k);
      const BatchJob job{ends_.data (),
                         ends_.data () + cap_,
                         target_.data (),
                         key0_.data (),
                         k,
                         (batch_width_ > 0 ? batch_width_ : graph_->landmarks ? kWidthLandmarks : kWidthEuclidean) * graph_->mean_edge,
                         reinterpret_cast<int*> (counters_.data () + 3),
                         pool_.data (),
                         static_cast<unsigned long long> (pool_cap_),
                         counters_.data () + 2,
                         offset_.data (),
                         count_.data (),
                         length_.data (),
                         counters_.data (),
                         nullptr,
                         0,
                         nullptr};
      launch (job);
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (h_counters_.data (), counters_.data (), 4 * sizeof (unsigned long long), cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (h_offset_.data (), offset_.data (), k * sizeof (unsigned long long), cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (h_count_.data (), count_.data (), k * sizeof (int), cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (h_length_.data (), length_.data (), k * sizeof (unsigned long long), cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream_));
      const unsigned long long used = h_counters_.data ()[2];
      rounds_ += static_cast<std::int64_t> (h_counters_.data ()[0]);
      buckets_ += static_cast<std::int64_t> (h_counters_.data ()[1]);
      const std::size_t got = static_cast<std::size_t> (std::min<unsigned long long> (used, pool_cap_));
      if (h_pool_.size () < got) h_pool_ = PinnedBuffer<std::int32_t> (std::max (got, 2 * h_pool_.size ()), true);
      if (got) PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (h_pool_.data (), pool_.data (), got * sizeof (std::int32_t), cudaMemcpyDeviceToHost, stream_));
      PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream_));
      std::vector<int> again;
      for (int i = 0; i < k; ++i) {
        const int s = todo[static_cast<std::size_t> (i)];
        const int c = h_count_.data ()[i];
        if (c < 0) {
          again.push_back (s);
          continue;
        }
        if (c == 0) continue; // unreachable
        const std::int32_t* p = h_pool_.data () + h_offset_.data ()[i];
        out[static_cast<std::size_t> (s)].assign (std::make_reverse_iterator (p + c), std::make_reverse_iterator (p));
        std::memcpy (&lengths[s], &h_length_.data ()[i], sizeof (double));
      }
      if (!again.empty ()) growPool (static_cast<std::size_t> (used));
      todo.swap (again);
    }
    dirty_ = false;
  }

  void
  distancesTo (const std::int32_t* sources, int m, const std::int32_t* targets, int t, double* out, int upper_from) override
  {
    if (m > kMaxCall) throw InvalidArgument ("pcl_multigpu: a shortest-path batch over its capacity");
    for (int s = 0; s < m; ++s)
      if (sources[s] < 0 || sources[s] >= n_) throw InvalidArgument ("pcl_multigpu: geodesic source index out of range: " + std::to_string (sources[s]));
    for (int j = 0; j < t; ++j)
      if (targets[j] < 0 || targets[j] >= n_) throw InvalidArgument ("pcl_multigpu: geodesic target index out of range: " + std::to_string (targets[j]));
    if (m == 0 || t == 0) return;
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev_.ordinal));
    ready (m);
    grow (m);
    for (int s = 0; s < m; ++s) {
      h_ends_.data ()[s] = sources[s];
      h_ends_.data ()[cap_ + s] = sources[s]; // `to`: unused, a valid index
      h_target_.data ()[s] = Target{0.f, 0.f, 0.f, 0}; // no A* term
      h_key0_.data ()[s] = 0.0;
    }
    const std::size_t cells = static_cast<std::size_t> (m) * static_cast<std::size_t> (t);
    targets_.reserve (dev_, static_cast<std::size_t> (t));
    tdist_.reserve (dev_, cells);
    uploadSearches (m);
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (targets_.data (), targets, t * sizeof (std::int32_t), cudaMemcpyHostToDevice, stream_));
    launch (BatchJob{ends_.data (), ends_.data () + cap_, target_.data (), key0_.data (), m, graph_->delta, reinterpret_cast<int*> (counters_.data () + 3),
                     nullptr, 0, counters_.data () + 2, nullptr, nullptr, nullptr, counters_.data (), targets_.data (), t, tdist_.data (), upper_from});
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (h_counters_.data (), counters_.data (), 4 * sizeof (unsigned long long), cudaMemcpyDeviceToHost, stream_));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (out, tdist_.data (), cells * sizeof (double), cudaMemcpyDeviceToHost, stream_));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream_));
    rounds_ = static_cast<std::int64_t> (h_counters_.data ()[0]);
    buckets_ = static_cast<std::int64_t> (h_counters_.data ()[1]);
    dirty_ = false;
  }

  /** \brief Rounds and buckets of the last call, summed over its searches. */
  void
  lastCounts (std::int64_t& rounds, std::int64_t& buckets) const override
  {
    rounds = rounds_;
    buckets = buckets_;
  }

private:
  /** \brief The blocks' work arrays for calls of m searches (up to max_slots_, grown by doubling: a call
   *  of a few searches does not take a third of the card), then at rest (restKernel) when they are new
   *  or a call failed part way. */
  void
  ready (int m)
  {
    const int want = std::min (max_slots_, std::max (1, m));
    if (want > slots_) {
      const int grown = std::min (max_slots_, std::max (want, 2 * slots_));
      slots_ = 0; // until every array below is in place (an allocation that throws leaves none usable)
      dirty_ = true;
      const std::size_t n = static_cast<std::size_t> (std::max<std::int64_t> (n_, 1));
      const std::size_t all = static_cast<std::size_t> (grown) * n;
      const std::size_t words = (n + 31) / 32;
      dist_.release ();
      hv_.release ();
      stamp_.release ();
      far_bits_.release ();
      q0_.release ();
      q1_.release ();
      far_.release ();
      touched_.release ();
      dist_.reserve (dev_, all);
      hv_.reserve (dev_, all);
      stamp_.reserve (dev_, all);
      far_bits_.reserve (dev_, static_cast<std::size_t> (grown) * words);
      q0_.reserve (dev_, all);
      q1_.reserve (dev_, all);
      far_.reserve (dev_, all);
      touched_.reserve (dev_, all);
      sl_ = BatchSlots{dist_.data (), hv_.data (), stamp_.data (), far_bits_.data (), q0_.data (), q1_.data (), far_.data (), touched_.data (),
                       static_cast<std::int64_t> (n), static_cast<std::int64_t> (words)};
      slots_ = grown;
    }
    if (dirty_) {
      const std::int64_t slots = slots_;
      restKernel<<<blocks (slots * sl_.n), kThreads, 0, stream_>>> (sl_, slots);
      PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("restKernel");
    }
    dirty_ = true; // until the call completes
  }

  /** \brief The first k searches of the host arrays (h_ends_: `from` at [0, k), `to` at [cap_, cap_ + k);
   *  targets and A* keys) to the device, the counters zeroed. */
  void
  uploadSearches (int k)
  {
    auto up = [&] (void* dst, const void* src, std::size_t bytes) {
      PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (dst, src, bytes, cudaMemcpyHostToDevice, stream_));
    };
    up (ends_.data (), h_ends_.data (), k * sizeof (std::int32_t));
    up (ends_.data () + cap_, h_ends_.data () + cap_, k * sizeof (std::int32_t));
    up (target_.data (), h_target_.data (), k * sizeof (Target));
    up (key0_.data (), h_key0_.data (), k * sizeof (double));
    PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counters_.data (), 0, 4 * sizeof (unsigned long long), stream_));
  }
  /** \brief The blocks over the job's searches (as many as there are slots, at most one a search). */
  void
  launch (const BatchJob& job)
  {
    const unsigned grid = static_cast<unsigned> (std::min (slots_, job.m));
    const Csr g = graph_->csr ();
    if (block_ == 128) blockSearchKernel<128><<<grid, 128, 0, stream_>>> (g, sl_, job);
    else if (block_ == 512) blockSearchKernel<512><<<grid, 512, 0, stream_>>> (g, sl_, job);
    else blockSearchKernel<256><<<grid, 256, 0, stream_>>> (g, sl_, job);
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("blockSearchKernel");
  }

  /** \brief Per-search arrays for calls of m searches. */
  void
  grow (int m)
  {
    if (m <= cap_) return;
    const int grown = std::max (m, std::min (kMaxCall, 2 * cap_));
    cap_ = 0; // until every array below is in place
    const std::size_t c = static_cast<std::size_t> (grown);
    ends_.reserve (dev_, 2 * c);
    target_.reserve (dev_, c);
    key0_.reserve (dev_, c);
    offset_.reserve (dev_, c);
    count_.reserve (dev_, c);
    length_.reserve (dev_, c);
    h_ends_ = PinnedBuffer<std::int32_t> (2 * c, true);
    h_target_ = PinnedBuffer<Target> (c, true);
    h_key0_ = PinnedBuffer<double> (c, true);
    h_offset_ = PinnedBuffer<unsigned long long> (c, true);
    h_count_ = PinnedBuffer<int> (c, true);
    h_length_ = PinnedBuffer<unsigned long long> (c, true);
    cap_ = grown;
  }
  void
  growPool (std::size_t entries)
  {
    if (entries <= pool_cap_) return;
    pool_cap_ = 0;
    pool_.reserve (dev_, entries);
    pool_cap_ = entries;
  }

  std::shared_ptr<CudaGraph> graph_;
  Device dev_;
  std::int64_t n_ = 0;
  int max_slots_ = 1, slots_ = 0, block_ = 256, cap_ = 0;
  bool dirty_ = true;
  double batch_width_ = 0; ///< PCL_MULTIGPU_SSSP_BATCH_DELTA (mean edges), else the defaults above
  std::int64_t rounds_ = 0, buckets_ = 0;
  cudaStream_t stream_ = nullptr;
  BatchSlots sl_{};
  DeviceBuffer<unsigned long long> dist_, offset_, length_, counters_;
  DeviceBuffer<double> hv_, key0_, tdist_;
  DeviceBuffer<int> stamp_, count_;
  DeviceBuffer<unsigned> far_bits_;
  DeviceBuffer<std::int32_t> q0_, q1_, far_, touched_, ends_, pool_, targets_;
  DeviceBuffer<Target> target_;
  std::size_t pool_cap_ = 0, first_pool_ = 0;
  PinnedBuffer<std::int32_t> h_ends_, h_pool_;
  PinnedBuffer<Target> h_target_;
  PinnedBuffer<double> h_key0_;
  PinnedBuffer<unsigned long long> h_offset_, h_counters_, h_length_;
  PinnedBuffer<int> h_count_;
};

} // namespace

std::shared_ptr<SsspGraph>
makeCudaSsspGraph (const DevicePool& pool, std::size_t i, const GeodesicGraph& g, const float* xyz, double delta)
{
  return std::make_shared<CudaGraph> (pool, i, g, xyz, delta);
}

std::unique_ptr<SsspDevice>
makeCudaSsspLane (const std::shared_ptr<SsspGraph>& graph)
{
  auto g = std::dynamic_pointer_cast<CudaGraph> (graph);
  if (!g) throw InvalidArgument ("pcl_multigpu: makeCudaSsspLane given no CUDA graph");
  return std::unique_ptr<SsspDevice> (new CudaSssp (std::move (g)));
}

std::unique_ptr<SsspBatch>
makeCudaSsspBatch (const std::shared_ptr<SsspGraph>& graph, int slots)
{
  auto g = std::dynamic_pointer_cast<CudaGraph> (graph);
  if (!g) throw InvalidArgument ("pcl_multigpu: makeCudaSsspBatch given no CUDA graph");
  return std::unique_ptr<SsspBatch> (new CudaSsspBatch (std::move (g), std::max (1, slots)));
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
