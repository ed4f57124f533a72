#include "pcl_multigpu/grid/partition.h"

#include <parallel/algorithm>

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/grid/grid_cpu.h"
#include "pcl_multigpu/runtime/comm_records.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/host_memory.h"

namespace pcl {
namespace multigpu {

namespace {

constexpr int kSketchBits = 14; // 16,384 registers: about 0.8% standard error on the distinct count

std::uint64_t
mix64 (std::uint64_t x)
{
  // splitmix64's finaliser: every key bit reaches every hash bit.
  x += 0x9e3779b97f4a7c15ull;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ull;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebull;
  return x ^ (x >> 31);
}

/** \brief Distinct cell keys over every rank, by a HyperLogLog sketch: registers merged by maximum, so
 *  the estimate is the same on every rank and for every split of the points. */
double
distinctKeys (const HostVector<std::uint64_t>& keys, Communicator& comm)
{
  const std::size_t m = std::size_t (1) << kSketchBits;
  std::vector<double> reg (m, 0.0);
#pragma omp parallel
  {
    std::vector<std::uint8_t> mine (m, 0);
#pragma omp for nowait schedule(static)
    for (std::int64_t i = 0; i < static_cast<std::int64_t> (keys.size ()); ++i) {
      const std::uint64_t h = mix64 (keys[static_cast<std::size_t> (i)]);
      const std::size_t j = static_cast<std::size_t> (h >> (64 - kSketchBits));
      const std::uint64_t rest = (h << kSketchBits) | (std::uint64_t (1) << (kSketchBits - 1)); // never 0
      std::uint8_t rho = 1;
      for (std::uint64_t b = std::uint64_t (1) << 63; !(rest & b); b >>= 1) ++rho;
      mine[j] = std::max (mine[j], rho);
    }
#pragma omp critical
    for (std::size_t j = 0; j < m; ++j) reg[j] = std::max (reg[j], static_cast<double> (mine[j]));
  }
  comm.allreduceMax (reg.data (), m);
  double sum = 0.0;
  std::size_t zeros = 0;
  for (double r : reg) {
    sum += std::ldexp (1.0, -static_cast<int> (r));
    zeros += r == 0.0;
  }
  const double md = static_cast<double> (m);
  const double estimate = 0.7213 / (1.0 + 1.079 / md) * md * md / sum;
  if (estimate <= 2.5 * md && zeros > 0) return md * std::log (md / static_cast<double> (zeros)); // linear counting
  return estimate;
}

/** \brief The Morton keys of the valid points' cells (in input order, invalid points left out), in
 *  parallel: each chunk's valid points counted, then written at their offsets (into memory that no serial
 *  pass zeroes first: 3.2 GB for 400M points). */
void
cellKeys (const char* base, std::size_t n, std::size_t stride, const GridView& v, std::size_t n_valid_local, HostVector<std::uint64_t>& keys)
{
  const std::size_t chunk = std::size_t (1) << 16, chunks = (n + chunk - 1) / chunk;
  std::vector<std::size_t> at (chunks + 1, 0);
#pragma omp parallel for schedule(static)
  for (std::int64_t c = 0; c < static_cast<std::int64_t> (chunks); ++c) {
    std::size_t count = 0;
    for (std::size_t i = static_cast<std::size_t> (c) * chunk, e = std::min (n, i + chunk); i < e; ++i) {
      const float* p = detail::pointAt (base, stride, i);
      count += finite3 (p[0], p[1], p[2]);
    }
    at[static_cast<std::size_t> (c) + 1] = count;
  }
  for (std::size_t c = 0; c < chunks; ++c) at[c + 1] += at[c];
  detail::growForWrite (keys, n_valid_local); // a second call reuses the first's pages
#pragma omp parallel for schedule(static)
  for (std::int64_t c = 0; c < static_cast<std::int64_t> (chunks); ++c) {
    std::size_t o = at[static_cast<std::size_t> (c)];
    for (std::size_t i = static_cast<std::size_t> (c) * chunk, e = std::min (n, i + chunk); i < e; ++i) {
      const float* p = detail::pointAt (base, stride, i);
      if (finite3 (p[0], p[1], p[2])) keys[o++] = v.pointKey (p[0], p[1], p[2]);
    }
  }
}

/** \brief The tight box of the valid points over every rank (bmin, bmax; unset without any) and their
 *  count; n_local: this rank's valid points. */
std::uint64_t
globalBox (const char* base, std::size_t n, std::size_t stride, Communicator& comm, float bmin[3], float bmax[3], std::size_t& n_local)
{
  detail::hostBoundingBox (base, n, stride, bmin, bmax, n_local);
  double lo[3], hi[3];
  for (int a = 0; a < 3; ++a) {
    lo[a] = n_local ? bmin[a] : INFINITY;
    hi[a] = n_local ? bmax[a] : -INFINITY;
  }
  comm.allreduceMin (lo, 3);
  comm.allreduceMax (hi, 3);
  std::uint64_t n_valid = n_local;
  comm.allreduceSum (&n_valid, 1);
  if (n_valid)
    for (int a = 0; a < 3; ++a) {
      bmin[a] = static_cast<float> (lo[a]);
      bmax[a] = static_cast<float> (hi[a]);
    }
  return n_valid;
}

/** \brief One cut still being searched: its target count, the key interval it lies in (2^bits keys from
 *  start) and the points below that interval. */
struct PendingCut
{
  int j;
  std::uint64_t target;
  std::uint64_t start;
  int bits;
  std::uint64_t before;
};

/** \brief The cut keys for parts of equal count, from histograms of the keys refined where a cut falls
 *  (4,096 buckets a round, one collective sum a round). A cut lands on a bucket edge once its bucket holds
 *  at most `tolerance` points or a single key, at the edge nearer its target. */
std::vector<std::uint64_t>
cutKeys (const HostVector<std::uint64_t>& keys, int key_bits, std::uint64_t n_valid, int parts, Communicator& comm)
{
  constexpr int kBucketBits = 12;
  std::vector<std::uint64_t> first (static_cast<std::size_t> (parts) + 1, 0);
  first.back () = std::numeric_limits<std::uint64_t>::max ();
  const std::uint64_t tolerance = std::max<std::uint64_t> (1, n_valid / static_cast<std::uint64_t> (parts) / 256);
  std::vector<PendingCut> pending;
  for (int j = 1; j < parts; ++j)
    pending.push_back ({j, static_cast<std::uint64_t> (static_cast<double> (n_valid) * j / parts), 0, key_bits, 0});
  while (!pending.empty ()) {
    const int bits = pending.front ().bits; // every pending cut is at the same depth
    const int b = std::min (bits, kBucketBits);
    const int shift = bits - b;
    std::vector<std::uint64_t> starts;
    for (const PendingCut& c : pending)
      if (starts.empty () || starts.back () != c.start) starts.push_back (c.start);
    const std::size_t buckets = std::size_t (1) << b;
    std::vector<std::uint64_t> hist (starts.size () * buckets, 0);
    const std::uint64_t span = bits >= 64 ? 0 : (std::uint64_t (1) << bits); // 0: the whole key space
#pragma omp parallel
    {
      std::vector<std::uint64_t> mine (hist.size (), 0);
#pragma omp for nowait schedule(static)
      for (std::int64_t i = 0; i < static_cast<std::int64_t> (keys.size ()); ++i) {
        const std::uint64_t key = keys[static_cast<std::size_t> (i)];
        const auto it = std::upper_bound (starts.begin (), starts.end (), key);
        if (it == starts.begin ()) continue;
        const std::size_t s = static_cast<std::size_t> (it - starts.begin ()) - 1;
        const std::uint64_t off = key - starts[s];
        if (span != 0 && off >= span) continue;
        ++mine[s * buckets + static_cast<std::size_t> (off >> shift)];
      }
#pragma omp critical
      for (std::size_t j = 0; j < hist.size (); ++j) hist[j] += mine[j];
    }
    comm.allreduceSum (hist.data (), hist.size ());
    std::vector<PendingCut> next;
    for (const PendingCut& c : pending) {
      const std::size_t s = static_cast<std::size_t> (std::lower_bound (starts.begin (), starts.end (), c.start) - starts.begin ());
      const std::uint64_t* h = hist.data () + s * buckets;
      std::uint64_t below = c.before;
      std::size_t u = 0;
      while (u + 1 < buckets && below + h[u] < c.target) below += h[u++];
      const std::uint64_t lo = c.start + (static_cast<std::uint64_t> (u) << shift);
      if (h[u] <= tolerance || shift == 0) {
        const std::uint64_t hi = lo + (std::uint64_t (1) << shift);
        first[static_cast<std::size_t> (c.j)] = (c.target - below) * 2 <= h[u] ? lo : hi;
      } else {
        next.push_back ({c.j, c.target, lo, shift, below});
      }
    }
    pending.swap (next);
  }
  for (std::size_t j = 1; j < first.size (); ++j) first[j] = std::max (first[j], first[j - 1]);
  return first;
}

} // namespace

GridParams
globalGridParams (const float* xyz, std::size_t n, std::size_t stride, double points_per_cell, Communicator& comm)
{
  if (stride < 3 * sizeof (float) || stride % sizeof (float) != 0)
    throw InvalidArgument ("pcl_multigpu: point stride must be a multiple of 4 bytes and at least 12, got " + std::to_string (stride));
  const char* base = reinterpret_cast<const char*> (xyz);
  float bmin[3], bmax[3];
  std::size_t n_local = 0;
  const std::uint64_t n_valid = globalBox (base, n, stride, comm, bmin, bmax, n_local);
  if (n_valid == 0) {
    const float zero[3] = {0.f, 0.f, 0.f};
    return makeGridParams (zero, zero, 0, points_per_cell, 0.0);
  }
  GridParams params = makeGridParams (bmin, bmax, static_cast<std::size_t> (n_valid), points_per_cell, 0.0);
  const int R = comm.size ();
  HostVector<std::uint64_t> keys;
  for (int pass = 0; pass < 2; ++pass) {
    // The occupied cells over all ranks: each rank's distinct keys to the rank their hash names.
    cellKeys (base, n, stride, GridView::of (params, nullptr, nullptr, nullptr, 0, nullptr, 0), n_local, keys);
    __gnu_parallel::sort (keys.begin (), keys.end ());
    std::vector<std::vector<std::uint64_t>> send (static_cast<std::size_t> (R));
    for (std::size_t i = 0; i < keys.size (); ++i)
      if (i == 0 || keys[i] != keys[i - 1]) send[static_cast<std::size_t> (mix64 (keys[i]) % static_cast<std::uint64_t> (R))].push_back (keys[i]);
    std::vector<std::uint64_t> mine;
    for (auto& from : allToAll (comm, send)) mine.insert (mine.end (), from.begin (), from.end ());
    std::sort (mine.begin (), mine.end ());
    std::uint64_t occupied = static_cast<std::uint64_t> (std::unique (mine.begin (), mine.end ()) - mine.begin ());
    comm.allreduceSum (&occupied, 1);
    const double factor = refineFactor (params, static_cast<std::size_t> (occupied), points_per_cell);
    if (factor == 1.0) break;
    params = rescaleGrid (params, factor);
  }
  return params;
}

GridView
SpatialPartition::view () const
{
  return GridView::of (grid_, nullptr, nullptr, nullptr, 0, nullptr, 0);
}

SpatialPartition
SpatialPartition::make (const float* xyz, std::size_t n, std::size_t stride, int parts, double points_per_cell, Communicator& comm)
{
  if (parts < 1) throw InvalidArgument ("pcl_multigpu: a spatial partition needs at least one part, got " + std::to_string (parts));
  if (stride < 3 * sizeof (float) || stride % sizeof (float) != 0)
    throw InvalidArgument ("pcl_multigpu: point stride must be a multiple of 4 bytes and at least 12, got " + std::to_string (stride));
  const bool bad = n > 0 && !xyz;
  if (comm.anyRank (bad)) throw InvalidArgument ("pcl_multigpu: a rank gave a null point array to a spatial partition");
  const char* base = reinterpret_cast<const char*> (xyz);
  float bmin[3], bmax[3];
  std::size_t n_local = 0;
  const std::uint64_t n_valid = globalBox (base, n, stride, comm, bmin, bmax, n_local);

  SpatialPartition sp;
  sp.n_valid_ = n_valid;
  sp.part_sizes_.assign (static_cast<std::size_t> (parts), 0);
  sp.first_key_.assign (static_cast<std::size_t> (parts) + 1, 0);
  sp.first_key_.back () = std::numeric_limits<std::uint64_t>::max ();
  if (n_valid == 0) return sp;
  const double m = points_per_cell > 0.0 ? points_per_cell : 16.0;
  sp.grid_ = makeGridParams (bmin, bmax, static_cast<std::size_t> (n_valid), m, 0.0);
  HostVector<std::uint64_t> keys;
  cellKeys (base, n, stride, sp.view (), n_local, keys);
  // The kNN grid's surface rule (refineFactor), at most twice: occupancy from the sketch's count.
  for (int round = 0; round < 2; ++round) {
    sp.occupied_ = distinctKeys (keys, comm);
    const double f = refineFactor (sp.grid_, static_cast<std::size_t> (std::llround (std::max (1.0, sp.occupied_))), m);
    if (f == 1.0) break;
    sp.grid_ = rescaleGrid (sp.grid_, f);
    cellKeys (base, n, stride, sp.view (), n_local, keys);
  }
  sp.first_key_ = cutKeys (keys, 3 * std::max (1, mortonBitsPerAxis (sp.grid_)), n_valid, parts, comm);
#pragma omp parallel
  {
    std::vector<std::uint64_t> mine (sp.part_sizes_.size (), 0);
#pragma omp for nowait schedule(static)
    for (std::int64_t i = 0; i < static_cast<std::int64_t> (keys.size ()); ++i) ++mine[static_cast<std::size_t> (sp.ownerOfKey (keys[static_cast<std::size_t> (i)]))];
#pragma omp critical
    for (std::size_t p = 0; p < mine.size (); ++p) sp.part_sizes_[p] += mine[p];
  }
  comm.allreduceSum (sp.part_sizes_.data (), sp.part_sizes_.size ());
  return sp;
}

int
SpatialPartition::ownerOfKey (std::uint64_t key) const
{
  const auto it = std::upper_bound (first_key_.begin (), first_key_.end () - 1, key);
  const int p = static_cast<int> (it - first_key_.begin ()) - 1;
  return std::max (0, std::min (p, parts () - 1));
}

int
SpatialPartition::ownerOfPoint (float x, float y, float z) const
{
  return ownerOfKey (view ().pointKey (x, y, z));
}

int
SpatialPartition::haloParts (float x, float y, float z, int* out) const
{
  if (parts () == 1) return 0;
  const GridView v = view ();
  const std::uint32_t c[3] = {v.pointCell (x, 0), v.pointCell (y, 1), v.pointCell (z, 2)};
  std::uint32_t c0[3], c1[3];
  for (int a = 0; a < 3; ++a) {
    c0[a] = c[a] > 0 ? c[a] - 1 : 0;
    c1[a] = c[a] + 1 < static_cast<std::uint32_t> (grid_.dims[a]) ? c[a] + 1 : c[a];
  }
  const int own = ownerOfKey (mortonEncode (c[0], c[1], c[2]));
  // A Morton key grows with each coordinate, so the 27 keys lie between the block's two corners' keys:
  // when one partition owns both, it owns them all (the case of every point away from a cut).
  if (ownerOfKey (mortonEncode (c0[0], c0[1], c0[2])) == own && ownerOfKey (mortonEncode (c1[0], c1[1], c1[2])) == own) return 0;
  int count = 0;
  for (std::uint32_t zz = c0[2]; zz <= c1[2]; ++zz)
    for (std::uint32_t yy = c0[1]; yy <= c1[1]; ++yy)
      for (std::uint32_t xx = c0[0]; xx <= c1[0]; ++xx) {
        const int p = ownerOfKey (mortonEncode (xx, yy, zz));
        if (p == own || std::find (out, out + count, p) != out + count) continue;
        out[count++] = p;
      }
  std::sort (out, out + count);
  return count;
}

bool
SpatialPartition::complete (const float q[3], float bound2) const
{
  if (parts () == 1 || n_valid_ == 0) return true;
  const GridView v = view ();
  std::int32_t c[3];
  for (int a = 0; a < 3; ++a) c[a] = static_cast<std::int32_t> (v.pointCell (q[a], a));
  const int own = ownerOfKey (mortonEncode (static_cast<std::uint32_t> (c[0]), static_cast<std::uint32_t> (c[1]), static_cast<std::uint32_t> (c[2])));
  for (int r = 1; r <= kMaxCoveredReach; ++r) {
    if (r > 1) { // the block of radius r - 1, clipped to the grid, all the owner's?
      std::uint32_t lo[3], hi[3];
      for (int a = 0; a < 3; ++a) {
        lo[a] = static_cast<std::uint32_t> (std::max (0, c[a] - (r - 1)));
        hi[a] = static_cast<std::uint32_t> (std::min (grid_.dims[a] - 1, c[a] + (r - 1)));
      }
      if (ownerOfKey (mortonEncode (lo[0], lo[1], lo[2])) != own || ownerOfKey (mortonEncode (hi[0], hi[1], hi[2])) != own) return false;
    }
    std::int32_t c0[3], c1[3];
    for (int a = 0; a < 3; ++a) {
      c0[a] = c[a] - r;
      c1[a] = c[a] + r;
    }
    bool exhausted = false;
    if (bound2 < v.outsideLowerBound2 (q, c0, c1, exhausted)) return true;
    if (exhausted) return true; // nothing lies outside the block
  }
  return false;
}

} // namespace multigpu
} // namespace pcl
