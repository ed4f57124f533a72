// The CUDA backend's grid: built on the device (keys, CUB radix sort, run-length compaction, optional
// dense table), and the staging of query batches (upload, cell order, self ranges).
#include "pcl_multigpu/grid/grid_cuda.cuh"

#include <cub/cub.cuh>

#include <algorithm>
#include <vector>

#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/staging.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {

__global__ void
keysKernel (GridView g, const char* raw, std::size_t stride, std::size_t n, std::uint64_t invalid_key, std::uint64_t* keys,
            std::uint32_t* values)
{
  const std::size_t i = threadItem ();
  if (i >= n) return;
  const float* p = rawPoint (raw, stride, i);
  const float x = p[0], y = p[1], z = p[2];
  keys[i] = finite3 (x, y, z) ? g.pointKey (x, y, z) : invalid_key;
  values[i] = static_cast<std::uint32_t> (i);
}

/** \brief The bounding box and the count of the finite points (the device's hostBoundingBox): per thread over
 *  a grid-stride range, per warp by shuffles, then one atomic per warp and value. box[0..2] minima,
 *  box[3..5] maxima, as orderedBits; box[6] the finite points. */
__global__ void
boundsKernel (const char* raw, std::size_t stride, std::size_t n, unsigned long long* box)
{
  float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  unsigned c = 0;
  for (std::size_t i = threadItem (); i < n; i += static_cast<std::size_t> (gridDim.x) * blockDim.x) {
    const float* p = rawPoint (raw, stride, i);
    const float x = p[0], y = p[1], z = p[2];
    if (!finite3 (x, y, z)) continue;
    ++c;
    lo[0] = fminf (lo[0], x);
    lo[1] = fminf (lo[1], y);
    lo[2] = fminf (lo[2], z);
    hi[0] = fmaxf (hi[0], x);
    hi[1] = fmaxf (hi[1], y);
    hi[2] = fmaxf (hi[2], z);
  }
  for (int o = 16; o > 0; o >>= 1) {
    c += __shfl_xor_sync (0xffffffffu, c, o);
    for (int a = 0; a < 3; ++a) {
      lo[a] = fminf (lo[a], __shfl_xor_sync (0xffffffffu, lo[a], o));
      hi[a] = fmaxf (hi[a], __shfl_xor_sync (0xffffffffu, hi[a], o));
    }
  }
  if ((threadIdx.x & 31) != 0 || c == 0) return;
  atomicAdd (box + 6, static_cast<unsigned long long> (c));
  for (int a = 0; a < 3; ++a) {
    atomicMin (box + a, static_cast<unsigned long long> (orderedBits (lo[a])));
    atomicMax (box + 3 + a, static_cast<unsigned long long> (orderedBits (hi[a])));
  }
}

__global__ void
gatherKernel (const char* raw, std::size_t stride, const std::uint32_t* order, std::size_t nv, GridPoint* out)
{
  const std::size_t j = threadItem ();
  if (j >= nv) return;
  const std::uint32_t i = order[j];
  const float* p = rawPoint (raw, stride, i);
  out[j] = GridPoint{p[0], p[1], p[2], static_cast<std::int32_t> (i)};
}

__global__ void
denseKernel (const std::uint64_t* sorted_keys, std::uint32_t nv, std::uint64_t size, std::uint32_t* dense)
{
  const std::uint64_t m = threadItem ();
  if (m > size) return;
  std::uint32_t a = 0, b = nv;
  while (a < b) {
    const std::uint32_t mid = (a + b) >> 1;
    if (sorted_keys[mid] < m) a = mid + 1;
    else b = mid;
  }
  dense[m] = a;
}

__global__ void
iotaKernel (std::uint32_t* v, std::size_t n)
{
  const std::size_t i = threadItem ();
  if (i < n) v[i] = static_cast<std::uint32_t> (i);
}

__global__ void
rangeFlagsKernel (const GridPoint* points, std::size_t nv, std::size_t begin, std::size_t end, char* flags)
{
  const std::size_t j = threadItem ();
  if (j >= nv) return;
  const std::size_t i = static_cast<std::size_t> (points[j].index);
  flags[j] = (i >= begin && i < end) ? 1 : 0;
}

