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
#include "pcl_multigpu/runtime/staging.h"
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
  labels_.clear ();
  device_labels_.clear ();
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
KnnIndex::setRowLabels (const std::int32_t* labels)
{
  if (!labels) {
    labels_.clear ();
    device_labels_.clear ();
    return;
  }
  if (grids_.empty ()) throw InvalidArgument ("pcl_multigpu: setRowLabels() before build()");
  for (std::size_t i = 0; i < n_points_; ++i)
    if (labels[i] < 0) throw InvalidArgument ("pcl_multigpu: setRowLabels(): a label is negative"); // before any change
  labels_.assign (labels, labels + n_points_);
  device_labels_.clear ();
  device_labels_.resize (pool_->size ());
  pool_->run ([&] (std::size_t i) {
    if (!pool_->device (i).isCuda () || n_points_ == 0) return;
    device_labels_[i].reserve (pool_->device (i), n_points_);
    grids_[i]->copy (device_labels_[i].data (), labels_.data (), n_points_ * sizeof (std::int32_t));
  });
}

const std::int32_t*
KnnIndex::labelsOn (std::size_t i) const
{
  if (labels_.empty ()) return nullptr;
  return pool_->device (i).isCuda () ? device_labels_[i].data () : labels_.data ();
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

namespace {

/** \brief The host result sized for nq rows of k; its arrays as the output the search writes. */
KnnOutput
sizeHostResult (KnnResult& host, std::size_t nq, int k)
{
  const std::size_t kk = static_cast<std::size_t> (k);
  host.n_queries = nq;
  host.k = k;
  host.indices.resize (nq * kk);
  host.sqr_distances.resize (nq * kk);
  host.counts.resize (nq);
  return KnnOutput{host.indices.data (), host.sqr_distances.data (), host.counts.data ()};
}

/** \brief Caller-owned arrays, never touched: the counts zeroed (rows never searched, NaN self points,
 *  keep 0) and, when a GPU copies into them, the rows' pages first touched by all threads, so that the
 *  copies write into resident memory (the CPU backend's threads touch them as they write). */
void
clearCallerRows (const DevicePool& pool, const KnnOutput& raw, std::size_t nq, std::size_t kk)
{
  bool any_cuda = false;
  for (std::size_t i = 0; i < pool.size (); ++i) any_cuda = any_cuda || pool.device (i).isCuda ();
  const std::int64_t rows = static_cast<std::int64_t> (nq);
#pragma omp parallel for schedule(static)
  for (std::int64_t q = 0; q < rows; ++q) {
    raw.counts[q] = 0;
    if (any_cuda) {
      std::memset (raw.indices + static_cast<std::size_t> (q) * kk, 0, kk * sizeof (std::int32_t));
      if (raw.sqr_distances) std::memset (raw.sqr_distances + static_cast<std::size_t> (q) * kk, 0, kk * sizeof (float));
    }
  }
}

/** \brief A device result of nq rows of k, one (empty) part per device. */
void
sizeDeviceResult (DeviceKnnResult& dev, std::size_t nq, int k, std::size_t devices)
{
  dev.n_queries = nq;
  dev.k = k;
  dev.parts.clear ();
  dev.parts.resize (devices);
}

/** \brief Device i's part of a device result: its range's rows, allocated on the device. */
void
reserveDevicePart (DeviceKnnResult::Part& part, std::size_t i, const Range& range, std::size_t kk, const Device& device, void* stream)
{
  part.pool_index = i;
  part.stream = stream;
  part.queries = range;
  part.indices.reserve (device, range.size () * kk);
  part.sqr_distances.reserve (device, range.size () * kk);
  part.counts.reserve (device, range.size ());
}

/** \brief Queries per kNN chunk: `fit` (what the memory budget holds), at most 2^18 where a CPU writes
 *  indices only (the distances then stay in a chunk's scratch), and for host queries the chunk's copy of
 *  the queries and their sort within 8% of the results (KnnTimings::scratch_bytes): for the whole range
 *  they would be 11% of them at k = 40 and 43% at k = 10 (CUDA), so the search goes by chunks then. */
std::size_t
knnChunk (std::size_t fit, const DeviceGrid& rep, const Range& range, std::size_t stride, bool self, bool cell_order, bool direct_no_d2,
          std::size_t per_query_results)
{
  std::size_t chunk = std::min (fit, direct_no_d2 ? std::size_t (1) << 18 : range.size ());
  if (!self) {
    const double cap = 0.08 * static_cast<double> (range.size ()) * static_cast<double> (per_query_results) /
                       static_cast<double> (rep.queryBytesPerQuery (stride, cell_order));
    chunk = std::min (chunk, std::max (std::size_t (1) << 16, static_cast<std::size_t> (cap)));
  }
  return chunk;
}

/** \brief A device's buffers for one chunk's rows: a GPU's staging for the copy to caller arrays, or the
 *  distances that a CPU writing indices only leaves behind. */
struct ChunkBuffers
{
  DeviceBuffer<std::int32_t> idx, cnt;
  DeviceBuffer<float> d2, d2_scratch;
};

/** \brief ChunkBuffers for chunks of `chunk` queries: the scratch distances (direct, indices only), the
 *  staging (staged: neither device results nor direct). */
void
reserveChunkBuffers (ChunkBuffers& buf, const Device& device, std::size_t chunk, const Range& range, std::size_t kk, bool direct_no_d2,
                     bool staged)
{
  if (direct_no_d2) buf.d2_scratch.reserve (device, std::min (chunk, range.size ()) * kk);
  if (staged) {
    buf.idx.reserve (device, chunk * kk);
    buf.d2.reserve (device, chunk * kk);
    buf.cnt.reserve (device, chunk);
  }
}

/** \brief Where one chunk's rows are written. */
struct RowTargets
{
  std::int32_t* indices;
  float* sqr_distances;
  std::int32_t* counts;
};

/** \brief The rows of chunk [b, ...) of device i: its device part (row0: b's row in the part), the
 *  caller's arrays (direct, a CPU), else the staging buffers. */
RowTargets
chunkTargets (DeviceKnnResult* dev, std::size_t i, const KnnOutput* raw, bool direct, bool no_d2, ChunkBuffers& buf, std::size_t b,
              std::size_t row0, std::size_t kk)
{
  if (dev)
    return RowTargets{dev->parts[i].indices.data () + row0 * kk, dev->parts[i].sqr_distances.data () + row0 * kk,
                      dev->parts[i].counts.data () + row0};
  if (direct) return RowTargets{raw->indices + b * kk, no_d2 ? buf.d2_scratch.data () : raw->sqr_distances + b * kk, raw->counts + b};
  return RowTargets{buf.idx.data (), buf.d2.data (), buf.cnt.data ()};
}

/** \brief A staged chunk [b, e) copied into the caller's arrays (the distances unless no_d2). */
void
downloadChunk (DeviceGrid& rep, const KnnOutput& raw, const RowTargets& from, std::size_t b, std::size_t e, std::size_t kk, bool no_d2,
               KnnTimings& t)
{
  const double t0 = detail::nowMs ();
  rep.copy (raw.indices + b * kk, from.indices, (e - b) * kk * sizeof (std::int32_t));
  if (!no_d2) rep.copy (raw.sqr_distances + b * kk, from.sqr_distances, (e - b) * kk * sizeof (float));
  rep.copy (raw.counts + b, from.counts, (e - b) * sizeof (std::int32_t));
  t.download_ms += detail::nowMs () - t0;
}

/** \brief Self rows of invalid (NaN) points are never searched: written as "nothing found". */
void
markUnsearchedRows (const KnnOutput& raw, std::size_t nq, std::size_t kk)
{
  const std::int64_t rows = static_cast<std::int64_t> (nq);
#pragma omp parallel for schedule(static)
  for (std::int64_t q = 0; q < rows; ++q)
    if (raw.counts[q] == 0)
      for (std::size_t j = 0; j < kk; ++j) {
        raw.indices[static_cast<std::size_t> (q) * kk + j] = -1;
        if (raw.sqr_distances) raw.sqr_distances[static_cast<std::size_t> (q) * kk + j] = INFINITY;
      }
}

/** \brief The hybrid kNN's rows r compacted into out's CSR (out.offsets sized nq + 1, zeroed). */
void
compactKnnRows (const KnnResult& r, std::size_t nq, RadiusResult& out)
{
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
}

/** \brief Radius pass 1 on one device: the neighbour count of every query of its range, by chunks. */
void
countRadiusRange (DeviceGrid& rep, const Range& range, std::size_t chunk, const char* base, std::size_t stride, float radius,
                  std::uint32_t* counts)
{
  const bool direct = !rep.device ().isCuda ();
  DeviceBuffer<std::uint32_t> d_counts;
  if (!direct) d_counts.reserve (rep.device (), chunk);
  for (std::size_t b = range.begin; b < range.end; b += chunk) {
    const std::size_t e = std::min (range.end, b + chunk);
    std::uint32_t* dst = direct ? counts + b : d_counts.data ();
    detail::radiusCounts (rep, QueryBatch{base, stride, b, e, false}, radius, dst);
    if (!direct) rep.copy (counts + b, dst, (e - b) * sizeof (std::uint32_t));
  }
}

/** \brief out's offsets from the counts, and its rows sized for them. */
void
sizeRadiusRows (const std::vector<std::uint32_t>& counts, RadiusResult& out)
{
  const std::size_t nq = counts.size ();
  for (std::size_t q = 0; q < nq; ++q) out.offsets[q + 1] = out.offsets[q] + counts[q];
  const std::size_t total = static_cast<std::size_t> (out.offsets[nq]);
  out.indices.resize (total);
  out.sqr_distances.resize (total);
}

/** \brief The end of the radius chunk from query b: as many queries as fit entry_budget entries (and
 *  2^24 queries), at least one. */
std::size_t
radiusChunkEnd (const std::vector<std::int64_t>& offsets, std::size_t b, std::size_t end, std::size_t entry_budget)
{
  std::size_t e = b + 1;
  while (e < end && static_cast<std::size_t> (offsets[e + 1] - offsets[b]) <= entry_budget && e - b < (std::size_t (1) << 24)) ++e;
  return e;
}

/** \brief Radius pass 2 on one device: its range's rows written into out, by chunks of entry_budget
 *  entries (a GPU's through its own buffers), indices mapped through labels when not null. */
void
fillRadiusRange (DeviceGrid& rep, const Range& range, std::size_t entry_budget, const char* base, std::size_t stride, float radius,
                 RadiusResult& out, const std::int32_t* labels)
{
  const bool direct = !rep.device ().isCuda ();
  DeviceBuffer<std::int64_t> d_off;
  DeviceBuffer<std::int32_t> d_idx;
  DeviceBuffer<float> d_d2;
  std::vector<std::int64_t> rel;
  for (std::size_t b = range.begin; b < range.end;) {
    const std::size_t e = radiusChunkEnd (out.offsets, b, range.end, entry_budget);
    const std::int64_t o0 = out.offsets[b];
    const std::size_t entries = static_cast<std::size_t> (out.offsets[e] - o0);
    rel.resize (e - b);
    for (std::size_t q = b; q < e; ++q) rel[q - b] = out.offsets[q] - o0;
    const QueryBatch qb{base, stride, b, e, false};
    if (direct) {
      detail::radiusRows (rep, qb, radius, rel.data (), out.indices.data () + o0, out.sqr_distances.data () + o0);
      if (labels) detail::relabelRows (rep, out.indices.data () + o0, entries, labels);
    } else {
      d_off.reserve (rep.device (), e - b);
      d_idx.reserve (rep.device (), std::max<std::size_t> (1, entries));
      d_d2.reserve (rep.device (), std::max<std::size_t> (1, entries));
      rep.copy (d_off.data (), rel.data (), (e - b) * sizeof (std::int64_t));
      detail::radiusRows (rep, qb, radius, d_off.data (), d_idx.data (), d_d2.data ());
      if (labels) detail::relabelRows (rep, d_idx.data (), entries, labels);
      rep.copy (out.indices.data () + o0, d_idx.data (), entries * sizeof (std::int32_t));
      rep.copy (out.sqr_distances.data () + o0, d_d2.data (), entries * sizeof (float));
    }
    b = e;
  }
}

/** \brief Every row of out sorted by squared distance, ties by the smaller index. */
void
sortRadiusRows (RadiusResult& out)
{
  const std::size_t nq = out.n_queries;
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

} // namespace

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
    from_host = sizeHostResult (*host, nq, k);
    raw = &from_host;
  } else if (raw && nq > 0) {
    clearCallerRows (*pool_, *raw, nq, kk);
  }
  if (dev) sizeDeviceResult (*dev, nq, k, pool_->size ());
  timings_ = KnnTimings{};
  if (nq == 0) return;
  const std::vector<Range> ranges = pool_->split (nq);
  pool_->run ([&] (std::size_t i) {
    DeviceGrid& rep = *grids_[i];
    const Range range = ranges[i];
    KnnTimings t;
    const bool direct = raw && !rep.device ().isCuda (); // CPU writes straight into the host result
    const std::size_t per_query_results = kk * 8 + 4;
    if (dev) reserveDevicePart (dev->parts[i], i, range, kk, rep.device (), pool_->stream (i)); // results first: the chunks get what is left
    const std::size_t per_query = detail::knnBytesPerQuery (rep, batch.stride, k) + (direct || dev ? 0 : per_query_results);
    const bool no_d2 = raw && !raw->sqr_distances; // indices only: distances stay in a chunk's scratch
    const std::size_t chunk = knnChunk (chunkSize (i, per_query, range.size ()), rep, range, batch.stride, batch.self,
                                        options_.query_cell_order, direct && no_d2, per_query_results);
    ChunkBuffers buf;
    reserveChunkBuffers (buf, rep.device (), chunk, range, kk, direct && no_d2, !dev && !direct);
    for (std::size_t b = range.begin; b < range.end; b += chunk) {
      const std::size_t e = std::min (range.end, b + chunk);
      const QueryBatch qb{batch.host, batch.stride, b, e, batch.self, options_.query_cell_order};
      const RowTargets to = chunkTargets (dev, i, raw, direct, no_d2, buf, b, b - range.begin, kk);
      detail::knnRows (rep, qb, k, cap2, options_.kernel, to.indices, to.sqr_distances, to.counts);
      if (const std::int32_t* labels = labelsOn (i)) detail::relabelRows (rep, to.indices, (e - b) * kk, labels);
      t.upload_ms += rep.timings.upload_ms;
      t.search_ms += rep.timings.search_ms;
      t.scratch_bytes = std::max (t.scratch_bytes, rep.timings.scratch_bytes);
      if (raw && !direct) downloadChunk (rep, *raw, to, b, e, kk, no_d2, t);
      ++t.chunks;
    }
    detail::mergeTimings (timings_, t);
  });
  if (raw && batch.self) markUnsearchedRows (*raw, nq, kk);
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
    compactKnnRows (r, nq, out);
    return;
  }

  // Count, then fill: pass 1 counts every query, pass 2 fills chunks whose rows fit the budget.
  const char* base = reinterpret_cast<const char*> (queries);
  std::vector<std::uint32_t> counts (nq);
  const std::vector<Range> ranges = pool_->split (nq);
  timings_ = KnnTimings{};
  pool_->run ([&] (std::size_t i) {
    DeviceGrid& rep = *grids_[i];
    if (ranges[i].size () == 0) return;
    const std::size_t per_query = detail::knnBytesPerQuery (rep, stride, 0) + 4;
    countRadiusRange (rep, ranges[i], chunkSize (i, per_query, ranges[i].size ()), base, stride, radius, counts.data ());
  });
  sizeRadiusRows (counts, out);
  pool_->run ([&] (std::size_t i) {
    if (ranges[i].size () == 0) return;
    fillRadiusRange (*grids_[i], ranges[i], std::max<std::size_t> (1, budget (i) / 16), base, stride, radius, out, labelsOn (i));
  });
  if (sorted) sortRadiusRows (out);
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
        detail::copyStaged (dst, src, bytes, p.stream);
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
