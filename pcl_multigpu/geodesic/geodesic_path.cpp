#include "pcl_multigpu/geodesic/geodesic_path.h"

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <limits>
#include <string>
#include <thread>

#include <omp.h>

#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/normals/normal_estimation.h"
#include "pcl_multigpu/knn/knn_kernel.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/trace.h"

namespace pcl {
namespace multigpu {

namespace {

constexpr int kNormalK = 16;
constexpr int kProjectK = 48; ///< neighbours of the projection (Equation 8): wide enough to average noise out
/** \brief The refinement stops when an iteration changes the length by less than this fraction. The
 *  length keeps creeping down by about 1e-5 an iteration long after the path has converged in shape
 *  (measured on a 1M-point sphere: 0.25% from the great circle after 5 iterations, 0.17% after 100), far
 *  below the 0.5% asked; a stricter rule ran every long path to its 100-iteration cap. */
constexpr double kStableLength = 2e-5;
/** \brief The iterations run on the path resampled at this many mean edge lengths h, the result is given
 *  at h: a third of the points to query; the chord of 3h on a surface of radius R is short of its arc by
 *  (3h)^2 / 24 R^2 of it (1e-5 on the 1M-point unit sphere). Measured (bench/geodesic, 100 pairs, this
 *  repository's 2-core machine): 2h / 3h / 4h gave on the 1M sphere refinements of 5.9 / 3.6-4.3 / 4.2 ms
 *  a path, length errors 0.173 / 0.147 / 0.128%, mean curvature 0.395 / 0.446 / 0.468; on the 300k
 *  sphere 0.098 / 0.076 / 0.060% and 0.125 / 0.123 / 0.124. 4h no longer fails to converge across
 *  building.ply's creases (a test pins that case), 3h keeps every test. */
constexpr double kSpacing = 3.0;

double
polylineLength (const std::vector<double>& p)
{
  double L = 0;
  for (std::size_t i = 3; i < p.size (); i += 3) {
    const double dx = p[i] - p[i - 3], dy = p[i + 1] - p[i - 2], dz = p[i + 2] - p[i - 1];
    L += std::sqrt (dx * dx + dy * dy + dz * dz);
  }
  return L;
}

/** \brief The v-th of 0..m-1 visited even first, then odd: each point's query independent of the
 *  others', an odd point's comes when both its neighbours' lists are fresh (NeighbourCache's two-list bound). */
std::size_t
evenThenOdd (std::size_t v, std::size_t m)
{
  const std::size_t evens = (m + 1) / 2;
  return v < evens ? 2 * v : 2 * (v - evens) + 1;
}

/** \brief Banded symmetric positive definite solve: A (n x n, half-bandwidth hb, A[i][k] = A(i, i - k))
 *  is overwritten by its Cholesky factor; b by the solution. False when not positive definite. */
bool
bandedSolve (std::vector<std::array<double, 9>>& A, std::vector<double>& b, int hb)
{
  const int n = static_cast<int> (b.size ());
  for (int i = 0; i < n; ++i) {
    for (int k = std::min (i, hb); k >= 0; --k) { // L(i, j), j = i - k
      const int j = i - k;
      double s = A[static_cast<std::size_t> (i)][static_cast<std::size_t> (k)];
      for (int m = std::max (0, i - hb); m < j; ++m) {
        if (j - m > hb) continue;
        s -= A[static_cast<std::size_t> (i)][static_cast<std::size_t> (i - m)] * A[static_cast<std::size_t> (j)][static_cast<std::size_t> (j - m)];
      }
      if (k == 0) {
        if (!(s > 0)) return false;
        A[static_cast<std::size_t> (i)][0] = std::sqrt (s);
      } else {
        A[static_cast<std::size_t> (i)][static_cast<std::size_t> (k)] = s / A[static_cast<std::size_t> (j)][0];
      }
    }
  }
  for (int i = 0; i < n; ++i) { // L y = b
    double s = b[static_cast<std::size_t> (i)];
    for (int m = std::max (0, i - hb); m < i; ++m) s -= A[static_cast<std::size_t> (i)][static_cast<std::size_t> (i - m)] * b[static_cast<std::size_t> (m)];
    b[static_cast<std::size_t> (i)] = s / A[static_cast<std::size_t> (i)][0];
  }
  for (int i = n - 1; i >= 0; --i) { // L^T x = y
    double s = b[static_cast<std::size_t> (i)];
    for (int m = i + 1; m <= std::min (n - 1, i + hb); ++m) s -= A[static_cast<std::size_t> (m)][static_cast<std::size_t> (m - i)] * b[static_cast<std::size_t> (m)];
    b[static_cast<std::size_t> (i)] = s / A[static_cast<std::size_t> (i)][0];
  }
  return true;
}

} // namespace

GeodesicPathSolver::GeodesicPathSolver (const DevicePool::Ptr& pool, const float* xyz, std::size_t n, std::size_t stride, int k, float alpha,
                                        const float* normals, std::size_t normal_stride, const GeodesicProgress& progress)
{
  xyz_.resize (3 * n);
  const char* base = reinterpret_cast<const char*> (xyz);
  for (std::size_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) xyz_[3 * i + a] = reinterpret_cast<const float*> (base + i * stride)[a];
  if (progress) progress ("graph", 0, 1);
  graph_ = std::make_shared<const GeodesicGraph> (gabrielGraph (pool, xyz_.data (), n, 12, k, alpha));
  search_.reset (new GeodesicSearch (pool, graph_, xyz_.data ()));
  h_ = meanEdgeLength (*graph_);
  grid_.build (xyz_.data (), n, 12, kProjectK); // cells sized for the refinement's queries
  if (progress) progress ("graph", 1, 1);
  normals_.resize (3 * n);
  if (normals) { // the caller's (their signs do not matter: Equation 7 aligns them), unit length made sure
    const char* nb = reinterpret_cast<const char*> (normals);
    for (std::size_t i = 0; i < n; ++i) {
      const float* v = reinterpret_cast<const float*> (nb + i * normal_stride);
      const double len = std::sqrt (double (v[0]) * v[0] + double (v[1]) * v[1] + double (v[2]) * v[2]);
      for (int a = 0; a < 3; ++a)
        normals_[3 * i + a] = len > 0 && std::isfinite (len) ? static_cast<float> (v[a] / len) : std::numeric_limits<float>::quiet_NaN ();
    }
    return;
  }
  NormalsProgress normals_progress;
  if (progress) {
    progress ("normals", 0, n);
    normals_progress = [&progress] (std::size_t done, std::size_t total) { progress ("normals", done, total); };
  }
  KnnIndex index (pool);
  index.build (xyz_.data (), n, 12, kNormalK);
  std::vector<float> out4;
  const float vp[3] = {0.f, 0.f, 0.f};
  ::pcl::multigpu::normals (index, xyz_.data (), n, 12, kNormalK, INFINITY, vp, out4, normals_progress);
  if (progress && n == 0) progress ("normals", 0, 0);
  for (std::size_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) normals_[3 * i + a] = out4[4 * i + a];
}

std::int32_t
GeodesicPathSolver::nearest (float x, float y, float z) const
{
  std::uint64_t scratch;
  std::int32_t idx = -1;
  float d2;
  return hostKnn (grid_, x, y, z, 1, INFINITY, &scratch, &idx, &d2) > 0 ? idx : -1;
}

/** \brief Neighbour lists kept from one iteration of the refinement to the next (the path's points move
 *  little once it has settled): point i's last query point c and its kCacheK nearest (ascending (squared
 *  distance, index) keys from c), with their coordinates and cloud normals (read in place of the cloud's,
 *  scattered in memory). A later query q near c takes its k <= kCacheK nearest from the kept list when
 *  that is provably the answer: every point not in the list is at least r (the list's last distance
 *  from c) from c, so at least r - |q - c| from q; when at least k of the list are closer to q than that
 *  (with a margin of 1e-5 r for float rounding; |q - c| between the float points the distances are
 *  computed from), no outside point can be among the k. The distances are computed as the grid's query
 *  computes them and sorted by the same keys, so the lists are the query's, bit for bit. Where one list
 *  falls short, two neighbouring entries' lists together may not (neighbours(), (b): the bound of two
 *  balls a spacing apart; the final resampling to the cloud's spacing h is answered so). Otherwise a
 *  fresh query (of kCacheK) refills the entry; the list at hand (the entry's, else the previous path
 *  point's) bounds that query's radius: its kCacheK points are all within their farthest distance from q.
 *  Each list keeps the order of its last answer, nearly the next one's (the sort is of few inversions). */
struct GeodesicPathSolver::NeighbourCache
{
  static constexpr int kCacheK = 64;
  struct Lists
  {
    std::vector<float> at;           ///< 3 a point: where its list was taken (the float query)
    std::vector<float> last;         ///< a point: the list's last squared distance from there
    std::vector<int> count;          ///< entries of each list (< kCacheK only near a small cloud; 0: none yet)
    std::vector<std::int32_t> id;    ///< kCacheK a point: cloud indices, in the order the list was taken
    std::vector<float> xyz;          ///< 3 kCacheK a point: their coordinates
    std::vector<float> nrm;          ///< 3 kCacheK a point: their cloud normals
    std::vector<std::uint8_t> order; ///< kCacheK a point: the slots in the order of the list's last answer