__global__ void
whereKernel (const GridPoint* points, std::size_t nv, std::uint32_t* where)
{
  const std::size_t j = threadItem ();
  if (j < nv) where[points[j].index] = static_cast<std::uint32_t> (j);
}

__global__ void
indexKernel (const GridPoint* points, std::size_t nv, std::uint32_t* out)
{
  const std::size_t j = threadItem ();
  if (j < nv) out[j] = static_cast<std::uint32_t> (points[j].index);
}

} // namespace

CudaGrid::CudaGrid (const DevicePool& pool, std::size_t i)
: device_ (pool.device (i)), stream_ (static_cast<cudaStream_t> (pool.stream (i)))
{
  PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (device_.ordinal));
}

void
CudaGrid::sync () const
{
  PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (stream_));
}

void
CudaGrid::copy (void* dst, const void* src, std::size_t bytes)
{
  copyStaged (dst, src, bytes, stream_); // pinned chunks when the host side is pageable (staging.h)
}

void
CudaGrid::copyIn (void* dst, const void* src, std::size_t bytes)
{
  copyStaged (dst, src, bytes, stream_);
}

std::size_t
CudaGrid::scratchBytes () const
{
  return qraw_.bytes () + keys_[0].bytes () + keys_[1].bytes () + values_[0].bytes () + values_[1].bytes () + flags_.bytes () +
         runs_.bytes () + temp_.bytes () + work_.bytes ();
}

GridView
CudaGrid::view () const
{
  return GridView::of (params_, points_.data (), cell_keys_.data (), cell_start_.data (), n_cells_, dense_.data (), dense_.size ());
}

void
CudaGrid::build (const char* xyz, std::size_t n, std::size_t stride, GridParams& params, bool refine, double target, const BoundsRule* rule)
{
  timings = GridTimings{};
  // The device allocation counts in build_ms, the copy alone in upload_ms (the same split as a copy
  // into memory allocated before, as other libraries' benches time it).
  double t0 = nowMs ();
  DeviceBuffer<char> raw (device_, n * stride);
  const double t_alloc = nowMs () - t0;
  t0 = nowMs ();
  copyIn (raw.data (), xyz, n * stride);
  timings.upload_ms = nowMs () - t0;
  t0 = nowMs () - t_alloc;
  if (rule) {
    float bmin[3], bmax[3];
    std::size_t n_valid = 0;
    deviceBounds (raw.data (), n, stride, bmin, bmax, n_valid);
    params = rule->params (bmin, bmax, n_valid);
  }
  buildOnce (raw.data (), n, stride, params);
  for (int pass = 0; refine && pass < 2 && n_cells_ > 0; ++pass) {
    const double factor = refineFactor (params, n_cells_, target);
    if (factor == 1.0) break;
    params = rescaleGrid (params, factor);
    buildOnce (raw.data (), n, stride, params);
  }
  sync ();
  timings.build_ms = nowMs () - t0;
}

void
CudaGrid::sortedIndices (std::uint32_t* host)
{
  const std::size_t nv = params_.n_valid;
  if (!nv) return;
  DeviceBuffer<std::uint32_t> idx (device_, nv);
  indexKernel<<<blocksFor (nv), kBlock, 0, stream_>>> (points_.data (), nv, idx.data ());
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("indexKernel");
  copy (host, idx.data (), nv * sizeof (std::uint32_t));
}

/** \brief Keys of n raw points, sorted with their indices into keys_/values_ (first buffers). */
void
CudaGrid::sortKeys (const char* raw, std::size_t n, std::size_t stride, const GridParams& p)
{
  const int bits = mortonBitsPerAxis (p); // non-finite points get key 1 << 3 bits: sorted last
  const std::uint64_t invalid_key = std::uint64_t (1) << (3 * bits);
  const int end_bit = 3 * bits + 1;
  keys_[0].reserve (device_, n);
  keys_[1].reserve (device_, n);
  values_[0].reserve (device_, n);
  values_[1].reserve (device_, n);
  GridView g;
  g.p = p;
  g.inv_h = 1.f / p.h;
  keysKernel<<<blocksFor (n), kBlock, 0, stream_>>> (g, raw, stride, n, invalid_key, keys_[0].data (), values_[0].data ());
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("keysKernel");
  cub::DoubleBuffer<std::uint64_t> k (keys_[0].data (), keys_[1].data ());
  cub::DoubleBuffer<std::uint32_t> v (values_[0].data (), values_[1].data ());
  std::size_t temp = 0;
  PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRadixSort::SortPairs (nullptr, temp, k, v, static_cast<int> (n), 0, end_bit, stream_));
  temp_.reserve (device_, temp);
  PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRadixSort::SortPairs (temp_.data (), temp, k, v, static_cast<int> (n), 0, end_bit, stream_));
  if (k.Current () != keys_[0].data ()) std::swap (keys_[0], keys_[1]);
  if (v.Current () != values_[0].data ()) std::swap (values_[0], values_[1]);
}

