#include "pcl_multigpu/knn/knn_index.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <mutex>
#include <numeric>
#include <string>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/knn/knn_backend.h"
#include "pcl_multigpu/knn/knn_index_access.h"
#include "pcl_multigpu/runtime/cuda_api.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/host_memory.h"
#include "pcl_multigpu/runtime/trace.h"

namespace pcl {
namespace multigpu {

using detail::DeviceGrid;
using detail::QueryBatch;

struct KnnIndex::Batch
{
  const char* host = nullptr;
  std::size_t stride = 0;
  std::size_t n = 0;
  bool self = false;
};

namespace {

void
checkStride (std::size_t stride)
{
  if (stride < 3 * sizeof (float) || stride % sizeof (float) != 0)
    throw InvalidArgument ("pcl_multigpu: point stride must be a multiple of 4 bytes and at least 12, got " + std::to_string (stride));
}

void
checkK (int k)
{
  if (k < 1) throw InvalidArgument ("pcl_multigpu: k must be >= 1, got " + std::to_string (k));
}

std::mutex g_timing_mutex;

/** \brief A grid's times as the index reports them. */
KnnTimings
fromGrid (const detail::GridTimings& t)
{
  KnnTimings k;
  k.build_ms = t.build_ms;
  k.upload_ms = t.upload_ms;
  k.search_ms = t.search_ms;
  k.scratch_bytes = t.scratch_bytes;
  return k;
}

} // namespace

void
detail::mergeTimings (KnnTimings& into, const KnnTimings& t)
{
  std::lock_guard<std::mutex> lock (g_timing_mutex);
  into.build_ms = std::max (into.build_ms, t.build_ms);
  into.upload_ms = std::max (into.upload_ms, t.upload_ms);
  into.search_ms = std::max (into.search_ms, t.search_ms);
  into.download_ms = std::max (into.download_ms, t.download_ms);
  into.chunks += t.chunks;
  into.scratch_bytes = std::max (into.scratch_bytes, t.scratch_bytes);
}

namespace {
KnnTimings fromGrid (const detail::GridTimings& t);
} // namespace

KnnIndex::KnnIndex (DevicePool::Ptr pool) : pool_ (pool ? std::move (pool) : defaultDevicePool ()) {}
KnnIndex::~KnnIndex () = default;
KnnIndex::KnnIndex (KnnIndex&&) noexcept = default;
KnnIndex& KnnIndex::operator= (KnnIndex&&) noexcept = default;

void
KnnIndex::setDevicePool (DevicePool::Ptr pool)
{
  pool_ = pool ? std::move (pool) : defaultDevicePool ();
  grids_.clear ();
  n_points_ = 0;
  params_ = GridParams{};
}

std::size_t
KnnIndex::budget (std::size_t i) const
{
  if (options_.memory_budget) return options_.memory_budget;
  return static_cast<std::size_t> (0.7 * static_cast<double> (pool_->freeMemory (i)));
}

DeviceGrid&
detail::KnnIndexAccess::grid (const KnnIndex& index, std::size_t i)
{
  if (i >= index.grids_.size ()) throw InvalidArgument ("pcl_multigpu: a KnnIndex's grid used before build() or out of range");
  return *index.grids_[i];
}

std::size_t
KnnIndex::chunkSize (std::size_t i, std::size_t per_query, std::size_t range) const
{
  const std::size_t fit = std::max<std::size_t> (1, budget (i) / std::max<std::size_t> (1, per_query));
  return std::min ({fit, std::max<std::size_t> (1, range), std::size_t (1) << 30});
}

void
KnnIndex::build (const float* xyz, std::size_t n, std::size_t stride, int k_hint)
{
  checkStride (stride);
  if (n > 0 && !xyz) throw InvalidArgument ("pcl_multigpu: build() given a null point array");
  if (n >= static_cast<std::size_t> (INT32_MAX))
    throw InvalidArgument ("pcl_multigpu: at most 2^31 - 1 reference points are supported, got " + std::to_string (n));
  const double t0 = detail::nowMs ();
  const char* base = reinterpret_cast<const char*> (xyz);
  const double m = options_.points_per_cell > 0.0 ? options_.points_per_cell : defaultPointsPerCell (std::max (1, k_hint), pool_->device (0).isCuda ());
  // The bounding box: each device's own over its copy, the host pass here skipped (where every device is a
  // GPU: on CUDA a reduction after the upload, which halved Query1's build, bench/RESULTS.md), or one host
  // pass here (on a pool with CPU devices, which would each run that pass again). The same box, so the
  // same grid (DeviceGrid::build); the tests check both ways on every backend.
  const bool device_bounds = options_.bounds == BoundsSource::Devices || (options_.bounds == BoundsSource::Automatic && pool_->allCuda ());
  const detail::BoundsRule rule{m, options_.cell_size};
  GridParams first;
  if (!device_bounds) {
    float bmin[3], bmax[3];
    std::size_t n_valid = 0;
    detail::hostBoundingBox (base, n, stride, bmin, bmax, n_valid);
    first = rule.params (bmin, bmax, n_valid);
  }
  const double t_box = detail::nowMs () - t0;

  std::vector<std::unique_ptr<DeviceGrid>> grids (pool_->size ());
  std::vector<GridParams> finals (pool_->size (), first);
  timings_ = KnnTimings{};
  pool_->run ([&] (std::size_t i) {
    grids[i] = pool_->device (i).isCuda () ? detail::makeCudaGrid (*pool_, i) : detail::makeCpuGrid (*pool_, i);
    grids[i]->build (base, n, stride, finals[i], options_.cell_size <= 0.0, m, device_bounds ? &rule : nullptr);
    detail::mergeTimings (timings_, fromGrid (grids[i]->timings));
  });
  for (std::size_t i = 1; i < finals.size (); ++i)
    if (finals[i].h != finals[0].h || finals[i].n_valid != finals[0].n_valid || grids[i]->cells () != grids[0]->cells ())
      throw DeviceError ("KnnIndex::build", __FILE__, __LINE__, "the devices' grids disagree (internal error)");
  grids_ = std::move (grids);
  params_ = finals[0];
  n_points_ = n;
  n_cells_ = grids_[0]->cells ();
  timings_.build_ms += t_box;
  detail::trace ("KnnIndex::build: %zu points, bounding box %s %.1f ms, grids %.1f ms (upload %.1f, grid %.1f)", n,
                 device_bounds ? "on the devices (in the grid's time), host" : "on the host", t_box, detail::nowMs () - t0 - t_box,
                 timings_.upload_ms, timings_.build_ms - t_box);
}

void
KnnIndex::knn (const float* queries, std::size_t nq, std::size_t stride, int k, KnnResult& out, float radius) const
{
  checkStride (stride);
  checkK (k);
  if (nq > 0 && !queries) throw InvalidArgument ("pcl_multigpu: knn() given a null query array");
  knnImpl (Batch{reinterpret_cast<const char*> (queries), stride, nq, false}, k, radius, &out, nullptr);
}

void
KnnIndex::knnInto (const float* queries, std::size_t nq, std::size_t stride, int k, const KnnOutput& out, float radius) const
{
  checkStride (stride);
  checkK (k);
  if (nq > 0 && !queries) throw InvalidArgument ("pcl_multigpu: knnInto() given a null query array");
  if (nq > 0 && (!out.indices || !out.counts)) throw InvalidArgument ("pcl_multigpu: knnInto() given a null output array");
  knnImpl (Batch{reinterpret_cast<const char*> (queries), stride, nq, false}, k, radius, nullptr, nullptr, &out);
}

void
KnnIndex::selfKnnInto (int k, const KnnOutput& out, float radius) const
{
  checkK (k);
  if (n_points_ > 0 && (!out.indices || !out.counts)) throw InvalidArgument ("pcl_multigpu: selfKnnInto() given a null output array");
  knnImpl (Batch{nullptr, 0, n_points_, true}, k, radius, nullptr, nullptr, &out);
}

void
KnnIndex::knnOnDevices (const float* queries, std::size_t nq, std::size_t stride, int k, DeviceKnnResult& out, float radius) const
{
  checkStride (stride);
  checkK (k);
  if (nq > 0 && !queries) throw InvalidArgument ("pcl_multigpu: knnOnDevices() given a null query array");
  knnImpl (Batch{reinterpret_cast<const char*> (queries), stride, nq, false}, k, radius, nullptr, &out);
}

void
KnnIndex::selfKnn (int k, KnnResult& out, float radius) const
{
  checkK (k);
  knnImpl (Batch{nullptr, 0, n_points_, true}, k, radius, &out, nullptr);
}

void
KnnIndex::selfKnnOnDevices (int k, DeviceKnnResult& out, float radius) const
{
  checkK (k);
  knnImpl (Batch{nullptr, 0, n_points_, true}, k, radius, nullptr, &out);
}

void
KnnIndex::knnImpl (const Batch& batch, int k_asked, float radius, KnnResult* host, DeviceKnnResult* dev, const KnnOutput* raw) const
{
  if (grids_.empty () && batch.n > 0) throw InvalidArgument ("pcl_multigpu: KnnIndex queried before build()");
  const int k = static_cast<int> (std::min<std::size_t> (static_cast<std::size_t> (k_asked), params_.n_valid));
  const std::size_t kk = static_cast<std::size_t> (k);
  const float cap2 = std::isinf (radius) ? INFINITY : radius * radius;
  if (std::isnan (radius) || radius < 0.f) throw InvalidArgument ("pcl_multigpu: the radius must be >= 0");
  const std::size_t nq = batch.n;
  KnnOutput from_host;
  if (host) {
    host->n_queries = nq;
    host->k = k;
    host->indices.resize (nq * kk);
    host->sqr_distances.resize (nq * kk);
    host->counts.resize (nq);
    from_host = KnnOutput{host->indices.data (), host->sqr_distances.data (), host->counts.data ()};
    raw = &from_host;
  } else if (raw && nq > 0) {
    // Caller-owned arrays, never touched: the counts zeroed (rows never searched, NaN self points, keep
    // 0) and, when a GPU copies into them, the rows' pages first touched by all threads, so that the
    // copies write into resident memory (the CPU backend's threads touch them as they write).
    bool any_cuda = false;
    for (std::size_t i = 0; i < pool_->size (); ++i) any_cuda = any_cuda || pool_->device (i).isCuda ();
    const std::int64_t rows = static_cast<std::int64_t> (nq);
#pragma omp parallel for schedule(static)
    for (std::int64_t q = 0; q < rows; ++q) {
      raw->counts[q] = 0;
      if (any_cuda) {
        std::memset (raw->indices + static_cast<std::size_t> (q) * kk, 0, kk * sizeof (std::int32_t));
        if (raw->sqr_distances) std::memset (raw->sqr_distances + static_cast<std::size_t> (q) * kk, 0, kk * sizeof (float));
      }
    }
  }
  if (dev) {
    dev->n_queries = nq;
    dev->k = k;
    dev->parts.clear ();
    dev->parts.resize (pool_->size ());
  }
  timings_ = KnnTimings{};
  if (nq == 0) return;
  const std::vector<Range> ranges = pool_->split (nq);
  pool_->run ([&] (std::size_t i) {
    DeviceGrid& rep = *grids_[i];
    const Range range = ranges[i];
    KnnTimings t;
    const bool direct = raw && !rep.device ().isCuda (); // CPU writes straight into the host result
    DeviceBuffer<std::int32_t> d_idx, d_cnt;
    DeviceBuffer<float> d_d2;
    const std::size_t per_query_results = kk * 8 + 4;
    if (dev) { // results first: the query chunks get what memory is left
      auto& part = dev->parts[i];
      part.pool_index = i;
      part.queries = range;
      part.indices.reserve (rep.device (), range.size () * kk);
      part.sqr_distances.reserve (rep.device (), range.size () * kk);
      part.counts.reserve (rep.device (), range.size ());
    }
    const std::size_t per_query = detail::knnBytesPerQuery (rep, batch.stride, k) + (direct || dev ? 0 : per_query_results);
    const bool no_d2 = raw && !raw->sqr_distances; // indices only: distances stay in a chunk's scratch
    std::size_t chunk = std::min (chunkSize (i, per_query, range.size ()), direct && no_d2 ? std::size_t (1) << 18 : range.size ());
    if (!batch.self) {
      // The chunk's copy of the queries and their sort within 8% of the results (KnnTimings::scratch_bytes):
      // for the whole range they would be 11% of them at k = 40 and 43% at k = 10 (CUDA), so the
      // search goes by chunks then.
      const double cap = 0.08 * static_cast<double> (range.size ()) * static_cast<double> (per_query_results) /
                         static_cast<double> (rep.queryBytesPerQuery (batch.stride, options_.query_cell_order));
      chunk = std::min (chunk, std::max (std::size_t (1) << 16, static_cast<std::size_t> (cap)));
    }
    DeviceBuffer<float> d2_scratch;
    if (direct && no_d2) d2_scratch.reserve (rep.device (), std::min (chunk, range.size ()) * kk);
    if (!dev && !direct) {
      d_idx.reserve (rep.device (), chunk * kk);
      d_d2.reserve (rep.device (), chunk * kk);
      d_cnt.reserve (rep.device (), chunk);
    }
    for (std::size_t b = range.begin; b < range.end; b += chunk) {
      const std::size_t e = std::min (range.end, b + chunk);
      const QueryBatch qb{batch.host, batch.stride, b, e, batch.self, options_.query_cell_order};
      std::int32_t *oi, *oc;
      float* od;
      const std::size_t row0 = b - range.begin;
      if (dev) {
        oi = dev->parts[i].indices.data () + row0 * kk;
        od = dev->parts[i].sqr_distances.data () + row0 * kk;
        oc = dev->parts[i].counts.data () + row0;
      } else if (direct) {
        oi = raw->indices + b * kk;
        od = no_d2 ? d2_scratch.data () : raw->sqr_distances + b * kk;
        oc = raw->counts + b;
      } else {
        oi = d_idx.data ();
        od = d_d2.data ();
        oc = d_cnt.data ();
      }
      detail::knnRows (rep, qb, k, cap2, options_.kernel, oi, od, oc);
      t.upload_ms += rep.timings.upload_ms;
      t.search_ms += rep.timings.search_ms;
      t.scratch_bytes = std::max (t.scratch_bytes, rep.timings.scratch_bytes);
      if (raw && !direct) {
        const double t0 = detail::nowMs ();
        rep.copy (raw->indices + b * kk, oi, (e - b) * kk * sizeof (std::int32_t));
        if (!no_d2) rep.copy (raw->sqr_distances + b * kk, od, (e - b) * kk * sizeof (float));
        rep.copy (raw->counts + b, oc, (e - b) * sizeof (std::int32_t));
        t.download_ms += detail::nowMs () - t0;
      }
      ++t.chunks;
    }
    detail::mergeTimings (timings_, t);
  });
  if (raw && batch.self) {
    // Self rows of invalid (NaN) points are never searched: write them as "nothing found".
    const std::int64_t rows = static_cast<std::int64_t> (nq);
#pragma omp parallel for schedule(static)
    for (std::int64_t q = 0; q < rows; ++q)
      if (raw->counts[q] == 0)
        for (std::size_t j = 0; j < kk; ++j) {
          raw->indices[static_cast<std::size_t> (q) * kk + j] = -1;
          if (raw->sqr_distances) raw->sqr_distances[static_cast<std::size_t> (q) * kk + j] = INFINITY;
        }
  }
}

void
KnnIndex::radiusSearch (const float* queries, std::size_t nq, std::size_t stride, float radius, RadiusResult& out, int max_nn,
                        bool sorted) const
{
  checkStride (stride);
  if (std::isnan (radius) || radius < 0.f) throw InvalidArgument ("pcl_multigpu: the radius must be >= 0");
  if (nq > 0 && !queries) throw InvalidArgument ("pcl_multigpu: radiusSearch() given a null query array");
  if (grids_.empty () && nq > 0) throw InvalidArgument ("pcl_multigpu: KnnIndex queried before build()");
  out.n_queries = nq;
  out.offsets.assign (nq + 1, 0);
  out.indices.clear ();
  out.sqr_distances.clear ();
  if (nq == 0) return;

  if (max_nn > 0) {
    // At most max_nn: the hybrid kNN (the closest max_nn within the radius), compacted.
    KnnResult r;
    knn (queries, nq, stride, max_nn, r, radius);
    for (std::size_t q = 0; q < nq; ++q) out.offsets[q + 1] = out.offsets[q] + r.counts[q];
    out.indices.resize (static_cast<std::size_t> (out.offsets[nq]));
    out.sqr_distances.resize (out.indices.size ());
    const std::size_t kk = static_cast<std::size_t> (r.k);
#pragma omp parallel for schedule(static)
    for (std::int64_t q = 0; q < static_cast<std::int64_t> (nq); ++q) {
      const std::size_t o = static_cast<std::size_t> (out.offsets[q]), c = static_cast<std::size_t> (r.counts[q]);
      std::copy_n (r.indices.data () + q * kk, c, out.indices.data () + o);
      std::copy_n (r.sqr_distances.data () + q * kk, c, out.sqr_distances.data () + o);
    }
    return;
  }

  // Count, then fill: pass 1 counts every query, pass 2 fills chunks whose rows fit the budget.
  const char* base = reinterpret_cast<const char*> (queries);
  std::vector<std::uint32_t> counts (nq);
  const std::vector<Range> ranges = pool_->split (nq);
  timings_ = KnnTimings{};
  pool_->run ([&] (std::size_t i) {
    DeviceGrid& rep = *grids_[i];
    const Range range = ranges[i];
    if (range.size () == 0) return;
    const std::size_t per_query = detail::knnBytesPerQuery (rep, stride, 0) + 4;
    const std::size_t chunk = chunkSize (i, per_query, range.size ());
    const bool direct = !rep.device ().isCuda ();
    DeviceBuffer<std::uint32_t> d_counts;
    if (!direct) d_counts.reserve (rep.device (), chunk);
    for (std::size_t b = range.begin; b < range.end; b += chunk) {
      const std::size_t e = std::min (range.end, b + chunk);
      std::uint32_t* dst = direct ? counts.data () + b : d_counts.data ();
      detail::radiusCounts (rep, QueryBatch{base, stride, b, e, false}, radius, dst);
      if (!direct) rep.copy (counts.data () + b, dst, (e - b) * sizeof (std::uint32_t));
    }
  });
  for (std::size_t q = 0; q < nq; ++q) out.offsets[q + 1] = out.offsets[q] + counts[q];
  const std::size_t total = static_cast<std::size_t> (out.offsets[nq]);
  out.indices.resize (total);
  out.sqr_distances.resize (total);

  pool_->run ([&] (std::size_t i) {
    DeviceGrid& rep = *grids_[i];
    const Range range = ranges[i];
    if (range.size () == 0) return;
    const bool direct = !rep.device ().isCuda ();
    const std::size_t entry_budget = std::max<std::size_t> (1, budget (i) / 16);
    DeviceBuffer<std::int64_t> d_off;
    DeviceBuffer<std::int32_t> d_idx;
    DeviceBuffer<float> d_d2;
    std::vector<std::int64_t> rel;
    for (std::size_t b = range.begin; b < range.end;) {
      // As many queries as fit the budget, at least one.
      std::size_t e = b + 1;
      while (e < range.end && static_cast<std::size_t> (out.offsets[e + 1] - out.offsets[b]) <= entry_budget &&
             e - b < (std::size_t (1) << 24))
        ++e;
      const std::int64_t o0 = out.offsets[b];
      const std::size_t entries = static_cast<std::size_t> (out.offsets[e] - o0);
      rel.resize (e - b);
      for (std::size_t q = b; q < e; ++q) rel[q - b] = out.offsets[q] - o0;
      const QueryBatch qb{base, stride, b, e, false};
      if (direct) {
        detail::radiusRows (rep, qb, radius, rel.data (), out.indices.data () + o0, out.sqr_distances.data () + o0);
      } else {
        d_off.reserve (rep.device (), e - b);
        d_idx.reserve (rep.device (), std::max<std::size_t> (1, entries));
        d_d2.reserve (rep.device (), std::max<std::size_t> (1, entries));
        rep.copy (d_off.data (), rel.data (), (e - b) * sizeof (std::int64_t));
        detail::radiusRows (rep, qb, radius, d_off.data (), d_idx.data (), d_d2.data ());
        rep.copy (out.indices.data () + o0, d_idx.data (), entries * sizeof (std::int32_t));
        rep.copy (out.sqr_distances.data () + o0, d_d2.data (), entries * sizeof (float));
      }
      b = e;
    }
  });

  if (sorted) {
#pragma omp parallel
    {
      std::vector<std::pair<float, std::int32_t>> row;
#pragma omp for schedule(dynamic, 64)
      for (std::int64_t q = 0; q < static_cast<std::int64_t> (nq); ++q) {
        const std::size_t o = static_cast<std::size_t> (out.offsets[q]), c = static_cast<std::size_t> (out.offsets[q + 1]) - o;
        row.resize (c);
        for (std::size_t j = 0; j < c; ++j) row[j] = {out.sqr_distances[o + j], out.indices[o + j]};
        std::sort (row.begin (), row.end ());
        for (std::size_t j = 0; j < c; ++j) {
          out.sqr_distances[o + j] = row[j].first;
          out.indices[o + j] = row[j].second;
        }
      }
    }
  }
}

KnnResult
DeviceKnnResult::toHost () const
{
  KnnResult r;
  r.n_queries = n_queries;
  r.k = k;
  const std::size_t kk = static_cast<std::size_t> (k);
  r.indices.resize (n_queries * kk);
  r.sqr_distances.resize (n_queries * kk);
  r.counts.resize (n_queries);
  for (const Part& p : parts) {
    const Device& d = p.indices.device ();
    auto copy = [&] (void* dst, const void* src, std::size_t bytes) {
      if (!bytes) return;
      if (d.isCuda ()) {
        cuda::setDevice (d.ordinal);
        cuda::memcpyAsync (dst, src, bytes, nullptr);
        cuda::streamSynchronize (nullptr);
      } else {
        std::memcpy (dst, src, bytes);
      }
    };
    copy (r.indices.data () + p.queries.begin * kk, p.indices.data (), p.queries.size () * kk * sizeof (std::int32_t));
    copy (r.sqr_distances.data () + p.queries.begin * kk, p.sqr_distances.data (), p.queries.size () * kk * sizeof (float));
    copy (r.counts.data () + p.queries.begin, p.counts.data (), p.queries.size () * sizeof (std::int32_t));
  }
  return r;
}

} // namespace multigpu
} // namespace pcl