    void
    resize (std::size_t m)
    {
      const std::size_t K = kCacheK;
      at.resize (3 * m);
      last.resize (m);
      count.assign (m, 0);
      id.resize (m * K);
      xyz.resize (3 * m * K);
      nrm.resize (3 * m * K);
      order.resize (m * K);
    }
  };
  Lists lists; ///< entry i: point i of the path (keepNeighbours)
  Lists spare; ///< keepNeighbours' other buffer
};

/** \brief The refinement's buffers, one set a host thread, kept from path to path: the iterations
 *  allocate nothing once they have grown. */
struct GeodesicPathSolver::Workspace
{
  NeighbourCache cache;
  std::vector<double> p, nrm, graph_points, taubin, resampled, resampled_normals, cum, b;
  std::vector<std::array<double, 9>> A, P;
};

void
GeodesicPathSolver::resample (std::vector<double>& p, double h, std::vector<double>* nrm, Workspace& ws) const
{
  const std::size_t m = p.size () / 3;
  if (m < 2 || !(h > 0)) return;
  std::vector<double>& cum = ws.cum;
  cum.assign (m, 0.0);
  for (std::size_t i = 1; i < m; ++i) {
    const double dx = p[3 * i] - p[3 * i - 3], dy = p[3 * i + 1] - p[3 * i - 2], dz = p[3 * i + 2] - p[3 * i - 1];
    cum[i] = cum[i - 1] + std::sqrt (dx * dx + dy * dy + dz * dz);
  }
  const double L = cum.back ();
  const std::size_t segs = std::max<std::size_t> (2, static_cast<std::size_t> (std::ceil (L / h)));
  std::vector<double>& q = ws.resampled;
  std::vector<double>& qn = ws.resampled_normals;
  q.resize (3 * (segs + 1)); // every entry written below
  qn.resize (nrm ? 3 * (segs + 1) : 0);
  if (nrm) // consecutive normals' signs aligned first: interpolation must not cancel them
    for (std::size_t i = 1; i < m; ++i) {
      double* a = &(*nrm)[3 * i];
      const double* b = &(*nrm)[3 * i - 3];
      if (a[0] * b[0] + a[1] * b[1] + a[2] * b[2] < 0)
        for (int c = 0; c < 3; ++c) a[c] = -a[c];
    }
  std::size_t j = 0;
  for (std::size_t s = 0; s <= segs; ++s) {
    const double t = L * static_cast<double> (s) / static_cast<double> (segs);
    while (j + 2 < m && cum[j + 1] < t) ++j;
    const double seg = cum[j + 1] - cum[j], u = seg > 0 ? std::min (1.0, std::max (0.0, (t - cum[j]) / seg)) : 0.0;
    for (int a = 0; a < 3; ++a) q[3 * s + a] = (1 - u) * p[3 * j + a] + u * p[3 * (j + 1) + a];
    if (nrm) {
      double len = 0;
      for (int a = 0; a < 3; ++a) {
        qn[3 * s + a] = (1 - u) * (*nrm)[3 * j + a] + u * (*nrm)[3 * (j + 1) + a];
        len += qn[3 * s + a] * qn[3 * s + a];
      }
      len = std::sqrt (len);
      for (int a = 0; a < 3; ++a) qn[3 * s + a] = len > 0 ? qn[3 * s + a] / len : 0.0;
    }
  }
  for (int a = 0; a < 3; ++a) { // endpoints exactly kept
    q[a] = p[a];
    q[3 * segs + a] = p[3 * (m - 1) + a];
  }
  p.swap (q);
  if (nrm) nrm->swap (qn);
}

bool
GeodesicPathSolver::blendNormals (const float* nrm, const float* d2, int count, double* out) const
{
  double acc[3] = {0, 0, 0}, ref[3] = {0, 0, 0};
  bool have_ref = false;
  for (int e = 0; e < count; ++e) {
    const float* nn = nrm + 3 * e;
    if (!std::isfinite (nn[0])) continue;
    if (!have_ref) {
      for (int a = 0; a < 3; ++a) ref[a] = nn[a];
      have_ref = true;
    }
    const double s = (nn[0] * ref[0] + nn[1] * ref[1] + nn[2] * ref[2]) < 0 ? -1.0 : 1.0;
    const double w = std::exp (-std::sqrt (double (d2[e])) / h_);
    for (int a = 0; a < 3; ++a) acc[a] += w * s * nn[a];
  }
  const double len = std::sqrt (acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2]);
  if (!(len > 0)) return false;
  for (int a = 0; a < 3; ++a) out[a] = acc[a] / len;
  return true;
}

namespace {

/** \brief One query of the refinement's neighbour cache (GeodesicPathSolver::NeighbourCache's lists, K
 *  entries each) at the float point (x, y, z): the k nearest cloud points, written to idx / d2 / pts /
 *  nrm, from one list or two where provably the same as a grid query (fromOwnList, fromTwoLists). */
template <typename Lists, int K>
class CacheQuery
{
public:
  CacheQuery (Lists& L, float x, float y, float z, int k, std::int32_t* idx, float* d2, float* pts, float* nrm)
  : L_ (L), x_ (x), y_ (y), z_ (z), k_ (k), idx_ (idx), d2_ (d2), pts_ (pts), nrm_ (nrm)
  {}