/** \brief hostBoundingBox over the device's copy: the same box (minima and maxima do not depend on the
 *  order), zero bounds as +0. 56 bytes back. */
void
CudaGrid::deviceBounds (const char* raw, std::size_t n, std::size_t stride, float bmin[3], float bmax[3], std::size_t& n_valid)
{
  // Minima start above every ordered float, maxima below, the count at 0.
  unsigned long long h[7] = {~0ull, ~0ull, ~0ull, 0, 0, 0, 0};
  DeviceBuffer<unsigned long long> d (device_, 7);
  PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (d.data (), h, sizeof h, cudaMemcpyHostToDevice, stream_));
  if (n > 0) {
    boundsKernel<<<static_cast<unsigned> (std::min<std::size_t> (blocksFor (n), 4096)), kBlock, 0, stream_>>> (raw, stride, n, d.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("boundsKernel");
  }
  copy (h, d.data (), sizeof h);
  n_valid = static_cast<std::size_t> (h[6]);
  for (int a = 0; a < 3; ++a) {
    bmin[a] = n_valid ? orderedBitsFloat (static_cast<std::uint32_t> (h[a])) + 0.f : 0.f;
    bmax[a] = n_valid ? orderedBitsFloat (static_cast<std::uint32_t> (h[3 + a])) + 0.f : 0.f;
  }
}

void
CudaGrid::buildOnce (const char* raw, std::size_t n, std::size_t stride, const GridParams& params)
{
  params_ = params;
  const std::size_t nv = params.n_valid;
  n_cells_ = 0;
  points_.reserve (device_, nv);
  if (n == 0) return;
  sortKeys (raw, n, stride, params);
  where_.reserve (device_, n);
  // The invalid points' entries ~0, as on the host grid (TaubinSmoother::result reads them).
  PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (where_.data (), 0xff, n * sizeof (std::uint32_t), stream_));
  if (nv) {
    gatherKernel<<<blocksFor (nv), kBlock, 0, stream_>>> (raw, stride, values_[0].data (), nv, points_.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("gatherKernel");
    whereKernel<<<blocksFor (nv), kBlock, 0, stream_>>> (points_.data (), nv, where_.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("whereKernel");
  }
  // Invalid points: sorted last; their indices, ascending, for the self-query rows.
  n_invalid_ = n - nv;
  invalid_.reserve (device_, n_invalid_);
  if (n_invalid_) {
    std::vector<std::uint32_t> inv (n_invalid_);
    copy (inv.data (), values_[0].data () + nv, n_invalid_ * sizeof (std::uint32_t));
    std::sort (inv.begin (), inv.end ());
    copyIn (invalid_.data (), inv.data (), n_invalid_ * sizeof (std::uint32_t));
  }
  if (nv == 0) return;
  // Occupied cells: run-length encode the sorted keys, then an exclusive scan of the run lengths.
  cell_keys_.reserve (device_, nv);
  counts_.reserve (device_, nv + 1);
  cell_start_.reserve (device_, nv + 1);
  runs_.reserve (device_, 1);
  std::size_t temp = 0;
  PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRunLengthEncode::Encode (nullptr, temp, keys_[0].data (), cell_keys_.data (), counts_.data (),
                                                             runs_.data (), static_cast<int> (nv), stream_));
  temp_.reserve (device_, std::max (temp, temp_.size ()));
  PCL_MULTIGPU_CUDA_CHECK (cub::DeviceRunLengthEncode::Encode (temp_.data (), temp, keys_[0].data (), cell_keys_.data (),
                                                             counts_.data (), runs_.data (), static_cast<int> (nv), stream_));
  int runs = 0;
  copy (&runs, runs_.data (), sizeof (int));
  n_cells_ = static_cast<std::size_t> (runs);
  PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (counts_.data () + n_cells_, 0, sizeof (std::uint32_t), stream_));
  temp = 0;
  PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (nullptr, temp, counts_.data (), cell_start_.data (),
                                                        static_cast<int> (n_cells_ + 1), stream_));
  temp_.reserve (device_, std::max (temp, temp_.size ()));
  PCL_MULTIGPU_CUDA_CHECK (cub::DeviceScan::ExclusiveSum (temp_.data (), temp, counts_.data (), cell_start_.data (),
                                                        static_cast<int> (n_cells_ + 1), stream_));
  dense_.release ();
  if (useDenseTable (params)) {
    const std::uint64_t size = denseTableSize (params);
    dense_.reserve (device_, size + 1);
    denseKernel<<<blocksFor (size + 1), kBlock, 0, stream_>>> (keys_[0].data (), static_cast<std::uint32_t> (nv), size, dense_.data ());
    PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("denseKernel");
  }
  sync ();
  // The build's scratch is not needed by the queries: give it back.
  keys_[0].release ();
  keys_[1].release ();
  values_[0].release ();
  values_[1].release ();
  counts_.release ();
  temp_.release ();
}

