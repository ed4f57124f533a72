/** \file sssp_cuda.cuh
 *  \brief What the two CUDA shortest-path files share (nvcc only): the graph's arrays on one GPU
 *  (CudaGraph), the device view of them, the A* term, and the relax loop's edge chunks. sssp_cuda.cu holds
 *  the grid-wide searches (a lane each), sssp_batch_cuda.cu the batch engine (a block a search). */
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <memory>

#include "pcl_multigpu/geodesic/sssp_backend.h"
#include "pcl_multigpu/geodesic/sssp_options.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/cuda_check.cuh"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/launch.cuh"

namespace pcl {
namespace multigpu {
namespace detail {
namespace sssp {
/** \brief A search's modes (the grid-wide Control's and the batch blocks'). */
constexpr int kRelax = 0, kFilter = 1, kDone = 2;
constexpr int kThreads = 256;
constexpr int kEdgeChunk = 4; ///< a queued point's edges whose loads a relaxing thread issues together
constexpr unsigned long long kInf = 0x7ff0000000000000ull; ///< +inf's bits: above every finite distance's

/** \brief Blocks of kThreads for n items, at least one (a launch of a round with an empty queue returns at
 *  once). */
inline unsigned
blocks (std::int64_t n)
{
  return std::max (1u, blocksFor (static_cast<std::size_t> (std::max<std::int64_t> (n, 0)), kThreads));
}
__device__ __forceinline__ std::int64_t
tid ()
{
  return static_cast<std::int64_t> (threadItem ());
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

/** \brief The graph's arrays on one GPU. */
class CudaGraph : public SsspGraph
{
public:
  CudaGraph (const DevicePool& pool, std::size_t i, const GeodesicGraph& g, const float* xyz, const SsspOptions& options)
      : dev (pool.device (i)), stream (static_cast<cudaStream_t> (pool.stream (i))), n (static_cast<std::int64_t> (g.n))
  {
    if (!dev.isCuda ()) throw InvalidArgument ("pcl_multigpu: makeCudaSsspGraph needs a CUDA device");
    PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (dev.ordinal));
    const std::size_t m = g.nbr.size ();
    off.reserve (dev, g.n + 1);
    nbr.reserve (dev, std::max<std::size_t> (m, 1));
    len.reserve (dev, std::max<std::size_t> (m, 1));
    pts.reserve (dev, std::max<std::size_t> (3 * g.n, 1));
    auto up = [&] (void* dst, const void* src, std::size_t bytes) {
      if (bytes) PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (dst, src, bytes, cudaMemcpyHostToDevice, stream));
    };
    up (off.data (), g.offsets.data (), (g.n + 1) * sizeof (std::int64_t));
    up (nbr.data (), g.nbr.data (), m * sizeof (std::int32_t));
    up (len.data (), g.length.data (), m * sizeof (float));
    if (xyz) up (pts.data (), xyz, 3 * g.n * sizeof (float));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream)); // the host arrays are the caller's
    host_xyz = xyz;
    double mean = 0;
    for (float l : g.length) mean += l;
    mean = m ? mean / static_cast<double> (m) : 1.0;
    const double delta = std::max (0.01, options.bucket_edges) * mean;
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
    PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (lm_table.data (), lm->table.data (), lm->table.size () * sizeof (std::uint16_t),
                                              cudaMemcpyHostToDevice, stream));
    PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream)); // the caller's table may go once this returns
  }

  Device dev;
  cudaStream_t stream = nullptr; ///< the pool's stream of this device: the uploads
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


} // namespace sssp
} // namespace detail
} // namespace multigpu
} // namespace pcl