  /** \brief The squared distances from q to the K points of list j (as the grid's query computes them),
   *  and their largest. */
  float
  distances (std::size_t j, float* d) const
  {
    const float* s = &L_.xyz[3 * j * K];
    float dmax = 0.f;
    for (int e = 0; e < K; ++e) {
      d[e] = squaredDistance (x_, y_, z_, s[3 * e], s[3 * e + 1], s[3 * e + 2]);
      dmax = std::max (dmax, d[e]);
    }
    return dmax;
  }

  /** \brief (a) Entry i's own list (full): outside points are at least r - |q - c| from q. True when it
   *  answered; cap2 (the refill's bound) set from the list either way. */
  bool
  fromOwnList (std::size_t i, float& cap2)
  {
    float d[K];
    cap2 = distances (i, d);
    const float* at = &L_.at[3 * i];
    const double dx = double (x_) - at[0], dy = double (y_) - at[1], dz = double (z_) - at[2];
    const double r = std::sqrt (static_cast<double> (L_.last[i]));
    const double t = r - std::sqrt (dx * dx + dy * dy + dz * dz) - 1e-5 * r;
    if (!(t > 0)) return false;
    const double t2 = t * t;
    std::uint8_t* order = &L_.order[i * K];
    std::uint64_t keys[K];
    std::uint8_t rest[K];
    int c = 0, o = 0;
    for (int j = 0; j < K; ++j) { // the candidates, in the order of the last answer
      const int e = order[j];
      const bool in = double (d[e]) < t2;
      keys[c] = key (d[e], static_cast<std::uint32_t> (e));
      rest[o] = static_cast<std::uint8_t> (e);
      c += in ? 1 : 0;
      o += in ? 0 : 1;
    }
    if (c < k_) return false;
    // Certified: the k nearest are among the candidates.
    const std::int32_t* ids = &L_.id[i * K];
    const float* s = &L_.xyz[3 * i * K];
    const float* sn = &L_.nrm[3 * i * K];
    sortRun (keys, c);
    answer (keys, c, [&] (std::uint32_t e) { return ids[e]; }, [&] (std::uint32_t e) { return s + 3 * e; },
            [&] (std::uint32_t e) { return sn + 3 * e; });
    for (int e = 0; e < c; ++e) order[e] = static_cast<std::uint8_t> (keys[e] & 0xffu);
    std::copy (rest, rest + o, order + c);
    return true;
  }

  /** \brief (b) Two lists, of centres c1, c2 (among entries i - 1, i, i + 1): a point outside both is at
   *  distance >= r1 from c1 and >= r2 from c2, so from q' = (1 - t) c1 + t c2 at least
   *  sqrt((1 - t) r1^2 + t r2^2 - t (1 - t) |c2 - c1|^2) (the identity |s - q'|^2 = (1 - t) |s - c1|^2 +
   *  t |s - c2|^2 - t (1 - t) |c2 - c1|^2), and from q that less |q - q'|. Between two lists a spacing
   *  apart that bound is near the lists' radius, where one list alone gives it less the whole shift.
   *  True when it answered; cap2 lowered by the lists it read. */
  bool
  fromTwoLists (std::size_t i, float& cap2)
  {
    std::size_t a = 0, b = 0;
    const double best = bestPair (i, a, b);
    if (!(best > 0)) return false;
    const double t2 = best * best;
    float da[K], db[K];
    cap2 = std::min (cap2, distances (a, da));
    cap2 = std::min (cap2, distances (b, db));
    std::uint64_t keys[2 * K];
    int c = 0;
    const std::uint8_t* oa = &L_.order[a * K];
    for (int j = 0; j < K; ++j) {
      const int e = oa[j];
      keys[c] = key (da[e], static_cast<std::uint32_t> (e));
      c += double (da[e]) < t2 ? 1 : 0;
    }
    // List b's points not in list a (list a: exactly the K smallest keys from c1, so membership is a key
    // from c1 at most its last).
    const float* c1 = &L_.at[3 * a];
    const float* sb = &L_.xyz[3 * b * K];
    const std::int32_t* ib = &L_.id[b * K];
    const std::uint64_t last_a = key (L_.last[a], static_cast<std::uint32_t> (L_.id[a * K + K - 1]));
    const std::uint8_t* ob = &L_.order[b * K];
    const int ca = c;
    for (int j = 0; j < K; ++j) {
      const int e = ob[j];
      if (!(double (db[e]) < t2)) continue;
      const float dc = squaredDistance (c1[0], c1[1], c1[2], sb[3 * e], sb[3 * e + 1], sb[3 * e + 2]);
      if (key (dc, static_cast<std::uint32_t> (ib[e])) <= last_a) continue; // in list a
      keys[c++] = key (db[e], static_cast<std::uint32_t> (K + e));
    }
    if (c < k_) return false;
    // Each list's run sorted (nearly sorted already), then merged.
    sortRun (keys, ca);
    sortRun (keys + ca, c - ca);
    std::uint64_t merged[2 * K];
    std::merge (keys, keys + ca, keys + ca, keys + c, merged);
    std::copy (merged, merged + c, keys);
    const std::int32_t* ia = &L_.id[a * K];
    const float* sa = &L_.xyz[3 * a * K];
    const float* na = &L_.nrm[3 * a * K];
    const float* nb = &L_.nrm[3 * b * K];
    answer (keys, c, [&] (std::uint32_t e) { return e < K ? ia[e] : ib[e - K]; },
            [&] (std::uint32_t e) { return e < K ? sa + 3 * e : sb + 3 * (e - K); },
            [&] (std::uint32_t e) { return e < K ? na + 3 * e : nb + 3 * (e - K); });
    return true;
  }

private:
  static std::uint64_t
  key (float d, std::uint32_t low)
  {
    return (static_cast<std::uint64_t> (floatBits (d)) << 32) | low;
  }

