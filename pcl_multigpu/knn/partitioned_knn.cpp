#include "pcl_multigpu/knn/partitioned_knn.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <mutex>
#include <numeric>
#include <string>
#include <thread>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/grid/grid_cpu.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/host_memory.h"
#include "pcl_multigpu/runtime/trace.h"

namespace pcl {
namespace multigpu {

namespace {

/// Device bytes a reference point costs while a partition's index is built and held (CUDA's peak: the
/// upload, the sorted GridPoint copy, the keys and the sort's double buffers; the CPU backend needs less).
constexpr double kIndexBytesPerPoint = 64.0;
/// A halo copy's flag in PointRecord::part.
constexpr std::int32_t kHaloFlag = 1 << 30;

/** \brief A point on its way to a partition: build()'s all-to-all record (24 bytes). */
struct PointRecord
{
  float x, y, z;
  std::int32_t part; ///< global partition id, | kHaloFlag for a halo copy
  std::int64_t gidx;
};
static_assert (sizeof (PointRecord) == 24, "PointRecord is sent as bytes");

/** \brief A query on its way to a partition (32 bytes). */
struct QueryRecord
{
  float x, y, z;
  std::int32_t part;   ///< global partition id
  std::uint64_t pos;   ///< its row at the origin
  std::int32_t origin; ///< the rank that asked
  float bound2;        ///< a row sent on: the squared k-th distance (or cap) found so far; else +inf
};
static_assert (sizeof (QueryRecord) == 32, "QueryRecord is sent as bytes");

/** \brief The head of a row on its way back to the rank that asked; a reply is this head, then `width`
 *  global indices and `width` squared distances (float, the pair padded to 8 bytes): fixed-size records,
 *  packed and read in parallel. The indices travel in 32 bits while build() holds the points over all
 *  ranks under 2^31 (it refuses more): the rows are most of the bytes between ranks, and this is a third
 *  fewer of them than int64 would send. */
struct RowRecord
{
  std::uint64_t pos;
  std::int32_t count;
  std::int32_t pad;
};

/** \brief Bytes of a reply of rows of `width` entries. */
std::size_t
replyBytes (int width)
{
  return sizeof (RowRecord) + static_cast<std::size_t> ((width + 1) / 2 * 2) * (sizeof (std::int32_t) + sizeof (float));
}

/** \brief Where a reply's distances start, after its head and its indices. */
std::size_t
replyDistances (int width)
{
  return sizeof (RowRecord) + static_cast<std::size_t> ((width + 1) / 2 * 2) * sizeof (std::int32_t);
}

/** \brief Write one reply at p: the head, the first c entries, the rest padding. */
void
writeReply (char* p, int width, std::uint64_t pos, int c, const std::int32_t* g, const float* d)
{
  const RowRecord h{pos, c, 0};
  std::memcpy (p, &h, sizeof h);
  std::int32_t* rg = reinterpret_cast<std::int32_t*> (p + sizeof h);
  float* rd = reinterpret_cast<float*> (p + replyDistances (width));
  for (int e = 0; e < width; ++e) {
    rg[e] = e < c ? g[e] : -1;
    rd[e] = e < c ? d[e] : INFINITY;
  }
}

template <typename T>
void
append (std::vector<char>& buf, const T& v)
{
  const std::size_t at = buf.size ();
  buf.resize (at + sizeof (T));
  std::memcpy (buf.data () + at, &v, sizeof (T));
}

template <typename T>
T
readAt (const std::vector<char>& buf, std::size_t& at)
{
  T v;
  std::memcpy (&v, buf.data () + at, sizeof (T));
  at += sizeof (T);
  return v;
}

/** \brief A row entry in the merge order: (squared distance, global index). */
bool
entryLess (float da, std::int64_t ga, float db, std::int64_t gb)
{
  const std::uint32_t a = floatBits (da), b = floatBits (db);
  return a != b ? a < b : ga < gb;
}

/** \brief Merge n sorted entries (g, d) into a row of width w holding count sorted entries, keeping the w
 *  smallest, each global index once. */
void
mergeRow (std::int64_t* row_g, float* row_d, std::int32_t& count, int w, const std::int32_t* g, const float* d, int n)
{
  if (count < 0) count = 0; // a row not written yet
  thread_local std::vector<std::int64_t> mg;
  thread_local std::vector<float> md;
  mg.clear ();
  md.clear ();
  int a = 0, b = 0;
  while ((a < count || b < n) && static_cast<int> (mg.size ()) < w) {
    bool take_a;
    if (a == count) take_a = false;
    else if (b == n) take_a = true;
    else take_a = !entryLess (d[b], g[b], row_d[a], row_g[a]);
    const std::int64_t gi = take_a ? row_g[a] : g[b];
    const float di = take_a ? row_d[a] : d[b];
    if (take_a) ++a;
    else ++b;
    if (!mg.empty () && mg.back () == gi && floatBits (md.back ()) == floatBits (di)) continue; // a halo copy seen twice
    mg.push_back (gi);
    md.push_back (di);
  }
  count = static_cast<std::int32_t> (mg.size ());
  for (int j = 0; j < w; ++j) {
    row_g[j] = j < count ? mg[static_cast<std::size_t> (j)] : -1;
    row_d[j] = j < count ? md[static_cast<std::size_t> (j)] : INFINITY;
  }
}

/** \brief A piece of a radius row (some of its neighbours, sorted, from one partition): this head, then
 *  `count` global indices (int64) and `count` squared distances (float, padded to 8 bytes). */
struct PieceHead
{
  std::uint64_t pos;
  std::int32_t count;
  std::int32_t pad;
};

std::size_t
pieceBytes (std::size_t count)
{
  return sizeof (PieceHead) + count * sizeof (std::int64_t) + (count + 1) / 2 * 2 * sizeof (float);
}

/** \brief Append a piece of the c entries (global indices g, distances d) that keep(g) accepts. */
template <typename Keep>
void
appendPiece (std::vector<char>& buf, std::uint64_t pos, const std::int32_t* g, const float* d, std::size_t c, const Keep& keep)
{
  std::size_t kept = 0;
  for (std::size_t e = 0; e < c; ++e) kept += keep (g[e]) ? 1 : 0;
  if (kept == 0) return;
  const std::size_t at = buf.size ();
  buf.resize (at + pieceBytes (kept));
  char* p = buf.data () + at;
  const PieceHead h{pos, static_cast<std::int32_t> (kept), 0};
  std::memcpy (p, &h, sizeof h);
  std::int64_t* pg = reinterpret_cast<std::int64_t*> (p + sizeof h);
  float* pd = reinterpret_cast<float*> (p + sizeof h + kept * sizeof (std::int64_t));
  for (std::size_t e = 0, t = 0; e < c; ++e)
    if (keep (g[e])) {
      pg[t] = g[e];
      pd[t++] = d[e];
    }
}

} // namespace

/** \brief One of this rank's partitions: its own points and its halo, in ascending global index (so that
 *  its index's ties, by local index, fall as the global ones), and its index when built. */
struct PartitionedKnnIndex::Part
{
  int id = 0;
  HostVector<float> xyz;
  HostVector<std::int64_t> gidx;
  HostVector<std::uint8_t> owned;
  std::uint64_t n_owned = 0;
  /// gidx[t] == gidx[0] + t for every t (one partition of one rank without NaN points): when gidx[0] is 0
  /// too, its index needs no row labels.
  bool contiguous = false;
  std::unique_ptr<KnnIndex> index;

  /** \brief Whether global index g is one of this partition's own points (not a halo copy). */
  bool
  owns (std::int64_t g) const
  {
    const auto it = std::lower_bound (gidx.begin (), gidx.end (), g);
    return it != gidx.end () && *it == g && owned[static_cast<std::size_t> (it - gidx.begin ())];
  }

  void
  resize (std::size_t n)
  {
    xyz.resize (3 * n);
    gidx.resize (n);
    owned.resize (n);
  }

  void
  set (std::size_t t, const float* p, std::int64_t g, bool own)
  {
    std::memcpy (&xyz[3 * t], p, 3 * sizeof (float));
    gidx[t] = g;
    owned[t] = own ? 1 : 0;
  }