void
CudaGrid::stage (const QueryBatch& b, StagedQueries& a)
{
  if (b.self) {
    prepareSelf (b, a);
    return;
  }
  qraw_.reserve (device_, b.size () * b.stride); // allocated outside the upload's time (as in build())
  const double t0 = nowMs ();
  upload (b, a);
  timings.upload_ms += nowMs () - t0;
  if (b.cell_order) { // else a.order stays null: the given order
    sortKeys (a.raw, a.n, a.stride, params_);
    a.order = values_[0].data ();
  }
}

void
CudaGrid::upload (const QueryBatch& b, StagedQueries& a)
{
  const std::size_t m = b.size ();
  qraw_.reserve (device_, m * b.stride);
  copyStaged (qraw_.data (), b.host + b.begin * b.stride, m * b.stride, stream_); // returns when done: timed apart from the search
  a.raw = qraw_.data ();
  a.stride = b.stride;
  a.n = m;
  a.self = false;
}

void
CudaGrid::prepareSelf (const QueryBatch& b, StagedQueries& a)
{
  const std::size_t nv = params_.n_valid;
  a.self = true;
  a.row_base = b.begin;
  a.order = nullptr;
  a.n = nv;
  if (nv == 0 || (b.begin == 0 && b.end >= n_invalid_ + nv)) return; // none, or every sorted point in order
  // A sub-range: select the sorted positions whose reference index falls in it.
  values_[0].reserve (device_, nv);
  values_[1].reserve (device_, nv);
  flags_.reserve (device_, nv);
  runs_.reserve (device_, 1);
  iotaKernel<<<blocksFor (nv), kBlock, 0, stream_>>> (values_[0].data (), nv);
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("iotaKernel");
  rangeFlagsKernel<<<blocksFor (nv), kBlock, 0, stream_>>> (points_.data (), nv, b.begin, b.end, flags_.data ());
  PCL_MULTIGPU_CUDA_CHECK_LAUNCH ("rangeFlagsKernel");
  std::size_t temp = 0;
  PCL_MULTIGPU_CUDA_CHECK (cub::DeviceSelect::Flagged (nullptr, temp, values_[0].data (), flags_.data (), values_[1].data (), runs_.data (),
                                                     static_cast<int> (nv), stream_));
  temp_.reserve (device_, temp);
  PCL_MULTIGPU_CUDA_CHECK (cub::DeviceSelect::Flagged (temp_.data (), temp, values_[0].data (), flags_.data (), values_[1].data (),
                                                     runs_.data (), static_cast<int> (nv), stream_));
  int selected = 0;
  copy (&selected, runs_.data (), sizeof (int));
  a.order = values_[1].data ();
  a.n = static_cast<std::size_t> (selected);
}

std::unique_ptr<DeviceGrid>
makeCudaGrid (const DevicePool& pool, std::size_t i)
{
  return std::make_unique<CudaGrid> (pool, i);
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
