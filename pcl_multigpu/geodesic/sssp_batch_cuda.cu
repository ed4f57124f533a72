// The batch engine of the CUDA shortest paths: persistent blocks, a search a block (see sssp_backend.h
// for the algorithm, sssp_cuda.cu for the grid-wide searches that it matches point for point).
#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

#include <cub/cub.cuh>

#include "pcl_multigpu/geodesic/sssp_cuda.cuh"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

using namespace sssp;

constexpr int kSearchBlock = 256; ///< threads of a search's block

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
 *  side by side without waiting for each other's rounds.
 *  One function of ~220 lines on purpose: a persistent block's search is one loop whose state lives in
 *  shared memory and registers across __syncthreads; split into device functions it would pass a dozen
 *  shared variables by reference through every barrier, and the barriers' placement is the algorithm. */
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

/** \brief Batches of A* searches on one device: persistent blocks (blockSearchKernel), each taking the
 *  next search of the call until none is left; as many blocks as fit the device at once and its memory
 *  (36 bytes a point a block). The paths come back through a pool that grows (and the searches that did
 *  not fit run again) when a call needs more. */
class CudaSsspBatch : public SsspBatch
{
  /** \brief Bucket widths of the path searches, in mean edge lengths. Narrow: inside a bucket the search
   *  is Bellman-Ford (a point improved again each time a shorter, many-hop path reaches it), and an A*
   *  key varies little across its lens (landmarks: even less), so wide buckets multiply the work; a
   *  filter round costs only its pile. The widths were chosen by the edges scanned a path, counted by
   *  bench/geodesic --bucket-work (bench/RESULTS.md, geodesic). */
  static constexpr double kWidthEuclidean = 0.5, kWidthLandmarks = 0.25;
  static constexpr int kMaxCall = 1 << 16; ///< searches a call (host arrays grow to the call's size)

public:
  CudaSsspBatch (std::shared_ptr<CudaGraph> graph, int slots, const SsspOptions& options) : graph_ (std::move (graph)), dev_ (graph_->dev), n_ (graph_->n)
  {
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev_.ordinal));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamCreateWithFlags (&stream_, cudaStreamNonBlocking));
    int sms = 0, per_sm = 0;
    PCL_MULTIGPU_CUDA_CHECK (cudaDeviceGetAttribute (&sms, cudaDevAttrMultiProcessorCount, dev_.ordinal));
    PCL_MULTIGPU_CUDA_CHECK (cudaOccupancyMaxActiveBlocksPerMultiprocessor (&per_sm, blockSearchKernel<kSearchBlock>, kSearchBlock, 0));
    max_slots_ = std::max (1, std::min (slots, std::max (1, sms) * std::max (1, per_sm)));
    batch_width_ = options.batch_bucket_edges > 0 ? std::max (1e-3, options.batch_bucket_edges) : 0.0; // 0: the defaults kWidth*
    if (options.max_batch_blocks > 0) max_slots_ = std::min (max_slots_, options.max_batch_blocks);
    first_pool_ = options.first_path_pool; // 0: sized by the call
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
    blockSearchKernel<kSearchBlock><<<grid, kSearchBlock, 0, stream_>>> (g, sl_, job);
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
  int max_slots_ = 1, slots_ = 0, cap_ = 0;
  bool dirty_ = true;
  double batch_width_ = 0; ///< SsspOptions::batch_bucket_edges, else the defaults above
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

using sssp::CudaGraph;

std::unique_ptr<SsspBatch>
makeCudaSsspBatch (const std::shared_ptr<SsspGraph>& graph, int slots, const SsspOptions& options)
{
  auto g = std::dynamic_pointer_cast<CudaGraph> (graph);
  if (!g) throw InvalidArgument ("pcl_multigpu: makeCudaSsspBatch given no CUDA graph");
  return std::unique_ptr<SsspBatch> (new CudaSsspBatch (std::move (g), std::max (1, slots), options));
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