  /** \brief Into ascending global index (the records came from several ranks), then the counts. */
  void
  finish ()
  {
    if (!std::is_sorted (gidx.begin (), gidx.end ())) {
      std::vector<std::size_t> order (gidx.size ());
      std::iota (order.begin (), order.end (), std::size_t (0));
      std::sort (order.begin (), order.end (), [&] (std::size_t a, std::size_t b) { return gidx[a] < gidx[b]; });
      HostVector<float> x2 (xyz.size ());
      HostVector<std::int64_t> g2 (gidx.size ());
      HostVector<std::uint8_t> o2 (owned.size ());
#pragma omp parallel for schedule(static)
      for (std::int64_t j = 0; j < static_cast<std::int64_t> (order.size ()); ++j) {
        const std::size_t from = order[static_cast<std::size_t> (j)];
        std::memcpy (&x2[3 * static_cast<std::size_t> (j)], &xyz[3 * from], 3 * sizeof (float));
        g2[static_cast<std::size_t> (j)] = gidx[from];
        o2[static_cast<std::size_t> (j)] = owned[from];
      }
      xyz.swap (x2);
      gidx.swap (g2);
      owned.swap (o2);
    }
    n_owned = 0;
    for (const std::uint8_t o : owned) n_owned += o;
    contiguous = !gidx.empty () && gidx.back () - gidx.front () + 1 == static_cast<std::int64_t> (gidx.size ());
  }
};

/** \brief The queries that one search round gives each of this rank's partitions, and their rows (the
 *  partition's local indices). */
struct PartitionedKnnIndex::Round
{
  struct Job
  {
    /// The queries are the partition's own points, in order (row_of: their local positions): the rows
    /// come from selfKnnInto() over all its points (halo included: no query upload or sort), and a
    /// query's point, origin and row follow from its global index. Else the lists below hold them.
    bool self = false;
    std::vector<std::uint32_t> row_of;
    std::vector<float> xyz;
    std::vector<std::int32_t> origin;
    std::vector<std::uint64_t> pos;
    /// Round two: each query's search cap (radius), ascending, one knnInto() a run of equal caps.
    std::vector<float> cap;
    int width = 0;
    HostVector<std::int32_t> idx;
    HostVector<float> d2;
    HostVector<std::int32_t> counts;

    std::size_t size () const { return self ? row_of.size () : pos.size (); }
    /** \brief Query q's row among the results. */
    std::size_t row (std::size_t q) const { return self ? row_of[q] : q; }

