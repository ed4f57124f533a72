#include "pcl_multigpu/normals/normal_estimation.h"

#include <cmath>
#include <cstring>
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

void
normalsImpl (const KnnIndex& index, const char* base, std::size_t nq, std::size_t stride, bool self, int k, float radius,
             const float viewpoint[3], std::vector<float>* out, DeviceNormals* dev)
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
    const std::size_t chunk = KnnIndexAccess::chunkSize (index, i, per_query, range.size ());
    DeviceBuffer<float> d_out;
    if (!direct && !dev) d_out.reserve (grid.device (), 4 * chunk);
    KnnTimings t;
    for (std::size_t b = range.begin; b < range.end; b += chunk) {
      const std::size_t e = std::min (range.end, b + chunk);
      float* dst = dev ? dev->parts[i].rows.data () + 4 * (b - range.begin) : (direct ? out->data () + 4 * b : d_out.data ());
      detail::normalRows (grid, QueryBatch{base, stride, b, e, self}, kk, cap, viewpoint, dst);
      t.upload_ms += grid.timings.upload_ms;
      t.search_ms += grid.timings.search_ms;
      const double t0 = detail::nowMs ();
      if (!direct && !dev) grid.copy (out->data () + 4 * b, dst, 4 * (e - b) * sizeof (float));
      t.download_ms += detail::nowMs () - t0;
      ++t.chunks;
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
         std::vector<float>& out)
{
  checkStride (stride);
  if (nq > 0 && !queries) throw InvalidArgument ("pcl_multigpu: normals() given a null query array");
  normalsImpl (index, reinterpret_cast<const char*> (queries), nq, stride, false, k, radius, viewpoint, &out, nullptr);
}

void
selfNormals (const KnnIndex& index, int k, float radius, const float viewpoint[3], std::vector<float>& out)
{
  normalsImpl (index, nullptr, index.size (), 0, true, k, radius, viewpoint, &out, nullptr);
}

void
selfNormalsOnDevices (const KnnIndex& index, int k, float radius, const float viewpoint[3], DeviceNormals& out)
{
  normalsImpl (index, nullptr, index.size (), 0, true, k, radius, viewpoint, nullptr, &out);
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
