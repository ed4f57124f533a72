/** \file knn_warp.cuh
 *  \brief Exact kNN with one warp per query (CUDA only): the same search as knn_kernel.h's knnSearch
 *  (the same blocks, the same lower bounds and stopping test, so the same answer: the k smallest
 *  (squared distance, index) keys), with the work spread over the 32 lanes instead of one thread:
 *  - the cells of a block are looked at 32 at a time, one per lane (lower bound, point range);
 *  - their points are scanned as one flat array, 32 candidates per step, each lane finding its cell by a
 *    binary search over the lanes' prefix sums (shuffles): a cell of 2 points costs no more than a lane;
 *  - the candidate list, K = 32 R keys sorted ascending over (register r, lane), stays in registers (lane
 *    j holds entries 32 r + j); a step's survivors (key below the current k-th) enter one by one (a
 *    shuffle-shift of the list) when they are few, else the step's 32 keys are sorted (bitonic, across the
 *    lanes) and merged (min against the reversed chunk, then a bitonic merge of the 32 R entries).
 *  Every decision is warp-uniform (the bound, the count, the block), so all lanes run the same path.
 *  The portable functor stays the definition (and the CPU backend); test_knn's cuda cases compare both. */
#pragma once

#include <cstdint>

#include "pcl_multigpu/grid/grid.h"
#include "pcl_multigpu/knn/knn_kernel.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace warpknn {

constexpr unsigned kFull = 0xffffffffu;

/** Survivors of a step from which the step is sorted and merged rather than inserted one by one. */
constexpr int kMergeFrom = 6;

__device__ __forceinline__ std::uint64_t
shfl (std::uint64_t v, int src)
{
  return __shfl_sync (kFull, v, src);
}

__device__ __forceinline__ std::uint64_t
umin (std::uint64_t a, std::uint64_t b)
{
  return a < b ? a : b;
}

__device__ __forceinline__ std::uint64_t
umax (std::uint64_t a, std::uint64_t b)
{
  return a < b ? b : a;
}

/** \brief The candidate list of one warp: K = 32 R keys, ascending over (r, lane); ~0 past count. */
template <int R>
struct WarpList
{
  std::uint64_t e[R];
  int k;          ///< neighbours wanted (k <= 32 R)
  int count;      ///< candidates kept (at most 32 R), warp-uniform
  std::uint64_t worst; ///< the k-th key once count >= k, else ~0: warp-uniform
  float cap2;

  __device__ void
  clear ()
  {
#pragma unroll
    for (int r = 0; r < R; ++r) e[r] = ~std::uint64_t (0);
    count = 0;
    worst = ~std::uint64_t (0);
  }

  __device__ float bound () const { return count < k ? cap2 : bitsFloat (static_cast<std::uint32_t> (worst >> 32)); }

  __device__ void
  updateWorst ()
  {
    if (count < k) return;
    const int kr = (k - 1) >> 5, kl = (k - 1) & 31;
    std::uint64_t v = e[0];
#pragma unroll
    for (int r = 1; r < R; ++r)
      if (r == kr) v = e[r];
    worst = shfl (v, kl);
  }

  /** Insert key x (warp-uniform) below worst: everything above it moves one place up. */
  __device__ void
  insert (std::uint64_t x, int lane)
  {
    std::uint64_t up[R], wrap[R];
#pragma unroll
    for (int r = 0; r < R; ++r) {
      up[r] = __shfl_up_sync (kFull, e[r], 1);
      wrap[r] = shfl (e[r], 31);
    }
#pragma unroll
    for (int r = 0; r < R; ++r) {
      const bool first = lane == 0 && r == 0;
      const std::uint64_t prev = lane == 0 ? (r > 0 ? wrap[r > 0 ? r - 1 : 0] : 0) : up[r];
      if (e[r] > x) e[r] = (!first && prev > x) ? prev : x;
    }
    count = count < 32 * R ? count + 1 : count;
    updateWorst ();
  }

