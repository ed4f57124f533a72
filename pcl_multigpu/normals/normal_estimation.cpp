#include "pcl_multigpu/normals/normal_estimation.h"

#include <atomic>
#include <cmath>
#include <cstring>
#include <mutex>
#include <string>

#include "pcl_multigpu/knn/knn_backend.h"
#include "pcl_multigpu/knn/knn_index_access.h"
#include "pcl_multigpu/normals/normals_backend.h"
#include "pcl_multigpu/runtime/cuda_api.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/host_memory.h"
#include "pcl_multigpu/runtime/staging.h"
#include "pcl_multigpu/runtime/trace.h"

namespace pcl {
namespace multigpu {

using detail::DeviceGrid;
using detail::KnnIndexAccess;
using detail::QueryBatch;

namespace {

/** \brief With a progress callback, the queries of a CUDA device's range in chunks of at most this many
 *  (see NormalsProgress): about 32 updates a device, none of fewer than 65536 queries. (The CPU backend
 *  counts its rows as they are done instead: chunks of the grid's own points by input index would visit
 *  the grid 32 times over, 27% slower at 1M points on 2 cores.) */
std::size_t
progressChunk (std::size_t range)
{
  return std::max<std::size_t> (65536, (range + 31) / 32);
}

void
normalsImpl (const KnnIndex& index, const char* base, std::size_t nq, std::size_t stride, bool self, int k, float radius,
             const float viewpoint[3], std::vector<float>* out, DeviceNormals* dev, const NormalsProgress& progress)
{
  if (k < 0 || (k == 0 && !(radius > 0.f))) throw InvalidArgument ("pcl_multigpu: normals need k > 0 or a radius > 0");
  if (std::isnan (radius) || radius < 0.f) throw InvalidArgument ("pcl_multigpu: the radius must be >= 0");
  if (!KnnIndexAccess::built (index) && nq > 0) throw InvalidArgument ("pcl_multigpu: KnnIndex queried before build()");
  const DevicePool::Ptr& pool = index.getDevicePool ();
  if (out) {
    const double t_resize = detail::nowMs ();
    detail::growForWrite (*out, 4 * nq);
    detail::trace ("normals: output vector of %zu floats in %.1f ms", 4 * nq, detail::nowMs () - t_resize);
  }
  if (dev) {
    dev->n_queries = nq;
    dev->parts.clear ();
    dev->parts.resize (pool->size ());
  }
  KnnTimings& timings = KnnIndexAccess::timings (index);
  if (nq == 0) return;
  const int kk = static_cast<int> (std::min<std::size_t> (static_cast<std::size_t> (k), index.validSize ()));
  const float cap = k > 0 && radius > 0.f ? radius : (k > 0 ? INFINITY : radius);
  const std::vector<Range> ranges = pool->split (nq);
  timings = KnnTimings{};
  std::atomic<std::size_t> done (0); // with a progress callback: the queries done on every device
  std::mutex progress_mutex;         // ... and its calls, one at a time
  pool->run ([&] (std::size_t i) {
    DeviceGrid& grid = KnnIndexAccess::grid (index, i);
    const Range range = ranges[i];
    if (dev) { // the rows first: the query chunks get what memory is left
      DeviceNormals::Part& part = dev->parts[i];
      part.pool_index = i;
      part.stream = pool->stream (i);
      part.queries = range;
      part.rows.reserve (grid.device (), 4 * range.size ());
    }
    if (range.size () == 0) return;
    const bool direct = !dev && !grid.device ().isCuda (); // CPU writes straight into the host result
    const std::size_t per_query = detail::knnBytesPerQuery (grid, self ? 0 : stride, kk) + (direct || dev ? 0 : 16);
    std::size_t chunk = KnnIndexAccess::chunkSize (index, i, per_query, range.size ());
    const bool on_cuda = grid.device ().isCuda ();
    if (progress && on_cuda) chunk = std::min (chunk, progressChunk (range.size ()));
    auto tell = [&] (std::size_t rows) { // rows more done on this device
      done += rows;
      std::lock_guard<std::mutex> lock (progress_mutex);
      progress (done.load (), nq);
    };
    detail::RowsDone rows_done; // the CPU backend's count
    if (progress && !on_cuda) rows_done = tell;
    DeviceBuffer<float> d_out;
    if (!direct && !dev) d_out.reserve (grid.device (), 4 * chunk);
    KnnTimings t;
    for (std::size_t b = range.begin; b < range.end; b += chunk) {
      const std::size_t e = std::min (range.end, b + chunk);
      float* dst = dev ? dev->parts[i].rows.data () + 4 * (b - range.begin) : (direct ? out->data () + 4 * b : d_out.data ());
      detail::normalRows (grid, QueryBatch{base, stride, b, e, self}, kk, cap, viewpoint, dst, rows_done);
      t.upload_ms += grid.timings.upload_ms;
      t.search_ms += grid.timings.search_ms;
      const double t0 = detail::nowMs ();
      if (!direct && !dev) grid.copy (out->data () + 4 * b, dst, 4 * (e - b) * sizeof (float));
      t.download_ms += detail::nowMs () - t0;
      ++t.chunks;
      if (progress && on_cuda) {
        if (dev) cuda::streamSynchronize (pool->stream (i)); // done, not only launched
        tell (e - b);
      }
    }
    detail::mergeTimings (timings, t);
  });
}

void
checkStride (std::size_t stride)
{
  if (stride < 3 * sizeof (float) || stride % sizeof (float) != 0)
    throw InvalidArgument ("pcl_multigpu: point stride must be a multiple of 4 bytes and at least 12, got " + std::to_string (stride));
}

} // namespace

void
normals (const KnnIndex& index, const float* queries, std::size_t nq, std::size_t stride, int k, float radius, const float viewpoint[3],
         std::vector<float>& out, const NormalsProgress& progress)
{
  checkStride (stride);
  if (nq > 0 && !queries) throw InvalidArgument ("pcl_multigpu: normals() given a null query array");
  normalsImpl (index, reinterpret_cast<const char*> (queries), nq, stride, false, k, radius, viewpoint, &out, nullptr, progress);
}

void
selfNormals (const KnnIndex& index, int k, float radius, const float viewpoint[3], std::vector<float>& out, const NormalsProgress& progress)
{
  normalsImpl (index, nullptr, index.size (), 0, true, k, radius, viewpoint, &out, nullptr, progress);
}

void
selfNormalsOnDevices (const KnnIndex& index, int k, float radius, const float viewpoint[3], DeviceNormals& out,
                      const NormalsProgress& progress)
{
  normalsImpl (index, nullptr, index.size (), 0, true, k, radius, viewpoint, nullptr, &out, progress);
}

void
DeviceNormals::toHost (std::vector<float>& out) const
{
  detail::growForWrite (out, 4 * n_queries);
  for (const Part& p : parts) {
    if (p.queries.size () == 0) continue;
    const Device& d = p.rows.device ();
    const std::size_t bytes = 4 * p.queries.size () * sizeof (float);
    if (d.isCuda ()) {
      cuda::setDevice (d.ordinal);
      detail::copyStaged (out.data () + 4 * p.queries.begin, p.rows.data (), bytes, p.stream);
    } else {
      std::memcpy (out.data () + 4 * p.queries.begin, p.rows.data (), bytes);
    }
  }
}

} // namespace multigpu
} // namespace pcl