    void
    add (const float* q, std::int32_t from, std::uint64_t at)
    {
      xyz.insert (xyz.end (), q, q + 3);
      origin.push_back (from);
      pos.push_back (at);
    }
  };
  std::vector<Job> jobs;
};

PartitionedKnnIndex::PartitionedKnnIndex (DevicePool::Ptr pool, Communicator::Ptr comm)
  : pool_ (pool ? std::move (pool) : defaultDevicePool ()), comm_ (comm ? std::move (comm) : selfCommunicator ())
{
  for (std::size_t i = 0; i < pool_->size (); ++i) device_pools_.push_back (std::make_shared<DevicePool> (std::vector<Device>{pool_->device (i)}));
  scratch_.resize (pool_->size ());
}

PartitionedKnnIndex::~PartitionedKnnIndex () = default;

int
PartitionedKnnIndex::rankOf (std::uint64_t g) const
{
  if (rank_offsets_.size () <= 2) return 0;
  return static_cast<int> (std::upper_bound (rank_offsets_.begin (), rank_offsets_.end (), g) - rank_offsets_.begin ()) - 1;
}

void
PartitionedKnnIndex::distribute (const char* base, std::size_t n, std::size_t stride, int ppr)
{
  // Each valid point goes to its owner and to the partitions whose cells touch its cell (the halo): the
  // destinations counted a chunk at a time, then written at their offsets, all in parallel; this rank's
  // own partitions are filled in place, the other ranks' records sent.
  const int R = comm_->size (), me = comm_->rank ();
  const std::size_t P = static_cast<std::size_t> (partition_.parts ());
  const std::size_t chunk = std::size_t (1) << 15, chunks = (n + chunk - 1) / chunk;
  std::vector<std::uint64_t> count (chunks * P, 0);
  auto destinations = [&] (const float* p, int* out) {
    out[0] = partition_.ownerOfPoint (p[0], p[1], p[2]);
    return 1 + partition_.haloParts (p[0], p[1], p[2], out + 1);
  };
  // The first pass keeps each point's owner and whether it has halo copies (2 bytes a point, up to 32,767
  // partitions), so that the second finds the 99% without a halo without their keys again.
  constexpr std::uint16_t kInvalid = 0xffff, kHasHalo = 0x8000;
  const bool coded = P < kHasHalo;
  HostVector<std::uint16_t> code;
  if (coded) detail::growForWrite (code, n);
#pragma omp parallel for schedule(dynamic, 4)
  for (std::int64_t c = 0; c < static_cast<std::int64_t> (chunks); ++c) {
    int dest[1 + kMaxHaloParts];
    std::uint64_t* cnt = &count[static_cast<std::size_t> (c) * P];
    for (std::size_t i = static_cast<std::size_t> (c) * chunk, e = std::min (n, i + chunk); i < e; ++i) {
      const float* p = detail::pointAt (base, stride, i);
      if (!finite3 (p[0], p[1], p[2])) {
        if (coded) code[i] = kInvalid;
        continue;
      }
      const int nd = destinations (p, dest);
      for (int d = 0; d < nd; ++d) ++cnt[dest[d]];
      if (coded) code[i] = static_cast<std::uint16_t> (dest[0] | (nd > 1 ? kHasHalo : 0));
    }
  }
  auto destinationsAgain = [&] (std::size_t i, const float* p, int* out) {
    if (!coded) return finite3 (p[0], p[1], p[2]) ? destinations (p, out) : 0;
    const std::uint16_t cd = code[i];
    if (cd == kInvalid) return 0;
    if (cd & kHasHalo) return destinations (p, out);
    out[0] = cd;
    return 1;
  };
  // Offsets: within a local partition, chunk after chunk (so ascending global index); within a rank's send
  // buffer, partition after partition, chunk after chunk.
  std::vector<std::uint64_t> at (chunks * P, 0), total (P, 0);
  for (std::size_t p = 0; p < P; ++p)
    for (std::size_t c = 0; c < chunks; ++c) {
      at[c * P + p] = total[p];
      total[p] += count[c * P + p];
    }
  std::vector<std::uint64_t> rank_base (P, 0), rank_bytes (static_cast<std::size_t> (R), 0);
  for (std::size_t p = 0; p < P; ++p) {
    const std::size_t r = p / static_cast<std::size_t> (ppr);
    rank_base[p] = rank_bytes[r];
    rank_bytes[r] += total[p] * sizeof (PointRecord);
  }
  // Every rank's count for every partition first, so that each local partition is sized once, source rank
  // after source rank (this rank's own records written in place, at their source's offset), and the
  // received records copied straight to theirs: each source sent a partition's records in ascending
  // global index, and the ranks' index ranges ascend with the rank, so the partitions come out sorted
  // without a sort, and without a second copy of their points.
  const std::size_t RR = static_cast<std::size_t> (R), PP = static_cast<std::size_t> (ppr);
  std::vector<std::uint64_t> counts (RR * P, 0); // counts[src * P + p]: source src's records for partition p
  if (R > 1) comm_->allgather (total.data (), P * sizeof (std::uint64_t), counts.data ());
  else counts = total;
  std::vector<std::uint64_t> src_base (RR * PP, 0); // where source src's records start in local partition j
  for (std::size_t j = 0; j < PP; ++j) {
    std::uint64_t size_j = 0;
    for (std::size_t src = 0; src < RR; ++src) {
      src_base[src * PP + j] = size_j;
      size_j += counts[src * P + static_cast<std::size_t> (me) * PP + j];
    }
    parts_[j]->resize (size_j);
  }
  std::vector<std::vector<char>> send (RR), recv;
  for (int r = 0; r < R; ++r)
    if (r != me) detail::growForWrite (send[static_cast<std::size_t> (r)], rank_bytes[static_cast<std::size_t> (r)]);
#pragma omp parallel for schedule(dynamic, 4)
  for (std::int64_t c = 0; c < static_cast<std::int64_t> (chunks); ++c) {
    int dest[1 + kMaxHaloParts];
    std::vector<std::uint64_t> next (at.begin () + c * static_cast<std::int64_t> (P), at.begin () + (c + 1) * static_cast<std::int64_t> (P));
    for (std::size_t i = static_cast<std::size_t> (c) * chunk, e = std::min (n, i + chunk); i < e; ++i) {
      const float* p = detail::pointAt (base, stride, i);
      const int nd = destinationsAgain (i, p, dest);
      if (nd == 0) continue; // not a valid point
      const std::int64_t g = static_cast<std::int64_t> (offset_ + i);
      for (int d = 0; d < nd; ++d) {
        const std::size_t part = static_cast<std::size_t> (dest[d]);
        const int r = static_cast<int> (part / PP);
        const std::uint64_t slot = next[part]++;
        if (r == me) {
          const std::size_t j = part % PP;
          parts_[j]->set (src_base[static_cast<std::size_t> (me) * PP + j] + slot, p, g, d == 0);
        } else {
          const PointRecord rec{p[0], p[1], p[2], d == 0 ? dest[d] : (dest[d] | kHaloFlag), g};
          std::memcpy (send[static_cast<std::size_t> (r)].data () + rank_base[part] + slot * sizeof (PointRecord), &rec, sizeof rec);
        }
      }
    }
  }
  for (const auto& b : send) stats_.build_bytes_sent += b.size ();
  comm_->alltoallv (send, recv);
  send.clear ();
  for (std::size_t src = 0; src < RR; ++src) {
    if (src == static_cast<std::size_t> (me)) continue;
    const std::vector<char>& buf = recv[src];
    std::uint64_t first = 0; // this source's records for local partitions before j in its buffer
    for (std::size_t j = 0; j < PP; ++j) {
      Part& part = *parts_[j];
      const std::uint64_t n_j = counts[src * P + static_cast<std::size_t> (me) * PP + j], to = src_base[src * PP + j];
#pragma omp parallel for schedule(static)
      for (std::int64_t i = 0; i < static_cast<std::int64_t> (n_j); ++i) {
        PointRecord rec;
        std::memcpy (&rec, buf.data () + (first + static_cast<std::uint64_t> (i)) * sizeof (PointRecord), sizeof rec);
        const float pt[3] = {rec.x, rec.y, rec.z};
        part.set (to + static_cast<std::uint64_t> (i), pt, rec.gidx, !(rec.part & kHaloFlag));
      }
      first += n_j;
    }
  }
  for (auto& part : parts_) part->finish ();
}

void
PartitionedKnnIndex::build (const float* xyz, std::size_t n, std::size_t stride, int k_hint)
{
  const double t0 = detail::nowMs ();
  const bool bad = stride < 3 * sizeof (float) || stride % sizeof (float) != 0 || (n > 0 && !xyz) || n >= static_cast<std::size_t> (INT32_MAX);
  if (comm_->anyRank (bad))
    throw InvalidArgument ("pcl_multigpu: PartitionedKnnIndex::build: a rank gave a null array, a bad stride (a multiple of 4 bytes, at "
                           "least 12) or more than 2^31 - 1 points");
  const int R = comm_->size (), me = comm_->rank ();
  std::vector<std::uint64_t> counts (static_cast<std::size_t> (R));
  const std::uint64_t mine = n;
  comm_->allgather (&mine, sizeof mine, counts.data ());
  rank_offsets_.assign (static_cast<std::size_t> (R) + 1, 0);
  for (int r = 0; r < R; ++r) rank_offsets_[static_cast<std::size_t> (r) + 1] = rank_offsets_[static_cast<std::size_t> (r)] + counts[static_cast<std::size_t> (r)];
  offset_ = rank_offsets_[static_cast<std::size_t> (me)];
  n_global_ = rank_offsets_.back ();
  n_local_ = n;
  k_hint_ = std::max (1, k_hint);
  if (n_global_ >= static_cast<std::uint64_t> (INT32_MAX))
    throw InvalidArgument ("pcl_multigpu: PartitionedKnnIndex: at most 2^31 - 1 points over all ranks for now (the partitions' indexes "
                           "number their points in 32 bits), got " + std::to_string (n_global_));

  // Partitions of each rank: the devices, or as many more as the memory asks (the same on every rank).
  const std::size_t D = pool_->size ();
  budget_ = options_.device_memory;
  if (budget_ == 0) {
    budget_ = ~std::size_t (0);
    for (std::size_t i = 0; i < D; ++i) budget_ = std::min (budget_, static_cast<std::size_t> (0.7 * static_cast<double> (pool_->freeMemory (i))));
  }
  double ppr = options_.parts_per_rank;
  if (ppr <= 0) {
    // The index of a partition within half the budget (the rest for its queries), the halo counted as 15%.
    const double per_part = static_cast<double> (budget_) / 2.0 / kIndexBytesPerPoint;
    const double need = std::ceil (1.15 * static_cast<double> (n_global_) / R / std::max (1.0, per_part));
    ppr = static_cast<double> (D) * std::max (1.0, std::ceil (need / static_cast<double> (D)));
  }
  comm_->allreduceMax (&ppr, 1);
  const int parts_per_rank = static_cast<int> (ppr);
  const double m = options_.points_per_cell > 0.0 ? options_.points_per_cell : std::max (16.0, static_cast<double> (k_hint_));
  partition_ = SpatialPartition::make (xyz, n, stride, R * parts_per_rank, m, *comm_);
  const double t_partition = detail::nowMs () - t0;

  stats_ = PartitionStats{};
  parts_.clear ();
  for (int j = 0; j < parts_per_rank; ++j) {
    parts_.push_back (std::make_unique<Part> ());
    parts_.back ()->id = me * parts_per_rank + j;
  }
  distribute (reinterpret_cast<const char*> (xyz), n, stride, parts_per_rank);
  const double t_distribute = detail::nowMs () - t0 - t_partition;

  // Each partition's box of its own points, on every rank (the forwarding's test).
  std::vector<float> boxes (6 * static_cast<std::size_t> (parts_per_rank));
  for (int j = 0; j < parts_per_rank; ++j) {
    const Part& part = *parts_[static_cast<std::size_t> (j)];
    float* b = &boxes[6 * static_cast<std::size_t> (j)];
    for (int a = 0; a < 3; ++a) {
      float lo = INFINITY, hi = -INFINITY;
#pragma omp parallel for reduction(min : lo) reduction(max : hi) schedule(static)
      for (std::int64_t t = 0; t < static_cast<std::int64_t> (part.gidx.size ()); ++t)
        if (part.owned[static_cast<std::size_t> (t)]) {
          lo = std::min (lo, part.xyz[3 * static_cast<std::size_t> (t) + static_cast<std::size_t> (a)]);
          hi = std::max (hi, part.xyz[3 * static_cast<std::size_t> (t) + static_cast<std::size_t> (a)]);
        }
      b[a] = lo;
      b[3 + a] = hi;
    }
    stats_.owned_points += part.n_owned;
    stats_.halo_points += part.gidx.size () - part.n_owned;
    stats_.largest_part = std::max<std::uint64_t> (stats_.largest_part, part.gidx.size ());
  }
  part_boxes_.assign (6 * static_cast<std::size_t> (R * parts_per_rank), 0.f);
  comm_->allgather (boxes.data (), boxes.size () * sizeof (float), part_boxes_.data ());

  // Resident when every device holds its partitions' indexes within half its budget; else they stream.
  std::vector<double> held (D, 0.0);
  for (int j = 0; j < parts_per_rank; ++j) held[static_cast<std::size_t> (j) % D] += kIndexBytesPerPoint * static_cast<double> (parts_[static_cast<std::size_t> (j)]->gidx.size ());
  resident_ = *std::max_element (held.begin (), held.end ()) <= static_cast<double> (budget_) / 2.0;
  if (resident_)
    pool_->run ([&] (std::size_t d) {
      for (std::size_t j = d; j < parts_.size (); j += D) partIndex (*parts_[j], d);
    });
  stats_.parts = R * parts_per_rank;
  stats_.parts_per_rank = parts_per_rank;
  stats_.resident = resident_;
  stats_.build_ms = detail::nowMs () - t0;
  detail::trace ("PartitionedKnnIndex::build: rank %d of %d, %d partitions (%d here, %s), %llu own + %llu halo points, %.1f ms (partition "
                 "%.1f, distribution %.1f, indexes %.1f)",
                 me, R, stats_.parts, parts_per_rank, resident_ ? "resident" : "streamed", static_cast<unsigned long long> (stats_.owned_points),
                 static_cast<unsigned long long> (stats_.halo_points), stats_.build_ms, t_partition, t_distribute,
                 stats_.build_ms - t_partition - t_distribute);
}

KnnIndex&
PartitionedKnnIndex::partIndex (Part& part, std::size_t device)
{
  if (!part.index) {
    auto index = std::make_unique<KnnIndex> (device_pools_[device]);
    KnnOptions o = options_.knn;
    const double held = kIndexBytesPerPoint * static_cast<double> (part.gidx.size ());
    o.memory_budget = static_cast<std::size_t> (std::max (static_cast<double> (budget_) - held, static_cast<double> (budget_) / 4.0));
    index->setOptions (o);
    index->build (part.xyz.data (), part.gidx.size (), 3 * sizeof (float), k_hint_);
    // Its rows name the global indices (under 2^31: build() refuses more), mapped where they are found, so
    // that no host pass gathers them (random reads, a 64-byte line an entry: 6 s a 133M-point partition on
    // an H200's host, where the device maps them in milliseconds). Ascending, so the ties' order holds.
    if (!part.contiguous || part.gidx.empty () || part.gidx[0] != 0) {
      std::vector<std::int32_t> labels (part.gidx.size ());
#pragma omp parallel for schedule(static)
      for (std::int64_t t = 0; t < static_cast<std::int64_t> (labels.size ()); ++t)
        labels[static_cast<std::size_t> (t)] = static_cast<std::int32_t> (part.gidx[static_cast<std::size_t> (t)]);
      index->setRowLabels (labels.data ());
    }
    part.index = std::move (index);
  }
  return *part.index;
}

void
PartitionedKnnIndex::runRound (Round& round, int width, float radius, const std::function<void (std::size_t, Round&)>& deliver)
{
  const std::size_t D = pool_->size ();
  pool_->run ([&] (std::size_t d) {
    for (std::size_t j = d; j < parts_.size (); j += D) {
      Round::Job& job = round.jobs[j];
      const std::size_t nq = job.size ();
      if (nq == 0) continue;
      Part& part = *parts_[j];
      const std::size_t rows = job.self ? part.gidx.size () : nq;
      const double t_search = detail::nowMs ();
      // The rows go into this device's scratch, kept between queries (its pages already there).
      Scratch& ws = scratch_[d];
      job.idx.swap (ws.idx);
      job.d2.swap (ws.d2);
      job.counts.swap (ws.counts);
      job.width = 0;
      bool none = false;
      std::unique_ptr<KnnIndex> capped;
      if (!resident_ && !job.self && !job.cap.empty () && !part.gidx.empty ()) capped = capIndex (part, round, j, radius, d, none);
      if (!part.gidx.empty () && !none) {
        KnnIndex& index = capped ? *capped : partIndex (part, d);
        job.width = index.rowWidth (width);
        job.idx.resize (rows * static_cast<std::size_t> (job.width)); // written by the search (knnInto's arrays need no initialising)
        job.d2.resize (rows * static_cast<std::size_t> (job.width));
        job.counts.resize (rows);
        const KnnOutput to{job.idx.data (), job.d2.data (), job.counts.data ()};
        if (job.width > 0 && job.self) {
          index.selfKnnInto (width, to, radius);
        } else if (job.width > 0 && !job.cap.empty ()) {
          const std::size_t ww = static_cast<std::size_t> (job.width);
          for (std::size_t b = 0, e; b < nq; b = e) {
            for (e = b + 1; e < nq && job.cap[e] == job.cap[b];) ++e;
            index.knnInto (job.xyz.data () + 3 * b, e - b, 3 * sizeof (float), width,
                           KnnOutput{job.idx.data () + b * ww, job.d2.data () + b * ww, job.counts.data () + b}, std::min (radius, job.cap[b]));
          }
        } else if (job.width > 0) {
          index.knnInto (job.xyz.data (), nq, 3 * sizeof (float), width, to, radius);
        }
      }
      if (job.width == 0) job.counts.assign (rows, 0);
      if (!resident_) part.index.reset (); // out of core: the device's memory back for the next partition
      const std::string how = none ? " (no point within their caps)"
                              : capped && detail::traceOn () ? " (over the " + std::to_string (capped->size ()) + " points within their caps)"
                                                             : std::string ();
      capped.reset ();
      const double t_deliver = detail::nowMs ();
      deliver (j, round);
      detail::trace ("PartitionedKnnIndex: partition %d: %zu queries searched in %.1f ms%s, delivered in %.1f ms", part.id, nq,
                     t_deliver - t_search, how.c_str (), detail::nowMs () - t_deliver);
      job.idx.swap (ws.idx);
      job.d2.swap (ws.d2);
      job.counts.swap (ws.counts);
      Round::Job done;
      std::swap (job, done); // its memory back too
    }
  });
}


std::unique_ptr<KnnIndex>
PartitionedKnnIndex::capIndex (const Part& part, const Round& round, std::size_t j, float radius, std::size_t device, bool& none)
{
  // A row sent on is searched with its cap: only the points strictly within it can enter the row (the
  // index's cap is strict, d2 < cap^2). So an index of every partition point within some row's cap gives
  // each row the same candidates, the same squared distances (the same floats: squaredDistance() of the
  // raw coordinates on every path) and, its points kept in ascending global index with those as row
  // labels, the same order of ties: the whole index's rows. The points are found through a hash of cells
  // of the largest cap (a ball then covers at most 2 x 2 x 2 of them), each point tested in double
  // against its cap widened a little (a superset of the float test does no harm; a subset would).
  none = false;
  const Round::Job& job = round.jobs[j];
  const std::size_t nq = job.size (), n = part.gidx.size ();
  // Worth it for a few rows in a large partition only: the selection reads every point once.
  if (nq == 0 || nq * 64 > n) return nullptr;
  // Each cap widened by a relative 1e-5 for the boxes, the cells and the test alike: a point that the
  // float test (d2 < cap^2, each operation rounded) admits is within cap x (1 + 3e-7) exactly.
  std::vector<double> caps (nq);
  for (std::size_t q = 0; q < nq; ++q) {
    caps[q] = static_cast<double> (job.cap.empty () ? radius : std::min (radius, job.cap[q])) * (1.0 + 1e-5); // radius search: its radius
    if (!std::isfinite (caps[q])) return nullptr; // a row without a bound reaches every point
  }
  std::vector<double> sorted (caps);
  std::nth_element (sorted.begin (), sorted.begin () + static_cast<std::ptrdiff_t> (nq / 2), sorted.end ());
  const double median = sorted[nq / 2], h = *std::max_element (caps.begin (), caps.end ());
  // A few far-reaching rows would make the cells large and every point test many rows: the whole index.
  if (!(h > 0.0) || h > 16.0 * std::max (median, 1e-30)) return nullptr;
  double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (std::size_t q = 0; q < nq; ++q)
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min (lo[a], static_cast<double> (job.xyz[3 * q + a]) - caps[q]);
      hi[a] = std::max (hi[a], static_cast<double> (job.xyz[3 * q + a]) + caps[q]);
    }
  std::int64_t cells[3];
  for (int a = 0; a < 3; ++a) {
    const double c = std::floor ((hi[a] - lo[a]) / h) + 1.0;
    if (!(c < static_cast<double> (1 << 20))) return nullptr; // the keys take 20 bits an axis
    cells[a] = static_cast<std::int64_t> (c);
  }
  auto cellOf = [&] (int a, double v) {
    const std::int64_t c = static_cast<std::int64_t> (std::floor ((v - lo[a]) / h));
    return std::min (std::max<std::int64_t> (c, 0), cells[a] - 1);
  };
  auto keyOf = [] (std::int64_t x, std::int64_t y, std::int64_t z) {
    return static_cast<std::uint64_t> (x) | (static_cast<std::uint64_t> (y) << 20) | (static_cast<std::uint64_t> (z) << 40);
  };
  // (cell, row) for every cell a row's ball box touches, sorted: a CSR of the rows by cell.
  std::vector<std::pair<std::uint64_t, std::uint32_t>> pairs;
  pairs.reserve (8 * nq);
  for (std::size_t q = 0; q < nq; ++q) {
    std::int64_t c0[3], c1[3];
    for (int a = 0; a < 3; ++a) {
      c0[a] = cellOf (a, static_cast<double> (job.xyz[3 * q + a]) - caps[q]);
      c1[a] = cellOf (a, static_cast<double> (job.xyz[3 * q + a]) + caps[q]);
    }
    for (std::int64_t z = c0[2]; z <= c1[2]; ++z)
      for (std::int64_t y = c0[1]; y <= c1[1]; ++y)
        for (std::int64_t x = c0[0]; x <= c1[0]; ++x) pairs.emplace_back (keyOf (x, y, z), static_cast<std::uint32_t> (q));
  }
  std::sort (pairs.begin (), pairs.end ());
  // An open-addressing table: cell key -> its run of rows in `pairs`.
  std::size_t slots = 16;
  while (slots < 2 * pairs.size ()) slots *= 2;
  struct Slot
  {
    std::uint64_t key = ~std::uint64_t (0);
    std::uint32_t begin = 0, end = 0;
  };
  std::vector<Slot> table (slots);
  auto hashOf = [slots] (std::uint64_t k) {
    k ^= k >> 33;
    k *= 0xff51afd7ed558ccdULL;
    k ^= k >> 33;
    return static_cast<std::size_t> (k) & (slots - 1);
  };
  for (std::size_t b = 0, e; b < pairs.size (); b = e) {
    for (e = b + 1; e < pairs.size () && pairs[e].first == pairs[b].first;) ++e;
    std::size_t s = hashOf (pairs[b].first);
    while (table[s].key != ~std::uint64_t (0)) s = (s + 1) & (slots - 1);
    table[s] = Slot{pairs[b].first, static_cast<std::uint32_t> (b), static_cast<std::uint32_t> (e)};
  }
  // The points within some row's cap, in order (chunks of the points, each kept in order).
  const std::size_t chunk = 1 << 16, chunks = (n + chunk - 1) / chunk;
  std::vector<std::vector<std::uint32_t>> picked (chunks);
#pragma omp parallel for schedule(dynamic, 1)
  for (std::int64_t c = 0; c < static_cast<std::int64_t> (chunks); ++c) {
    std::vector<std::uint32_t>& mine = picked[static_cast<std::size_t> (c)];
    for (std::size_t t = static_cast<std::size_t> (c) * chunk, e = std::min (n, t + chunk); t < e; ++t) {
      const double p[3] = {part.xyz[3 * t], part.xyz[3 * t + 1], part.xyz[3 * t + 2]};
      if (p[0] < lo[0] || p[0] > hi[0] || p[1] < lo[1] || p[1] > hi[1] || p[2] < lo[2] || p[2] > hi[2]) continue; // NaN too
      const std::uint64_t key = keyOf (cellOf (0, p[0]), cellOf (1, p[1]), cellOf (2, p[2]));
      std::size_t s = hashOf (key);
      while (table[s].key != key && table[s].key != ~std::uint64_t (0)) s = (s + 1) & (slots - 1);
      if (table[s].key != key) continue;
      for (std::uint32_t i = table[s].begin; i < table[s].end; ++i) {
        const std::size_t q = pairs[i].second;
        const double dx = p[0] - job.xyz[3 * q], dy = p[1] - job.xyz[3 * q + 1], dz = p[2] - job.xyz[3 * q + 2];
        if (dx * dx + dy * dy + dz * dz <= caps[q] * caps[q]) {
          mine.push_back (static_cast<std::uint32_t> (t));
          break;
        }
      }
    }
  }
  std::size_t m = 0;
  for (const auto& v : picked) m += v.size ();
  if (m * 4 > n) return nullptr; // most of the partition: its own index
  {
    std::lock_guard<std::mutex> lock (stats_mutex_);
    ++stats_.capped_searches;
    stats_.capped_points += m;
  }
  if (m == 0) {
    none = true;
    return nullptr;
  }
  std::vector<float> xyz (3 * m);
  std::vector<std::int32_t> labels (m);
  std::size_t at = 0;
  for (const auto& v : picked)
    for (std::uint32_t t : v) {
      std::memcpy (&xyz[3 * at], &part.xyz[3 * static_cast<std::size_t> (t)], 3 * sizeof (float));
      labels[at++] = static_cast<std::int32_t> (part.gidx[t]);
    }
  auto index = std::make_unique<KnnIndex> (device_pools_[device]);
  index->setOptions (options_.knn);
  index->build (xyz.data (), m, 3 * sizeof (float), k_hint_);
  index->setRowLabels (labels.data ());
  return index;
}

void
PartitionedKnnIndex::sendOn (const float* qp, float bound2, int from_part, std::uint64_t pos, int origin, std::vector<std::vector<char>>& forwards)
{
  const int P = partition_.parts (), ppr = static_cast<int> (parts_.size ());
  const double slack = partition_.grid ().margin;
  for (int p = 0; p < P; ++p) {
    if (p == from_part) continue;
    const float* b = &part_boxes_[6 * static_cast<std::size_t> (p)];
    if (!(b[0] <= b[3])) continue; // owns no point
    double gap2 = 0.0;
    for (int a = 0; a < 3; ++a) {
      const double v = qp[a], lo = b[a], hi = b[3 + a];
      const double gap = v < lo ? lo - v : (v > hi ? v - hi : 0.0);
      const double shrunk = std::max (0.0, gap - slack);
      gap2 += shrunk * shrunk;
    }
    if (gap2 > static_cast<double> (bound2)) continue;
    append (forwards[static_cast<std::size_t> (p / ppr)], QueryRecord{qp[0], qp[1], qp[2], p, pos, origin, bound2});
    ++stats_.queries_forwarded;
  }
}

void
PartitionedKnnIndex::query (Round& round, int k, float radius, PartitionedKnnResult& out)
{
  const int R = comm_->size (), me = comm_->rank ();
  const int W = static_cast<int> (std::min<std::uint64_t> (static_cast<std::uint64_t> (k), partition_.validPoints ()));
  const std::size_t nq = out.n_queries, WW = static_cast<std::size_t> (W);
  out.k = W;
  // Rows written in full where they are found; counts -1 until then (the rows nothing wrote are padded
  // after round one), so that no serial pass initialises the gigabytes first.
  detail::growForWrite (out.indices, nq * WW);
  detail::growForWrite (out.sqr_distances, nq * WW);
  detail::growForWrite (out.counts, nq);
  // The rows' pages mapped while the first partitions are searched (a partition's rows land all over
  // them: its first delivery took every page's first touch, 3.3 s of 20M rows of 16 on the CPU against
  // 0.26 s for the next ones).
  detail::BackgroundPrefault prefault;
  if (nq * WW * sizeof (std::int64_t) >= (std::size_t (256) << 20)) {
    const int threads = std::max (1, static_cast<int> (std::thread::hardware_concurrency ()) / 4);
    prefault.add (out.indices.data (), nq * WW * sizeof (std::int64_t), threads);
    prefault.add (out.sqr_distances.data (), nq * WW * sizeof (float), threads);
  }
#pragma omp parallel for schedule(static)
  for (std::int64_t q = 0; q < static_cast<std::int64_t> (nq); ++q) out.counts[static_cast<std::size_t> (q)] = -1;
  stats_.queries_forwarded = 0;
  stats_.query_bytes_sent = 0;
  stats_.capped_searches = stats_.capped_points = 0;
  stats_.exchange_ms = stats_.search_ms = 0.0;
  const float cap2 = std::isinf (radius) ? INFINITY : radius * radius;
  const int P = partition_.parts ();
  const int ppr = static_cast<int> (parts_.size ());
  // The replies and the received buffers are the index's own, kept between queries: a repeated query
  // writes pages it already has (on a VM a fresh 4 KB page costs ~10 us, more than its copy).
  std::vector<std::vector<char>>& replies = replies_ws_;
  std::vector<std::vector<char>>& recv = recv_ws_;
  std::vector<std::vector<char>> forwards (static_cast<std::size_t> (R));
  replies.resize (static_cast<std::size_t> (R));
  for (auto& b : replies) b.clear ();
  std::mutex send_mutex;
  auto writeRow = [&] (std::size_t pos, int c, const std::int32_t* idx, const float* d) {
    std::int64_t* rg = out.indices.data () + pos * WW;
    float* rd = out.sqr_distances.data () + pos * WW;
    for (int e = 0; e < c; ++e) {
      rg[e] = idx[e]; // the index's rows carry the global indices (its row labels)
      rd[e] = d[e];
    }
    for (int e = c; e < W; ++e) {
      rg[e] = -1;
      rd[e] = INFINITY;
    }
    out.counts[pos] = c;
  };
  auto queryOrigin = [&] (const Round::Job& job, const Part& part, std::size_t q, int& origin, std::uint64_t& pos, const float*& point) {
    if (job.self) {
      const std::uint64_t g = static_cast<std::uint64_t> (part.gidx[job.row_of[q]]);
      origin = rankOf (g);
      pos = g - rank_offsets_[static_cast<std::size_t> (origin)];
      point = &part.xyz[3 * static_cast<std::size_t> (job.row_of[q])];
    } else {
      origin = job.origin[q];
      pos = job.pos[q];
      point = &job.xyz[3 * q];
    }
  };

  // Round one: each query in the partition that owns its cell. Its row goes back to the rank that asked
  // (written in place when that is this rank); a row not provably complete is also sent on to every other
  // partition whose own points' box lies within its k-th distance.
  auto first = [&] (std::size_t j, Round& r) {
    const Round::Job& job = r.jobs[j];
    const Part& part = *parts_[j];
    const std::size_t w = static_cast<std::size_t> (job.width);
    const std::int64_t n = static_cast<std::int64_t> (job.size ());
    std::vector<std::uint8_t> pending (job.size (), 0); // 1: a reply to pack, 2: also rows to send on
    std::vector<std::int32_t> origin_of (R > 1 ? job.size () : 0);
#pragma omp parallel for schedule(static)
    for (std::int64_t qi = 0; qi < n; ++qi) {
      const std::size_t q = static_cast<std::size_t> (qi), row = job.row (q);
      int origin;
      std::uint64_t pos;
      const float* point;
      queryOrigin (job, part, q, origin, pos, point);
      const int c = job.counts[row];
      const float* d = job.d2.data () + row * w;
      if (origin == me) writeRow (pos, c, job.idx.data () + row * w, d);
      const float bound2 = c == W ? d[W - 1] : cap2;
      const bool open = P > 1 && !partition_.complete (point, bound2);
      pending[q] = static_cast<std::uint8_t> ((origin != me ? 1 : 0) | (open ? 2 : 0));
      if (R > 1) origin_of[q] = origin;
    }
    // The rows of other ranks' queries packed in parallel, each at its slot of its rank's buffer (under
    // the lock: another device's partition may grow the same buffers), then the rows to send on.
    std::lock_guard<std::mutex> lock (send_mutex);
    if (R > 1) {
      const std::size_t rb = replyBytes (W), RR = static_cast<std::size_t> (R);
      const std::size_t chunk = std::size_t (1) << 14, chunks = (job.size () + chunk - 1) / chunk;
      std::vector<std::uint64_t> slot (chunks * RR, 0);
#pragma omp parallel for schedule(static)
      for (std::int64_t c = 0; c < static_cast<std::int64_t> (chunks); ++c)
        for (std::size_t q = static_cast<std::size_t> (c) * chunk, e = std::min (job.size (), q + chunk); q < e; ++q)
          if (pending[q] & 1) ++slot[static_cast<std::size_t> (c) * RR + static_cast<std::size_t> (origin_of[q])];
      for (std::size_t r = 0; r < RR; ++r) {
        std::uint64_t at = replies[r].size () / rb;
        for (std::size_t c = 0; c < chunks; ++c) {
          const std::uint64_t n_c = slot[c * RR + r];
          slot[c * RR + r] = at;
          at += n_c;
        }
        detail::growForWrite (replies[r], at * rb);
      }
#pragma omp parallel for schedule(static)
      for (std::int64_t c = 0; c < static_cast<std::int64_t> (chunks); ++c) {
        for (std::size_t q = static_cast<std::size_t> (c) * chunk, e = std::min (job.size (), q + chunk); q < e; ++q) {
          if (!(pending[q] & 1)) continue;
          int origin;
          std::uint64_t pos;
          const float* point;
          queryOrigin (job, part, q, origin, pos, point);
          const std::size_t row = job.row (q);
          const int cnt = job.counts[row];
          std::uint64_t& at = slot[static_cast<std::size_t> (c) * RR + static_cast<std::size_t> (origin)];
          writeReply (replies[static_cast<std::size_t> (origin)].data () + at * rb, W, pos, cnt, job.idx.data () + row * w,
                      job.d2.data () + row * w);
          ++at;
        }
      }
    }
    for (std::size_t q = 0; q < job.size (); ++q) {
      if (!(pending[q] & 2)) continue;
      const std::size_t row = job.row (q);
      int origin;
      std::uint64_t pos;
      const float* qp;
      queryOrigin (job, part, q, origin, pos, qp);
      const int c = job.counts[row];
      const float* d = job.d2.data () + row * w;
      sendOn (qp, c == W ? d[W - 1] : cap2, part.id, pos, origin, forwards);
    }
  };
  double t = detail::nowMs ();
  if (W > 0) runRound (round, W, radius, first);
  round.jobs.clear ();
  stats_.search_ms += detail::nowMs () - t;

  // Rows from other ranks into out: in round one every row comes once (copied, in parallel); in round two
  // a row may come from several partitions (merged, one after another).
  const std::size_t rb = replyBytes (W);
  auto takeReplies = [&] (const std::vector<std::vector<char>>& bufs, bool merge) {
    for (const auto& buf : bufs) {
      const std::int64_t n = static_cast<std::int64_t> (buf.size () / rb);
      auto take = [&] (std::int64_t i) {
        const char* p = buf.data () + static_cast<std::size_t> (i) * rb;
        RowRecord h;
        std::memcpy (&h, p, sizeof h);
        const std::int32_t* g = reinterpret_cast<const std::int32_t*> (p + sizeof h);
        const float* d = reinterpret_cast<const float*> (p + replyDistances (W));
        const std::size_t o = h.pos * WW;
        if (merge) {
          mergeRow (out.indices.data () + o, out.sqr_distances.data () + o, out.counts[h.pos], W, g, d, h.count);
        } else {
          std::int64_t* rg = out.indices.data () + o;
          for (std::size_t e = 0; e < WW; ++e) rg[e] = g[e];
          std::memcpy (out.sqr_distances.data () + o, d, WW * sizeof (float));
          out.counts[h.pos] = h.count;
        }
      };
      if (merge) {
        for (std::int64_t i = 0; i < n; ++i) take (i);
      } else {
#pragma omp parallel for schedule(static)
        for (std::int64_t i = 0; i < n; ++i) take (i);
      }
    }
  };
  t = detail::nowMs ();
  for (const auto& b : replies) stats_.query_bytes_sent += b.size ();
  for (const auto& b : forwards) stats_.query_bytes_sent += b.size ();
  comm_->alltoallv (replies, recv);
  for (auto& b : replies) b.clear ();
  takeReplies (recv, false);
  comm_->alltoallv (forwards, recv);
  forwards.clear ();
  stats_.exchange_ms += detail::nowMs () - t;
  // Rows no partition wrote (NaN queries, an empty index): padded.
#pragma omp parallel for schedule(static)
  for (std::int64_t qi = 0; qi < static_cast<std::int64_t> (nq); ++qi) {
    const std::size_t q = static_cast<std::size_t> (qi);
    if (out.counts[q] >= 0) continue;
    out.counts[q] = 0;
    std::fill (out.indices.begin () + static_cast<std::ptrdiff_t> (q * WW), out.indices.begin () + static_cast<std::ptrdiff_t> ((q + 1) * WW), -1);
    std::fill (out.sqr_distances.begin () + static_cast<std::ptrdiff_t> (q * WW), out.sqr_distances.begin () + static_cast<std::ptrdiff_t> ((q + 1) * WW),
               INFINITY);
  }

  // Round two: the rows sent on, searched where they were sent and merged at the rank that asked.
  Round second;
  second.jobs.resize (parts_.size ());
  // Each row sent on is searched with its k-th distance so far as a cap (a point farther cannot enter it),
  // rounded up to a power of sqrt(2) so that a few searches serve a partition's rows: without it a query
  // from the far side of a sphere crossed the other half's empty inside to find k points that cannot count
  // (44 us a query on an H200).
  std::vector<std::vector<QueryRecord>> sent_on (parts_.size ());
  for (const auto& buf : recv)
    for (std::size_t at = 0; at + sizeof (QueryRecord) <= buf.size ();) {
      QueryRecord rec = readAt<QueryRecord> (buf, at);
      if (std::isfinite (rec.bound2)) {
        const double r0 = std::sqrt (static_cast<double> (rec.bound2)) * (1.0 + 1e-5) + 1e-30;
        rec.bound2 = static_cast<float> (std::exp2 (std::ceil (2.0 * std::log2 (r0)) / 2.0)); // now a radius, r^2 > bound2
      }
      sent_on[static_cast<std::size_t> (rec.part % ppr)].push_back (rec);
    }
  for (auto& b : recv) b.clear ();
  for (std::size_t j = 0; j < parts_.size (); ++j) {
    auto& list = sent_on[j];
    std::stable_sort (list.begin (), list.end (), [] (const QueryRecord& a, const QueryRecord& b) { return a.bound2 < b.bound2; });
    for (const QueryRecord& rec : list) {
      const float q[3] = {rec.x, rec.y, rec.z};
      second.jobs[j].add (q, rec.origin, rec.pos);
      second.jobs[j].cap.push_back (rec.bound2);
    }
  }
  sent_on.clear ();
  auto more = [&] (std::size_t j, Round& r) {
    const Round::Job& job = r.jobs[j];
    const std::size_t w = static_cast<std::size_t> (job.width);
    std::lock_guard<std::mutex> lock (send_mutex); // two partitions may merge into one row
    for (std::size_t q = 0; q < job.size (); ++q) {
      const int c = job.counts[q];
      const std::int32_t* g = job.idx.data () + q * w; // global: the index's row labels
      const float* d = job.d2.data () + q * w;
      if (job.origin[q] == me) {
        const std::size_t o = job.pos[q] * WW;
        mergeRow (out.indices.data () + o, out.sqr_distances.data () + o, out.counts[job.pos[q]], W, g, d, c);
      } else {
        std::vector<char>& buf = replies[static_cast<std::size_t> (job.origin[q])];
        buf.resize (buf.size () + rb);
        writeReply (buf.data () + buf.size () - rb, W, job.pos[q], c, g, d);
      }
    }
  };
  t = detail::nowMs ();
  if (W > 0) runRound (second, W, radius, more);
  stats_.search_ms += detail::nowMs () - t;
  t = detail::nowMs ();
  for (const auto& b : replies) stats_.query_bytes_sent += b.size ();
  comm_->alltoallv (replies, recv);
  takeReplies (recv, true);
  for (auto& b : replies) b.clear ();
  for (auto& b : recv) b.clear ();
  stats_.exchange_ms += detail::nowMs () - t;
  detail::trace ("PartitionedKnnIndex: rank %d: %zu queries, %llu rows sent on, search %.1f ms, exchanges %.1f ms", me, nq,
                 static_cast<unsigned long long> (stats_.queries_forwarded), stats_.search_ms, stats_.exchange_ms);
}

void
PartitionedKnnIndex::knn (const float* queries, std::size_t nq, std::size_t stride, int k, PartitionedKnnResult& out, float radius)
{
  const bool bad = stride < 3 * sizeof (float) || stride % sizeof (float) != 0 || (nq > 0 && !queries) || k < 1;
  if (comm_->anyRank (bad))
    throw InvalidArgument ("pcl_multigpu: PartitionedKnnIndex::knn: a rank gave a null query array, a bad stride or k < 1");
  Round round;
  route (queries, nq, stride, round);
  out.n_queries = nq;
  query (round, k, radius, out);
}

void
PartitionedKnnIndex::route (const float* queries, std::size_t nq, std::size_t stride, Round& round)
{
  const int R = comm_->size (), me = comm_->rank ();
  const int ppr = static_cast<int> (parts_.size ());
  round.jobs.assign (parts_.size (), Round::Job{});
  std::vector<std::vector<char>> send (static_cast<std::size_t> (R)), recv;
  const char* base = reinterpret_cast<const char*> (queries);
  for (std::size_t i = 0; i < nq; ++i) {
    const float* q = detail::pointAt (base, stride, i);
    if (!finite3 (q[0], q[1], q[2]) || partition_.validPoints () == 0) continue; // finds nothing
    const int part = partition_.ownerOfPoint (q[0], q[1], q[2]);
    const int r = part / ppr;
    if (r == me) round.jobs[static_cast<std::size_t> (part % ppr)].add (q, me, i);
    else append (send[static_cast<std::size_t> (r)], QueryRecord{q[0], q[1], q[2], part, i, me, INFINITY});
  }
  comm_->alltoallv (send, recv);
  for (const auto& buf : recv)
    for (std::size_t at = 0; at + sizeof (QueryRecord) <= buf.size ();) {
      const QueryRecord rec = readAt<QueryRecord> (buf, at);
      const float q[3] = {rec.x, rec.y, rec.z};
      round.jobs[static_cast<std::size_t> (rec.part % ppr)].add (q, rec.origin, rec.pos);
    }
}

void
PartitionedKnnIndex::selfKnn (int k, PartitionedKnnResult& out, float radius)
{
  if (comm_->anyRank (k < 1)) throw InvalidArgument ("pcl_multigpu: PartitionedKnnIndex::selfKnn: k must be >= 1");
  Round round;
  round.jobs.resize (parts_.size ());
  for (std::size_t j = 0; j < parts_.size (); ++j) {
    const Part& part = *parts_[j];
    Round::Job& job = round.jobs[j];
    job.self = true;
    job.row_of.reserve (part.n_owned);
    for (std::size_t t = 0; t < part.gidx.size (); ++t)
      if (part.owned[t]) job.row_of.push_back (static_cast<std::uint32_t> (t));
  }
  out.n_queries = n_local_;
  query (round, k, radius, out);
}

void
PartitionedKnnIndex::runRadiusRound (Round& round, float radius, const std::function<void (std::size_t, const Round&, const RadiusResult&)>& deliver)
{
  const std::size_t D = pool_->size ();
  pool_->run ([&] (std::size_t d) {
    for (std::size_t j = d; j < parts_.size (); j += D) {
      Round::Job& job = round.jobs[j];
      if (job.size () == 0) continue;
      Part& part = *parts_[j];
      RadiusResult rows;
      rows.n_queries = job.size ();
      rows.offsets.assign (job.size () + 1, 0);
      // Few queries in a streamed partition: an index of its points within the radius of one (capIndex).
      bool none = false;
      std::unique_ptr<KnnIndex> capped;
      if (!resident_ && !part.gidx.empty ()) capped = capIndex (part, round, j, radius, d, none);
      if (!part.gidx.empty () && !none)
        (capped ? *capped : partIndex (part, d)).radiusSearch (job.xyz.data (), job.size (), 3 * sizeof (float), radius, rows, 0, true);
      capped.reset ();
      if (!resident_) part.index.reset (); // out of core: the device's memory back for the next partition
      deliver (j, round, rows);
      Round::Job done;
      std::swap (job, done);
    }
  });
}

void
PartitionedKnnIndex::radiusSearch (const float* queries, std::size_t nq, std::size_t stride, float radius, PartitionedRadiusResult& out,
                                   int max_nn)
{
  const bool bad = stride < 3 * sizeof (float) || stride % sizeof (float) != 0 || (nq > 0 && !queries) || std::isnan (radius) || radius < 0.f ||
                   max_nn < 0;
  if (comm_->anyRank (bad))
    throw InvalidArgument ("pcl_multigpu: PartitionedKnnIndex::radiusSearch: a rank gave a null query array, a bad stride, a radius that "
                           "is NaN or negative, or max_nn < 0");
  out.n_queries = nq;
  out.offsets.assign (nq + 1, 0);
  if (max_nn > 0) {
    // The max_nn closest within the radius: the hybrid kNN's rows, compacted.
    PartitionedKnnResult rows;
    knn (queries, nq, stride, max_nn, rows, radius);
    for (std::size_t q = 0; q < nq; ++q) out.offsets[q + 1] = out.offsets[q] + rows.counts[q];
    detail::growForWrite (out.indices, static_cast<std::size_t> (out.offsets[nq]));
    detail::growForWrite (out.sqr_distances, static_cast<std::size_t> (out.offsets[nq]));
    const std::size_t kk = static_cast<std::size_t> (rows.k);
#pragma omp parallel for schedule(static)
    for (std::int64_t q = 0; q < static_cast<std::int64_t> (nq); ++q) {
      const std::size_t o = static_cast<std::size_t> (out.offsets[q]), c = static_cast<std::size_t> (rows.counts[q]);
      std::copy_n (rows.indices.data () + q * kk, c, out.indices.data () + o);
      std::copy_n (rows.sqr_distances.data () + q * kk, c, out.sqr_distances.data () + o);
    }
    return;
  }

  // Round one: each query searched in the partition that owns its cell (own points and halo); a row that
  // complete() cannot close at the radius is sent on to the partitions whose points' box lies within it,
  // which return what they own. Every partition's answer is a piece of the row, sorted by (squared
  // distance, global index); the pieces meet at the rank that asked and merge there, each point once.
  const int R = comm_->size (), me = comm_->rank ();
  const int ppr = static_cast<int> (parts_.size ());
  const float r2 = radius * radius;
  stats_.queries_forwarded = 0;
  stats_.query_bytes_sent = 0;
  stats_.capped_searches = stats_.capped_points = 0;
  stats_.exchange_ms = stats_.search_ms = 0.0;
  Round round;
  double t = detail::nowMs ();
  route (queries, nq, stride, round);
  stats_.exchange_ms += detail::nowMs () - t;
  std::vector<std::vector<char>> pieces (static_cast<std::size_t> (R)), forwards (static_cast<std::size_t> (R));
  std::vector<std::vector<char>> got; // every piece that reached this rank, buffer after buffer
  std::mutex send_mutex;
  // A partition's rows (their indices global: the index's row labels) as pieces to the ranks that asked:
  // in round one every entry (own and halo) and the rows sent on; in round two only what it owns.
  auto pack = [&] (std::size_t j, const Round& r, const RadiusResult& rows, bool round_two) {
    const Round::Job& job = r.jobs[j];
    const Part& part = *parts_[j];
    std::lock_guard<std::mutex> lock (send_mutex);
    for (std::size_t q = 0; q < job.size (); ++q) {
      const std::size_t o = static_cast<std::size_t> (rows.offsets[q]), c = static_cast<std::size_t> (rows.offsets[q + 1]) - o;
      appendPiece (pieces[static_cast<std::size_t> (job.origin[q])], job.pos[q], rows.indices.data () + o, rows.sqr_distances.data () + o, c,
                   [&] (std::int32_t g) { return !round_two || part.owns (g); });
      if (!round_two && ppr * R > 1 && !partition_.complete (&job.xyz[3 * q], r2))
        sendOn (&job.xyz[3 * q], r2, part.id, job.pos[q], job.origin[q], forwards);
    }
  };
  auto first = [&] (std::size_t j, const Round& r, const RadiusResult& rows) { pack (j, r, rows, false); };
  t = detail::nowMs ();
  runRadiusRound (round, radius, first);
  stats_.search_ms += detail::nowMs () - t;
  t = detail::nowMs ();
  for (const auto& b : pieces) stats_.query_bytes_sent += b.size ();
  for (const auto& b : forwards) stats_.query_bytes_sent += b.size ();
  std::vector<std::vector<char>> recv;
  got.push_back (std::move (pieces[static_cast<std::size_t> (me)]));
  pieces[static_cast<std::size_t> (me)].clear ();
  comm_->alltoallv (pieces, recv);
  for (auto& b : recv) got.push_back (std::move (b));
  comm_->alltoallv (forwards, recv);
  stats_.exchange_ms += detail::nowMs () - t;

  // Round two: the rows sent on, searched at the radius where they were sent; only the points a
  // partition owns go back (its halo copies are another partition's own).
  Round second;
  second.jobs.resize (parts_.size ());
  for (const auto& buf : recv)
    for (std::size_t at = 0; at + sizeof (QueryRecord) <= buf.size ();) {
      const QueryRecord rec = readAt<QueryRecord> (buf, at);
      const float q[3] = {rec.x, rec.y, rec.z};
      second.jobs[static_cast<std::size_t> (rec.part % ppr)].add (q, rec.origin, rec.pos);
    }
  recv.clear ();
  pieces.assign (static_cast<std::size_t> (R), {});
  auto more = [&] (std::size_t j, const Round& r, const RadiusResult& rows) { pack (j, r, rows, true); };
  t = detail::nowMs ();
  runRadiusRound (second, radius, more);
  stats_.search_ms += detail::nowMs () - t;
  t = detail::nowMs ();
  for (const auto& b : pieces) stats_.query_bytes_sent += b.size ();
  got.push_back (std::move (pieces[static_cast<std::size_t> (me)]));
  pieces[static_cast<std::size_t> (me)].clear ();
  comm_->alltoallv (pieces, recv);
  pieces.clear ();
  for (auto& b : recv) got.push_back (std::move (b));
  recv.clear ();
  stats_.exchange_ms += detail::nowMs () - t;

  // The pieces into rows: counted, placed, and the rows of more than one piece merged (sorted, each
  // global index once: a halo copy and its owner's answer carry the same distance bits).
  struct Placed
  {
    const char* src;
    std::size_t count, dst;
  };
  std::vector<std::uint32_t> n_pieces (nq, 0);
  std::vector<std::int64_t> raw (nq + 1, 0);
  std::vector<Placed> placed;
  for (const auto& buf : got)
    for (std::size_t at = 0; at + sizeof (PieceHead) <= buf.size ();) {
      PieceHead h;
      std::memcpy (&h, buf.data () + at, sizeof h);
      raw[h.pos + 1] += h.count;
      ++n_pieces[h.pos];
      placed.push_back (Placed{buf.data () + at, static_cast<std::size_t> (h.count), static_cast<std::size_t> (h.pos)});
      at += pieceBytes (static_cast<std::size_t> (h.count));
    }
  for (std::size_t q = 0; q < nq; ++q) raw[q + 1] += raw[q];
  {
    std::vector<std::int64_t> cursor (raw.begin (), raw.end () - 1);
    for (Placed& p : placed) {
      const std::size_t q = p.dst;
      p.dst = static_cast<std::size_t> (cursor[q]);
      cursor[q] += static_cast<std::int64_t> (p.count);
    }
  }
  HostVector<std::int64_t> gi;
  HostVector<float> gd;
  detail::growForWrite (gi, static_cast<std::size_t> (raw[nq]));
  detail::growForWrite (gd, static_cast<std::size_t> (raw[nq]));
#pragma omp parallel for schedule(dynamic, 256)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (placed.size ()); ++i) {
    const Placed& p = placed[static_cast<std::size_t> (i)];
    std::memcpy (gi.data () + p.dst, p.src + sizeof (PieceHead), p.count * sizeof (std::int64_t));
    std::memcpy (gd.data () + p.dst, p.src + sizeof (PieceHead) + p.count * sizeof (std::int64_t), p.count * sizeof (float));
  }
  placed.clear ();
  got.clear ();
  std::vector<std::int64_t> kept (nq, 0);
#pragma omp parallel
  {
    std::vector<std::pair<std::uint64_t, std::int64_t>> row; // (distance bits, global index)
#pragma omp for schedule(dynamic, 256)
    for (std::int64_t qi = 0; qi < static_cast<std::int64_t> (nq); ++qi) {
      const std::size_t q = static_cast<std::size_t> (qi), o = static_cast<std::size_t> (raw[q]), c = static_cast<std::size_t> (raw[q + 1]) - o;
      if (n_pieces[q] <= 1) {
        kept[q] = static_cast<std::int64_t> (c);
        continue;
      }
      row.resize (c);
      for (std::size_t e = 0; e < c; ++e) row[e] = {floatBits (gd[o + e]), gi[o + e]};
      std::sort (row.begin (), row.end ());
      row.erase (std::unique (row.begin (), row.end ()), row.end ());
      for (std::size_t e = 0; e < row.size (); ++e) {
        gi[o + e] = row[e].second;
        gd[o + e] = bitsFloat (static_cast<std::uint32_t> (row[e].first));
      }
      kept[q] = static_cast<std::int64_t> (row.size ());
    }
  }
  for (std::size_t q = 0; q < nq; ++q) out.offsets[q + 1] = out.offsets[q] + kept[q];
  if (out.offsets[nq] == raw[nq]) {
    out.indices.swap (gi);
    out.sqr_distances.swap (gd);
  } else {
    detail::growForWrite (out.indices, static_cast<std::size_t> (out.offsets[nq]));
    detail::growForWrite (out.sqr_distances, static_cast<std::size_t> (out.offsets[nq]));
#pragma omp parallel for schedule(static)
    for (std::int64_t q = 0; q < static_cast<std::int64_t> (nq); ++q) {
      const std::size_t c = static_cast<std::size_t> (kept[static_cast<std::size_t> (q)]);
      std::copy_n (gi.data () + raw[static_cast<std::size_t> (q)], c, out.indices.data () + out.offsets[static_cast<std::size_t> (q)]);
      std::copy_n (gd.data () + raw[static_cast<std::size_t> (q)], c, out.sqr_distances.data () + out.offsets[static_cast<std::size_t> (q)]);
    }
  }
  detail::trace ("PartitionedKnnIndex: rank %d: %zu radius queries, %llu rows sent on, %lld entries, search %.1f ms, exchanges %.1f ms", me, nq,
                 static_cast<unsigned long long> (stats_.queries_forwarded), static_cast<long long> (out.offsets[nq]), stats_.search_ms,
                 stats_.exchange_ms);
}

} // namespace multigpu
} // namespace pcl