  /** Merge one key per lane (~0 for none; n of them real, warp-uniform). */
  __device__ void
  merge (std::uint64_t c, int n, int lane)
  {
    // Bitonic sort of the 32 keys, ascending over the lanes.
#pragma unroll
    for (int size = 2; size <= 32; size <<= 1) {
#pragma unroll
      for (int s = size >> 1; s > 0; s >>= 1) {
        const std::uint64_t o = __shfl_xor_sync (kFull, c, s);
        const bool keep_min = ((lane & s) == 0) == ((lane & size) == 0 || size == 32);
        c = keep_min ? umin (c, o) : umax (c, o);
      }
    }
    // The 32 R smallest of list and chunk: min against the chunk reversed (a bitonic sequence), then
    // a bitonic merge.
    e[R - 1] = umin (e[R - 1], shfl (c, 31 - lane));
#pragma unroll
    for (int rs = R / 2; rs > 0; rs >>= 1) {
#pragma unroll
      for (int r = 0; r < R; ++r) {
        if (r & rs) continue;
        const std::uint64_t a = e[r], b = e[r + rs];
        e[r] = umin (a, b);
        e[r + rs] = umax (a, b);
      }
    }
#pragma unroll
    for (int s = 16; s > 0; s >>= 1) {
#pragma unroll
      for (int r = 0; r < R; ++r) {
        const std::uint64_t o = __shfl_xor_sync (kFull, e[r], s);
        e[r] = (lane & s) ? umax (e[r], o) : umin (e[r], o);
      }
    }
    count = count + n < 32 * R ? count + n : 32 * R;
    updateWorst ();
  }

  /** Write the row: indices and squared distances, -1 / +inf past count (coalesced over the lanes). */
  __device__ void
  write (std::int32_t* idx, float* d2, std::int32_t* cnt, int lane) const
  {
    const int c = count < k ? count : k;
#pragma unroll
    for (int r = 0; r < R; ++r) {
      const int j = 32 * r + lane;
      if (j >= k) break;
      idx[j] = j < c ? static_cast<std::int32_t> (static_cast<std::uint32_t> (e[r])) : -1;
      d2[j] = j < c ? bitsFloat (static_cast<std::uint32_t> (e[r] >> 32)) : INFINITY;
    }
    if (lane == 0) *cnt = c;
  }
};

/** \brief Scan the points of the lanes' ranges (lane t: [begin, begin + len)) as one flat array, 32 per
 *  step, offering each to the list. */
template <int R>
__device__ void
scanRanges (const GridView& g, const float q[3], std::uint32_t begin, std::uint32_t len, WarpList<R>& list, int lane)
{
  // Inclusive prefix sum of the lengths over the lanes.
  std::uint32_t incl = len;
#pragma unroll
  for (int s = 1; s < 32; s <<= 1) {
    const std::uint32_t o = __shfl_up_sync (kFull, incl, s);
    if (lane >= s) incl += o;
  }
  const std::uint32_t total = __shfl_sync (kFull, incl, 31);
  const std::uint32_t shift = begin - (incl - len); // point = shift + flat position, for this lane's cell
  for (std::uint32_t f0 = 0; f0 < total; f0 += 32) {
    const std::uint32_t f = f0 + static_cast<std::uint32_t> (lane);
    // The owner: the first lane whose inclusive prefix exceeds f.
    int t = 0;
#pragma unroll
    for (int s = 16; s > 0; s >>= 1) {
      const std::uint32_t v = __shfl_sync (kFull, incl, t + s - 1);
      if (v <= f) t += s;
    }
    const std::uint32_t base = __shfl_sync (kFull, shift, t & 31);
    std::uint64_t key = ~std::uint64_t (0);
    std::int32_t index = -1;
    if (f < total) {
      const GridPoint p = g.points[base + f];
      index = p.index;
      const float d = squaredDistance (q[0], q[1], q[2], p.x, p.y, p.z);
      if (d < list.cap2) {
        const std::uint64_t kk = KnnList::pack (d, p.index);
        if (kk < list.worst) key = kk;
      }
    }
    unsigned s = __ballot_sync (kFull, key != ~std::uint64_t (0));
    const int n = __popc (s);
    if (n >= kMergeFrom) {
      list.merge (key, n, lane);
    } else {
      while (s) {
        const int src = __ffs (s) - 1;
        s &= s - 1;
        const std::uint64_t x = shfl (key, src);
        if (x < list.worst) list.insert (x, lane);
      }
    }
    // knn_kernel.h's coincidentFull(), for the step's last point: the rest of its cell cannot enter, so
    // the scan goes on at the end of that cell (its owner's inclusive prefix), when that lies beyond this
    // step. Warp-uniform.
    if ((list.worst >> 32) == 0) {
      const int last = total - f0 < 32u ? static_cast<int> (total - f0) - 1 : 31;
      const std::int32_t last_index = __shfl_sync (kFull, index, last);
      const int owner = __shfl_sync (kFull, t, last);
      const std::uint32_t cell_end = __shfl_sync (kFull, incl, owner & 31);
      if (coincidentFull (list.worst, last_index) && cell_end > f0 + 32u) f0 = cell_end - 32u; // the loop adds 32
    }
  }
}

/** \brief visitBox of knn_kernel.h for a warp: the cells of [b0, b1] at `level`, clipped to the grid and
 *  the current ball, minus [s0, s1] (s0 > s1: none), those within the bound, 32 cells per round. */