  /** \brief keys[0, c) ((distance, slot) keys, nearly sorted) in order, by insertion. */
  static void
  sortRun (std::uint64_t* keys, int c)
  {
    for (int e = 1; e < c; ++e) {
      const std::uint64_t v = keys[e];
      int f = e;
      for (; f > 0 && keys[f - 1] > v; --f) keys[f] = keys[f - 1];
      keys[f] = v;
    }
  }

  /** \brief The k smallest of keys[0, c) (sorted) written out, ties of distance ordered by the cloud index
   *  as the grid's keys order them (slot s: point s of idOf / xyzOf / nrmOf). */
  template <typename Id, typename Xyz, typename Nrm>
  void
  answer (std::uint64_t* keys, int c, Id&& idOf, Xyz&& xyzOf, Nrm&& nrmOf) const
  {
    bool tie = false;
    for (int e = 1; e < c; ++e) tie = tie || (keys[e] >> 32) == (keys[e - 1] >> 32);
    if (tie)
      for (int e = 1; e < c; ++e) {
        const std::uint64_t v = keys[e];
        int f = e;
        for (; f > 0 && (keys[f - 1] >> 32) == (v >> 32) && idOf (keys[f - 1] & 0xffu) > idOf (v & 0xffu); --f) keys[f] = keys[f - 1];
        keys[f] = v;
      }
    for (int e = 0; e < k_; ++e) {
      const std::uint32_t slot = static_cast<std::uint32_t> (keys[e] & 0xffu);
      idx_[e] = idOf (slot);
      d2_[e] = bitsFloat (static_cast<std::uint32_t> (keys[e] >> 32));
      const float* s = xyzOf (slot);
      const float* sn = nrmOf (slot);
      for (int a = 0; a < 3; ++a) {
        pts_[3 * e + a] = s[a];
        nrm_[3 * e + a] = sn[a];
      }
    }
  }

  /** \brief The pair of full lists among entries i - 1, i, i + 1 with the largest bound of (b), and that
   *  bound (0: none). */
  double
  bestPair (std::size_t i, std::size_t& best_a, std::size_t& best_b) const
  {
    const std::size_t m = L_.count.size ();
    double best = 0;
    const std::size_t lo = i > 0 ? i - 1 : i, hi = std::min (m - 1, i + 1);
    for (std::size_t a = lo; a <= hi; ++a)
      for (std::size_t b = a + 1; b <= hi; ++b) {
        if (L_.count[a] != K || L_.count[b] != K) continue;
        const float* c1 = &L_.at[3 * a];
        const float* c2 = &L_.at[3 * b];
        double u[3], w[3], uu = 0, uw = 0;
        for (int e = 0; e < 3; ++e) {
          u[e] = double (c2[e]) - c1[e];
          w[e] = double (e == 0 ? x_ : (e == 1 ? y_ : z_)) - c1[e];
          uu += u[e] * u[e];
          uw += u[e] * w[e];
        }
        if (!(uu > 0)) continue;
        const double t = std::min (1.0, std::max (0.0, uw / uu));
        double off = 0;
        for (int e = 0; e < 3; ++e) off += (w[e] - t * u[e]) * (w[e] - t * u[e]);
        const double r1 = static_cast<double> (L_.last[a]), r2 = static_cast<double> (L_.last[b]); // squared
        const double rho2 = (1 - t) * r1 + t * r2 - t * (1 - t) * uu;
        if (!(rho2 > 0)) continue;
        const double rho = std::sqrt (rho2) - std::sqrt (off) - 1e-5 * std::sqrt (std::max (r1, r2));
        if (rho > best) {
          best = rho;
          best_a = a;
          best_b = b;
        }
      }
    return best;
  }