template <int R>
__device__ void
visitBoxWarp (const GridView& g, const float q[3], int level, const std::int32_t b0[3], const std::int32_t b1[3],
              const std::int32_t s0[3], const std::int32_t s1[3], WarpList<R>& list, int lane)
{
  std::int32_t lo[3], hi[3];
  if (!clipBox (g, q, level, b0, b1, list.bound (), lo, hi)) return;
  const std::int32_t nx = hi[0] - lo[0] + 1, ny = hi[1] - lo[1] + 1, nz = hi[2] - lo[2] + 1;
  const std::int32_t ncell = nx * ny * nz;
  for (std::int32_t c0 = 0; c0 < ncell; c0 += 32) {
    const std::int32_t id = c0 + lane;
    std::uint32_t b = 0, len = 0;
    if (id < ncell) {
      const std::int32_t c[3] = {lo[0] + id % nx, lo[1] + (id / nx) % ny, lo[2] + id / (nx * ny)};
      const bool skipped = c[0] >= s0[0] && c[0] <= s1[0] && c[1] >= s0[1] && c[1] <= s1[1] && c[2] >= s0[2] && c[2] <= s1[2];
      if (!skipped && !(g.cellLowerBound2 (q, c, level) > list.bound ())) {
        std::uint32_t e;
        g.cellRange (static_cast<std::uint32_t> (c[0]), static_cast<std::uint32_t> (c[1]), static_cast<std::uint32_t> (c[2]), level, b, e);
        len = e - b;
      }
    }
    scanRanges (g, q, b, len, list, lane);
  }
}

/** \brief The level-0 block: the query's cell and the 26 around it, one per lane, own cell first and
 *  then visitShell1Fixed's near-to-far order (so that the bound tightens early). */
template <int R>
__device__ void
visitBlock0Warp (const GridView& g, const float q[3], const std::int32_t c[3], WarpList<R>& list, int lane)
{
  std::uint32_t b = 0, len = 0;
  if (lane < 27) {
    std::int32_t cc[3];
    bool inside = true;
    if (lane == 0) {
      for (int a = 0; a < 3; ++a) {
        cc[a] = c[a];
        inside = inside && cc[a] >= 0 && cc[a] < g.p.dims[a];
      }
    } else {
      std::int32_t s[3];
      nearSides (g, q, c, s);
      inside = shell1FixedCell (g, c, s, lane - 1, cc);
    }
    if (inside && !(g.cellLowerBound2 (q, cc, 0) > list.bound ())) {
      std::uint32_t e;
      g.cellRange (static_cast<std::uint32_t> (cc[0]), static_cast<std::uint32_t> (cc[1]), static_cast<std::uint32_t> (cc[2]), 0, b, e);
      len = e - b;
    }
  }
  scanRanges (g, q, b, len, list, lane);
}

/** \brief coarseLevels()'s search for a warp: visitBoxWarp with its list. */
template <int R>
struct WarpBoxes
{
  const GridView& g;
  const float* q;
  WarpList<R>& list;
  int lane;
  __device__ float bound () const { return list.bound (); }
  __device__ void
  box (int level, const std::int32_t b0[3], const std::int32_t b1[3], const std::int32_t s0[3], const std::int32_t s1[3])
  {
    visitBoxWarp (g, q, level, b0, b1, s0, s1, list, lane);
  }
};

/** \brief knnSearch for a warp: the same blocks and stopping test (coarseLevels() shared). */
template <int R>
__device__ void
knnSearchWarp (const GridView& g, float qx, float qy, float qz, WarpList<R>& list, int lane)
{
  list.clear ();
  if (g.p.n_valid == 0 || list.k <= 0 || !finite3 (qx, qy, qz)) return;
  const float q[3] = {qx, qy, qz};
  const std::int32_t c[3] = {g.cellCoord (qx, 0), g.cellCoord (qy, 1), g.cellCoord (qz, 2)};
  bool exhausted = false;
  std::int32_t s0[3], s1[3];
  for (int a = 0; a < 3; ++a) {
    s0[a] = c[a] - 1;
    s1[a] = c[a] + 1;
  }
  visitBlock0Warp (g, q, c, list, lane);
  const float out2 = g.outsideLowerBound2 (q, s0, s1, exhausted);
  if (exhausted || out2 > list.bound ()) return;
  WarpBoxes<R> boxes{g, q, list, lane};
  coarseLevels (g, q, c, s0, s1, boxes);
}

} // namespace warpknn
} // namespace detail
} // namespace multigpu
} // namespace pcl