  Lists& L_;
  const float x_, y_, z_;
  const int k_;
  std::int32_t* idx_;
  float* d2_;
  float* pts_;
  float* nrm_;
};

} // namespace

int
GeodesicPathSolver::neighbours (NeighbourCache* cache, std::size_t i, const double q[3], int k, std::int32_t* idx, float* d2, float* pts,
                                float* nrm) const
{
  constexpr int K = NeighbourCache::kCacheK;
  const float x = static_cast<float> (q[0]), y = static_cast<float> (q[1]), z = static_cast<float> (q[2]);
  if (!cache) {
    std::uint64_t scratch[K];
    const int c = hostKnn (grid_, x, y, z, k, INFINITY, scratch, idx, d2);
    for (int e = 0; e < c; ++e)
      for (int a = 0; a < 3; ++a) {
        pts[3 * e + a] = xyz_[3 * static_cast<std::size_t> (idx[e]) + a];
        nrm[3 * e + a] = normals_[3 * static_cast<std::size_t> (idx[e]) + a];
      }
    return c;
  }
  NeighbourCache::Lists& L = cache->lists;
  CacheQuery<NeighbourCache::Lists, K> query (L, x, y, z, k, idx, d2, pts, nrm);
  float cap2 = INFINITY; // the refill's bound: some K cloud points are within it
  // (Two lists not for a point without a list yet: its neighbours' lists, two spacings apart, seldom do.)
  if (L.count[i] == K && (query.fromOwnList (i, cap2) || query.fromTwoLists (i, cap2))) return k;
  float d[K];
  if (!(cap2 < INFINITY) && i > 0 && L.count[i - 1] == K) cap2 = query.distances (i - 1, d);
  // (c) A grid query refills the entry.
  std::uint64_t scratch[K];
  std::int32_t fi[K];
  float fd[K];
  int c = 0;
  if (cap2 < INFINITY) c = hostKnn (grid_, x, y, z, K, cap2 * (1.f + 1e-4f) + std::numeric_limits<float>::min (), scratch, fi, fd);
  if (c < K) c = hostKnn (grid_, x, y, z, K, INFINITY, scratch, fi, fd); // no bound, or (never expected) short of K within it
  std::int32_t* ids = &L.id[i * K];
  float* s = &L.xyz[3 * i * K];
  float* sn = &L.nrm[3 * i * K];
  std::uint8_t* order = &L.order[i * K];
  for (int e = 0; e < c; ++e) {
    ids[e] = fi[e];
    order[e] = static_cast<std::uint8_t> (e);
    for (int a = 0; a < 3; ++a) {
      s[3 * e + a] = xyz_[3 * static_cast<std::size_t> (fi[e]) + a];
      sn[3 * e + a] = normals_[3 * static_cast<std::size_t> (fi[e]) + a];
    }
  }
  L.count[i] = c;
  L.last[i] = c > 0 ? fd[c - 1] : 0.f;
  L.at[3 * i] = x;
  L.at[3 * i + 1] = y;
  L.at[3 * i + 2] = z;
  const int out = std::min (c, k);
  std::copy (fi, fi + out, idx);
  std::copy (fd, fd + out, d2);
  std::copy (s, s + 3 * out, pts);
  std::copy (sn, sn + 3 * out, nrm);
  return out;
}

void
GeodesicPathSolver::keepNeighbours (NeighbourCache* cache, std::size_t m) const
{
  // Lists of a path of another length (resampled to another count) are still valid bounds for nearby
  // points: point i gets the kept list at the same arc fraction (neighbours() certifies or refills it).
  if (!cache || cache->lists.count.size () == m) return;
  constexpr std::size_t K = NeighbourCache::kCacheK;
  const NeighbourCache::Lists& from = cache->lists;
  NeighbourCache::Lists& to = cache->spare;
  to.resize (m);
  const std::size_t kept = from.count.size ();
  for (std::size_t i = 0; i < m && kept > 0; ++i) {
    const std::size_t j = m <= 1 ? 0 : std::min (kept - 1, static_cast<std::size_t> (std::llround (static_cast<double> (i) * static_cast<double> (kept - 1) / static_cast<double> (m - 1))));
    const int c = from.count[j];
    to.count[i] = c;
    to.last[i] = from.last[j];
    for (int a = 0; a < 3; ++a) to.at[3 * i + a] = from.at[3 * j + a];
    const std::size_t n = static_cast<std::size_t> (c);
    std::copy_n (from.id.begin () + static_cast<std::ptrdiff_t> (j * K), n, to.id.begin () + static_cast<std::ptrdiff_t> (i * K));
    std::copy_n (from.order.begin () + static_cast<std::ptrdiff_t> (j * K), n, to.order.begin () + static_cast<std::ptrdiff_t> (i * K));
    std::copy_n (from.xyz.begin () + static_cast<std::ptrdiff_t> (3 * j * K), 3 * n, to.xyz.begin () + static_cast<std::ptrdiff_t> (3 * i * K));
    std::copy_n (from.nrm.begin () + static_cast<std::ptrdiff_t> (3 * j * K), 3 * n, to.nrm.begin () + static_cast<std::ptrdiff_t> (3 * i * K));
  }
  std::swap (cache->lists, cache->spare);
}

void
GeodesicPathSolver::normalsAt (const std::vector<double>& p, std::vector<double>& n, NeighbourCache* cache) const
{
  const std::size_t m = p.size () / 3;
  keepNeighbours (cache, m);
  n.assign (3 * m, 0.0);
  std::int32_t idx[kNormalK];
  float d2[kNormalK], pts[3 * kNormalK], nn[3 * kNormalK];
  for (std::size_t v = 0; v < m; ++v) {
    const std::size_t i = evenThenOdd (v, m);
    const int c = neighbours (cache, i, &p[3 * i], kNormalK, idx, d2, pts, nn);
    blendNormals (nn, d2, c, &n[3 * i]);
  }
}

void
GeodesicPathSolver::normalsAndProject (std::vector<double>& p, std::vector<double>& n, NeighbourCache* cache) const
{
  const std::size_t m = p.size () / 3;
  keepNeighbours (cache, m);
  n.assign (3 * m, 0.0);
  std::int32_t idx[kProjectK];
  float d2[kProjectK], pts[3 * kProjectK], nn[3 * kProjectK];
  const double h = h_;
  for (std::size_t v = 0; v < m; ++v) {
    const std::size_t i = evenThenOdd (v, m);
    const int c = neighbours (cache, i, &p[3 * i], kProjectK, idx, d2, pts, nn);
    // The normal from the nearest kNormalK (the list is sorted), as normalsAt; then the projection
    // (Equation 8) along it, from all kProjectK.
    double* ni = &n[3 * i];
    if (!blendNormals (nn, d2, std::min (c, kNormalK), ni)) continue;
    if (i == 0 || i + 1 == m) continue; // endpoints stay
    double sw = 0, st = 0;
    for (int e = 0; e < c; ++e) {
      const float* s = &pts[3 * e];
      const double w = std::exp (-double (d2[e]) / (4 * h * h));
      st += w * ((s[0] - p[3 * i]) * ni[0] + (s[1] - p[3 * i + 1]) * ni[1] + (s[2] - p[3 * i + 2]) * ni[2]);
      sw += w;
    }
    if (sw > 0)
      for (int a = 0; a < 3; ++a) p[3 * i + a] += st / sw * ni[a];
  }
}

double
GeodesicPathSolver::curvature (const std::vector<double>& p, const std::vector<double>& n, double* max_out) const
{
  const std::size_t m = p.size () / 3;
  double sum = 0, mx = 0;
  for (std::size_t i = 1; i + 1 < m; ++i) {
    double k[3], dn = 0;
    for (int a = 0; a < 3; ++a) k[a] = p[3 * (i - 1) + a] - 2 * p[3 * i + a] + p[3 * (i + 1) + a];
    for (int a = 0; a < 3; ++a) dn += k[a] * n[3 * i + a];
    double t2 = 0;
    for (int a = 0; a < 3; ++a) t2 += (k[a] - dn * n[3 * i + a]) * (k[a] - dn * n[3 * i + a]);
    double l0 = 0, l1 = 0;
    for (int a = 0; a < 3; ++a) {
      l0 += (p[3 * i + a] - p[3 * (i - 1) + a]) * (p[3 * i + a] - p[3 * (i - 1) + a]);
      l1 += (p[3 * (i + 1) + a] - p[3 * i + a]) * (p[3 * (i + 1) + a] - p[3 * i + a]);
    }
    const double hseg = 0.5 * (std::sqrt (l0) + std::sqrt (l1));
    const double kg = hseg > 0 ? std::sqrt (t2) / (hseg * hseg) : 0.0;
    sum += kg;
    mx = std::max (mx, kg);
  }
  if (max_out) *max_out = mx;
  return m > 2 ? sum / static_cast<double> (m - 2) : 0.0;
}

GeodesicPathResult
GeodesicPathSolver::path (std::int32_t from, std::int32_t to, int max_iterations) const
{
  const std::size_t n = xyz_.size () / 3;
  if (from < 0 || to < 0 || static_cast<std::size_t> (from) >= n || static_cast<std::size_t> (to) >= n)
    throw InvalidArgument ("pcl_multigpu: geodesic path endpoint out of range");
  double graph_length = 0;
  return refine (search_->path (from, to, graph_length), max_iterations);
}

namespace {

/** \brief (1) of a refinement iteration: a Newton step on Q with the current normals nrm, solved for the
 *  interior points of p (m >= 3 points) in place: (sum_i K_i^T P_i K_i + eps I) x = eps x0 - boundary terms.
 *  P, A, b: the caller's work arrays. */
void
newtonStep (std::vector<double>& p, const std::vector<double>& nrm, std::vector<std::array<double, 9>>& P,
            std::vector<std::array<double, 9>>& A, std::vector<double>& b)
{
  const std::size_t m = p.size () / 3;
  // K_i takes p_{i-1} - 2 p_i + p_{i+1}: block (u, v) of the sum gathers c_x c_y P_i over the interior i
  // with u, v in {i - 1, i, i + 1} (c = 1, -2, 1), added in the order of i (the sums' rounding fixed).
  const std::size_t nu = 3 * (m - 2);
  const int hb = 8;
  P.resize (m);
  for (std::size_t i = 1; i + 1 < m; ++i)
    for (int a = 0; a < 3; ++a)
      for (int bb = 0; bb < 3; ++bb) P[i][3 * a + bb] = (a == bb ? 1.0 : 0.0) - nrm[3 * i + a] * nrm[3 * i + bb];
  A.resize (nu);
  for (std::size_t u = 1; u + 1 < m; ++u) { // block row u (interior): A[row][row - col]
    for (int a = 0; a < 3; ++a) {
      std::array<double, 9>& row = A[3 * (u - 1) + static_cast<std::size_t> (a)];
      row.fill (0.0);
      for (int bb = 0; bb <= a; ++bb) { // (u, u): i = u - 1, u, u + 1
        double s = 0.0;
        if (u >= 2) s += 1.0 * P[u - 1][3 * a + bb];
        s += 4.0 * P[u][3 * a + bb];
        if (u + 2 < m) s += 1.0 * P[u + 1][3 * a + bb];
        row[static_cast<std::size_t> (a - bb)] = s;
      }
      if (u >= 2)
        for (int bb = 0; bb < 3; ++bb) { // (u, u - 1): i = u - 1, u
          double s = 0.0;
          s += -2.0 * P[u - 1][3 * a + bb];
          s += -2.0 * P[u][3 * a + bb];
          row[static_cast<std::size_t> (3 + a - bb)] = s;
        }
      if (u >= 3)
        for (int bb = 0; bb < 3; ++bb) { // (u, u - 2): i = u - 1
          double s = 0.0;
          s += 1.0 * P[u - 1][3 * a + bb];
          row[static_cast<std::size_t> (6 + a - bb)] = s;
        }
    }
  }
  b.assign (nu, 0.0);
  for (std::size_t i : {std::size_t (1), m - 2}) { // the endpoints' terms, to the right-hand side (only i = 1, m - 2 reach them)
    const std::size_t pts[3] = {i - 1, i, i + 1};
    const double cs[3] = {1.0, -2.0, 1.0};
    for (int x = 0; x < 3; ++x) {
      const std::size_t u = pts[x];
      if (u == 0 || u == m - 1) continue;
      for (int y = 0; y < 3; ++y) {
        const std::size_t v = pts[y];
        const double c = cs[x] * cs[y];
        if (v == 0 || v == m - 1)
          for (int a = 0; a < 3; ++a)
            for (int bb = 0; bb < 3; ++bb) b[3 * (u - 1) + a] -= c * P[i][3 * a + bb] * p[3 * v + bb];
      }
    }
    if (m - 2 == 1) break; // one interior point: i = 1 = m - 2, once
  }
  double diag = 0;
  for (std::size_t row = 0; row < nu; ++row) diag += A[row][0];
  const double eps = 1e-6 * diag / static_cast<double> (nu);
  for (std::size_t row = 0; row < nu; ++row) {
    A[row][0] += eps;
    b[row] += eps * p[3 + row];
  }
  if (bandedSolve (A, b, hb))
    for (std::size_t row = 0; row < nu; ++row) p[3 + row] = b[row];
}

/** \brief (4) of a refinement iteration: one Taubin pass (lambda then mu) on the interior points of p; q
 *  the caller's work array. */
void
taubinStep (std::vector<double>& p, std::vector<double>& q)
{
  const std::size_t m = p.size () / 3;
  for (double s : {0.63, -0.64}) {
    q.assign (p.begin (), p.end ());
    for (std::size_t i = 1; i + 1 < m; ++i)
      for (int a = 0; a < 3; ++a) q[3 * i + a] = (1 - s) * p[3 * i + a] + s * 0.5 * (p[3 * (i - 1) + a] + p[3 * (i + 1) + a]);
    p.swap (q);
  }
}

} // namespace

GeodesicPathResult
GeodesicPathSolver::refine (const std::vector<std::int32_t>& ids, int max_iterations) const
{
  GeodesicPathResult r;
  if (ids.empty ()) return r;
  r.reachable = true;
  thread_local Workspace ws; // kept from path to path on this thread: no allocation once grown
  std::vector<double>& p = ws.p;
  p.clear ();
  for (std::int32_t id : ids)
    for (int a = 0; a < 3; ++a) p.push_back (xyz_[3 * static_cast<std::size_t> (id) + a]);
  r.dijkstra_length = polylineLength (p);
  if (ids.size () < 2 || !(h_ > 0)) {
    r.points.assign (p.begin (), p.end ());
    r.length = r.dijkstra_length;
    return r;
  }
  // The graph path's normals: its vertices are cloud points, so their cloud normals, carried through the
  // resampling to h (a neighbourhood query a point only where a vertex has none).
  std::vector<double>& nrm = ws.nrm;
  nrm.clear ();
  bool all_finite = true;
  for (std::int32_t id : ids) {
    const float* nn = &normals_[3 * static_cast<std::size_t> (id)];
    all_finite = all_finite && std::isfinite (nn[0]) && std::isfinite (nn[1]) && std::isfinite (nn[2]);
    nrm.insert (nrm.end (), {double (nn[0]), double (nn[1]), double (nn[2])});
  }
  if (all_finite) {
    resample (p, h_, &nrm, ws);
  } else {
    resample (p, h_, nullptr, ws);
    normalsAt (p, nrm);
  }
  double dijkstra_max = 0.0;
  r.dijkstra_mean_curvature = curvature (p, nrm, &dijkstra_max);
  std::vector<double>& graph_points = ws.graph_points; // at the cloud's spacing: the fallback below
  graph_points.assign (p.begin (), p.end ());
  const double h = kSpacing * h_; // the iterations' spacing
  resample (p, h, &nrm, ws);
  double L_prev = polylineLength (p);
  // The iterations' neighbour lists, reused where provably unchanged; none kept from the last path.
  NeighbourCache* cache = reuse_neighbours_ ? &ws.cache : nullptr;
  ws.cache.lists.count.clear ();
  std::vector<std::array<double, 9>>& A = ws.A;
  std::vector<std::array<double, 9>>& P = ws.P; // I - n n^T of each point, row-major
  std::vector<double>& b = ws.b;
  for (int it = 0; it < max_iterations; ++it) {
    const std::size_t m = p.size () / 3;
    if (m < 3) break;
    newtonStep (p, nrm, P, A, b);
    // (2) normals and (3) projection from one neighbourhood query a point, (4) one Taubin pass (lambda
    // then mu) on the interior points; the normals carried through the resampling (interpolated).
    normalsAndProject (p, nrm, cache);
    taubinStep (p, ws.taubin);
    resample (p, h, &nrm, ws);
    r.iterations = it + 1;
    const double L = polylineLength (p);
    if (std::abs (L - L_prev) < kStableLength * L) break;
    L_prev = L;
  }
  // At the cloud's spacing again, back onto the cloud along fresh normals, then the figures.
  resample (p, h_, &nrm, ws);
  normalsAndProject (p, nrm, cache);
  normalsAt (p, nrm, cache);
  r.length = polylineLength (p);
  r.mean_curvature = curvature (p, nrm, &r.max_curvature);
  r.points.assign (p.begin (), p.end ());
  // A geodesic is never longer than a path on the graph between the same points: where the refinement
  // came out longer (it did not converge: across sharp creases the projection pulls the curve off the
  // edge, e.g. building.ply 0 -> 100, 8.36 against the graph's 7.84), the graph path is the answer.
  if (!(r.length <= r.dijkstra_length)) {
    r.refined = false;
    r.points.assign (graph_points.begin (), graph_points.end ());
    r.length = polylineLength (graph_points);
    r.mean_curvature = r.dijkstra_mean_curvature;
    r.max_curvature = dijkstra_max;
  }
  return r;
}

void
GeodesicPathSolver::paths (const std::vector<std::pair<std::int32_t, std::int32_t>>& pairs, std::size_t begin, std::size_t end,
                           std::vector<GeodesicPathResult>& out, int max_iterations, int threads, const GeodesicProgress& progress) const
{
  const std::size_t n = xyz_.size () / 3;
  end = std::min (end, pairs.size ());
  for (std::size_t i = begin; i < end; ++i)
    if (pairs[i].first < 0 || pairs[i].second < 0 || static_cast<std::size_t> (pairs[i].first) >= n || static_cast<std::size_t> (pairs[i].second) >= n)
      throw InvalidArgument ("pcl_multigpu: geodesic path endpoint out of range");
  const std::int64_t b = static_cast<std::int64_t> (begin), e = static_cast<std::int64_t> (end);
  const std::size_t total = end > begin ? end - begin : 0;
  if (progress) progress ("paths", 0, total);
  if (search_->pool ()->allCuda ()) pathsPipelined (pairs, b, e, out, max_iterations, threads, progress);
  else pathsPerThread (pairs, b, e, out, max_iterations, threads, progress);
  if (progress) progress ("paths", total, total);
}

namespace {

/** \brief One path of a batch of m done: counted, and the count told to progress when on the caller's
 *  thread (the team's first); what the callback throws is kept for after the loop. */
void
reportPath (const GeodesicProgress& progress, std::atomic<std::int64_t>& done, std::int64_t m, FirstError& error)
{
  const std::int64_t d = ++done;
  if (omp_get_thread_num () != 0 || d >= m) return; // the last call is paths()' own, after the loop
  try {
    progress ("paths", static_cast<std::size_t> (d), static_cast<std::size_t> (m));
  } catch (...) {
    error.capture ();
  }
}

} // namespace

/** \brief paths() on CUDA devices: the graph paths by chunks on the devices (GeodesicSearch::paths: a block
 *  a search, hundreds at once), on one producer thread; the refinements on the host threads as each chunk
 *  lands, overlapping the next. Chunks grow from 256 (the refinements start early) to 4096 (the devices
 *  kept full). */
void
GeodesicPathSolver::pathsPipelined (const std::vector<std::pair<std::int32_t, std::int32_t>>& pairs, std::int64_t b, std::int64_t e,
                                    std::vector<GeodesicPathResult>& out, int max_iterations, int threads, const GeodesicProgress& progress) const
{
  FirstError error;
  const std::int64_t m = e - b;
  std::atomic<std::int64_t> done (0); // paths refined, for the progress (reported by the caller's thread)
  std::vector<std::vector<std::int32_t>> ids (static_cast<std::size_t> (m));
  std::atomic<std::int64_t> ready (0); // pairs [b, b + ready) have their graph paths
  std::atomic<bool> failed (false);
  // PCL_MULTIGPU_TRACE: where a batch's time goes (the producer's searches, the threads' refinements
  // and their waits for the next chunk).
  using Clock = std::chrono::steady_clock;
  const bool tracing = detail::traceOn ();
  const auto t_start = Clock::now ();
  double search_ms = 0;
  std::atomic<std::int64_t> refine_us (0), wait_us (0);
  std::thread producer ([&] {
    try {
      std::vector<std::vector<std::int32_t>> chunk;
      std::vector<double> lengths;
      std::int64_t chunk_size = 256;
      for (std::int64_t c = 0; c < m; c += chunk_size, chunk_size = std::min<std::int64_t> (4096, 2 * chunk_size)) {
        const std::int64_t k = std::min (chunk_size, m - c);
        const std::vector<std::pair<std::int32_t, std::int32_t>> sub (pairs.begin () + b + c, pairs.begin () + b + c + k);
        const auto t0 = Clock::now ();
        search_->paths (sub, chunk, lengths);
        search_ms += std::chrono::duration<double, std::milli> (Clock::now () - t0).count ();
        for (std::int64_t i = 0; i < k; ++i) ids[static_cast<std::size_t> (c + i)] = std::move (chunk[static_cast<std::size_t> (i)]);
        ready.store (c + k, std::memory_order_release);
      }
    } catch (...) {
      error.capture ();
      failed.store (true);
    }
  });
#pragma omp parallel for schedule(dynamic, 1) num_threads(std::max (1, threads))
  for (std::int64_t i = 0; i < m; ++i) {
    const auto t0 = Clock::now ();
    while (ready.load (std::memory_order_acquire) <= i && !failed.load ()) std::this_thread::sleep_for (std::chrono::microseconds (200));
    if (failed.load ()) continue;
    const auto t1 = Clock::now ();
    try {
      out[static_cast<std::size_t> (b + i)] = refine (ids[static_cast<std::size_t> (i)], max_iterations);
    } catch (...) {
      error.capture ();
    }
    if (progress) reportPath (progress, done, m, error);
    if (tracing) {
      wait_us += std::chrono::duration_cast<std::chrono::microseconds> (t1 - t0).count ();
      refine_us += std::chrono::duration_cast<std::chrono::microseconds> (Clock::now () - t1).count ();
    }
  }
  producer.join ();
  if (tracing)
    detail::trace ("geodesic paths: %lld pairs in %.1f ms; graph paths (producer) %.1f ms; refinements %.1f thread-ms (%.3f ms a path, %d threads), "
                   "waiting for graph paths %.1f thread-ms",
                   static_cast<long long> (m), std::chrono::duration<double, std::milli> (Clock::now () - t_start).count (), search_ms,
                   refine_us.load () / 1000.0, m ? refine_us.load () / 1000.0 / static_cast<double> (m) : 0.0, std::max (1, threads),
                   wait_us.load () / 1000.0);
  error.rethrow ();
}

/** \brief paths() elsewhere: each host thread a graph path (the host A*, or a search lane of a device;
 *  with the landmarks if any), then its refinement. */
void
GeodesicPathSolver::pathsPerThread (const std::vector<std::pair<std::int32_t, std::int32_t>>& pairs, std::int64_t b, std::int64_t e,
                                    std::vector<GeodesicPathResult>& out, int max_iterations, int threads, const GeodesicProgress& progress) const
{
  FirstError error;
  const std::size_t D = search_->pool ()->size ();
  std::atomic<std::int64_t> done (0); // paths done, for the progress (reported by the caller's thread)
  const bool tracing = detail::traceOn ();
  std::atomic<std::int64_t> search_us (0), refine_us (0);
  const auto t_start = std::chrono::steady_clock::now ();
#pragma omp parallel for schedule(dynamic, 1) num_threads(std::max (1, threads))
  for (std::int64_t i = b; i < e; ++i) {
    try {
      const std::size_t t = static_cast<std::size_t> (i);
      double length = 0;
      const auto t0 = std::chrono::steady_clock::now ();
      const std::vector<std::int32_t> ids = search_->path (pairs[t].first, pairs[t].second, length, t % D);
      const auto t1 = std::chrono::steady_clock::now ();
      out[t] = refine (ids, max_iterations);
      if (tracing) {
        search_us += std::chrono::duration_cast<std::chrono::microseconds> (t1 - t0).count ();
        refine_us += std::chrono::duration_cast<std::chrono::microseconds> (std::chrono::steady_clock::now () - t1).count ();
      }
    } catch (...) { // no exception may leave an OpenMP loop: the first is rethrown after it
      error.capture ();
    }
    if (progress) reportPath (progress, done, e - b, error);
  }
  if (tracing)
    detail::trace ("geodesic paths: %lld pairs in %.1f ms; graph paths %.1f thread-ms, refinements %.1f thread-ms (%.3f ms a path, %d threads)",
                   static_cast<long long> (e - b), std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t_start).count (),
                   search_us.load () / 1000.0, refine_us.load () / 1000.0, e > b ? refine_us.load () / 1000.0 / static_cast<double> (e - b) : 0.0,
                   std::max (1, threads));
  error.rethrow ();
}

} // namespace multigpu
} // namespace pcl
