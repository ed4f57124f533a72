#include "pcl_multigpu/geodesic/geodesic_path.h"

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <string>
#include <thread>

#include "pcl_multigpu/knn/knn_index.h"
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
 *  at h: half the points to query; the chord of 2h on a surface of radius R is short of its arc by
 *  (2h)^2 / 24 R^2 of it (2e-6 on the 1M-point unit sphere). */
constexpr double kSpacing = 2.0;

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
                                        const float* normals, std::size_t normal_stride)
{
  xyz_.resize (3 * n);
  const char* base = reinterpret_cast<const char*> (xyz);
  for (std::size_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) xyz_[3 * i + a] = reinterpret_cast<const float*> (base + i * stride)[a];
  graph_ = std::make_shared<const GeodesicGraph> (gabrielGraph (pool, xyz_.data (), n, 12, k, alpha));
  search_.reset (new GeodesicSearch (pool, graph_, xyz_.data ()));
  h_ = meanEdgeLength (*graph_);
  grid_.build (xyz_.data (), n, 12, kProjectK); // cells sized for the refinement's queries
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
  KnnIndex index (pool);
  index.build (xyz_.data (), n, 12, kNormalK);
  std::vector<float> out4;
  const float vp[3] = {0.f, 0.f, 0.f};
  index.normals (xyz_.data (), n, 12, kNormalK, INFINITY, vp, out4);
  for (std::size_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) normals_[3 * i + a] = out4[4 * i + a];
}

std::int32_t
GeodesicPathSolver::nearest (float x, float y, float z) const
{
  std::uint64_t scratch;
  std::int32_t idx = -1;
  float d2;
  return grid_.knn (x, y, z, 1, INFINITY, &scratch, &idx, &d2) > 0 ? idx : -1;
}

void
GeodesicPathSolver::resample (std::vector<double>& p, double h, std::vector<double>* nrm) const
{
  const std::size_t m = p.size () / 3;
  if (m < 2 || !(h > 0)) return;
  std::vector<double> cum (m, 0.0);
  for (std::size_t i = 1; i < m; ++i) {
    const double dx = p[3 * i] - p[3 * i - 3], dy = p[3 * i + 1] - p[3 * i - 2], dz = p[3 * i + 2] - p[3 * i - 1];
    cum[i] = cum[i - 1] + std::sqrt (dx * dx + dy * dy + dz * dz);
  }
  const double L = cum.back ();
  const std::size_t segs = std::max<std::size_t> (2, static_cast<std::size_t> (std::ceil (L / h)));
  std::vector<double> q (3 * (segs + 1)), qn (nrm ? 3 * (segs + 1) : 0);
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
GeodesicPathSolver::blendNormals (const std::int32_t* idx, const float* d2, int count, double* out) const
{
  double acc[3] = {0, 0, 0}, ref[3] = {0, 0, 0};
  bool have_ref = false;
  for (int e = 0; e < count; ++e) {
    const float* nn = &normals_[3 * static_cast<std::size_t> (idx[e])];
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

/** \brief Neighbour lists kept from one iteration of the refinement to the next (the path's points move
 *  little once it has settled): point i's last query point and its kCacheK nearest, (squared distance,
 *  index) keys ascending. A later query q near a kept point c takes its k <= kCacheK nearest from the
 *  kept list when that is provably the answer: every point not in the list is at least r (the list's
 *  last distance from c) from c, so at least r - |q - c| from q; when the k-th nearest of q within the
 *  list is closer than that (with a margin for float rounding), no outside point can be among the k.
 *  The distances are computed as the grid's query computes them, so the lists are the query's, bit for
 *  bit. Otherwise a fresh query (of kCacheK) refills the entry. */
struct GeodesicPathSolver::NeighbourCache
{
  static constexpr int kCacheK = 64;
  std::vector<double> at;         ///< 3 a point: where its list was taken
  std::vector<std::uint64_t> key; ///< kCacheK a point
  std::vector<float> xyz;         ///< their coordinates, 3 kCacheK a point (read in place of the cloud's, scattered in memory)
  std::vector<int> count;         ///< entries of each list (< kCacheK only near a small cloud)
};

int
GeodesicPathSolver::neighbours (NeighbourCache* cache, std::size_t i, const double q[3], int k, std::int32_t* idx, float* d2) const
{
  const float x = static_cast<float> (q[0]), y = static_cast<float> (q[1]), z = static_cast<float> (q[2]);
  if (!cache) {
    std::uint64_t scratch[NeighbourCache::kCacheK];
    return grid_.knn (x, y, z, k, INFINITY, scratch, idx, d2);
  }
  constexpr int K = NeighbourCache::kCacheK;
  // keepNeighbours() laid the cache out for this path: entry i is point i's.
  if (cache->count[i] == K) {
    const double* at = &cache->at[3 * i];
    const double dx = q[0] - at[0], dy = q[1] - at[1], dz = q[2] - at[2];
    const double shift = std::sqrt (dx * dx + dy * dy + dz * dz);
    const std::uint64_t* list = &cache->key[i * K];
    const float* pts = &cache->xyz[3 * i * K];
    const double r = std::sqrt (static_cast<double> (bitsFloat (static_cast<std::uint32_t> (list[K - 1] >> 32))));
    std::uint64_t keys[K];
    for (int e = 0; e < K; ++e) {
      const std::int32_t id = static_cast<std::int32_t> (static_cast<std::uint32_t> (list[e]));
      const float* s = pts + 3 * e;
      keys[e] = KnnList::pack (squaredDistance (x, y, z, s[0], s[1], s[2]), id);
    }
    for (int e = 1; e < K; ++e) { // insertion sort: the kept order (from the nearby point) is nearly the new one
      const std::uint64_t v = keys[e];
      int f = e;
      for (; f > 0 && keys[f - 1] > v; --f) keys[f] = keys[f - 1];
      keys[f] = v;
    }
    const double rk = std::sqrt (static_cast<double> (bitsFloat (static_cast<std::uint32_t> (keys[k - 1] >> 32))));
    if (rk < (r - shift) * (1 - 1e-5)) {
      for (int e = 0; e < k; ++e) {
        idx[e] = static_cast<std::int32_t> (static_cast<std::uint32_t> (keys[e]));
        d2[e] = bitsFloat (static_cast<std::uint32_t> (keys[e] >> 32));
      }
      return k;
    }
  }
  std::uint64_t scratch[K];
  std::int32_t fi[K];
  float fd[K];
  const int c = grid_.knn (x, y, z, K, INFINITY, scratch, fi, fd);
  for (int e = 0; e < c; ++e) { // this point's entry refilled
    cache->key[i * K + static_cast<std::size_t> (e)] = KnnList::pack (fd[e], fi[e]);
    for (int a = 0; a < 3; ++a) cache->xyz[3 * (i * K + static_cast<std::size_t> (e)) + a] = xyz_[3 * static_cast<std::size_t> (fi[e]) + a];
  }
  cache->count[i] = c;
  for (int a = 0; a < 3; ++a) cache->at[3 * i + a] = q[a];
  const int out = std::min (c, k);
  std::copy (fi, fi + out, idx);
  std::copy (fd, fd + out, d2);
  return out;
}

void
GeodesicPathSolver::keepNeighbours (NeighbourCache* cache, std::size_t m) const
{
  // Lists of a path of another length (resampled to another count) are still valid bounds for nearby
  // points: point i gets the kept list at the same arc fraction (neighbours() certifies or refills it).
  if (!cache || cache->count.size () == m) return;
  NeighbourCache fresh;
  fresh.at.resize (3 * m);
  fresh.key.resize (m * NeighbourCache::kCacheK);
  fresh.xyz.resize (3 * m * NeighbourCache::kCacheK);
  fresh.count.assign (m, 0);
  const std::size_t kept = cache->count.size ();
  for (std::size_t i = 0; i < m && kept > 0; ++i) {
    const std::size_t j = m <= 1 ? 0 : std::min (kept - 1, static_cast<std::size_t> (std::llround (static_cast<double> (i) * static_cast<double> (kept - 1) / static_cast<double> (m - 1))));
    fresh.count[i] = cache->count[j];
    for (int a = 0; a < 3; ++a) fresh.at[3 * i + a] = cache->at[3 * j + a];
    std::copy (cache->key.begin () + static_cast<std::ptrdiff_t> (j * NeighbourCache::kCacheK),
               cache->key.begin () + static_cast<std::ptrdiff_t> ((j + 1) * NeighbourCache::kCacheK), fresh.key.begin () + static_cast<std::ptrdiff_t> (i * NeighbourCache::kCacheK));
    std::copy (cache->xyz.begin () + static_cast<std::ptrdiff_t> (3 * j * NeighbourCache::kCacheK),
               cache->xyz.begin () + static_cast<std::ptrdiff_t> (3 * (j + 1) * NeighbourCache::kCacheK), fresh.xyz.begin () + static_cast<std::ptrdiff_t> (3 * i * NeighbourCache::kCacheK));
  }
  *cache = std::move (fresh);
}

void
GeodesicPathSolver::normalsAt (const std::vector<double>& p, std::vector<double>& n, NeighbourCache* cache) const
{
  const std::size_t m = p.size () / 3;
  keepNeighbours (cache, m);
  n.assign (3 * m, 0.0);
  std::int32_t idx[kNormalK];
  float d2[kNormalK];
  for (std::size_t i = 0; i < m; ++i) {
    const int c = neighbours (cache, i, &p[3 * i], kNormalK, idx, d2);
    blendNormals (idx, d2, c, &n[3 * i]);
  }
}

void
GeodesicPathSolver::normalsAndProject (std::vector<double>& p, std::vector<double>& n, NeighbourCache* cache) const
{
  const std::size_t m = p.size () / 3;
  keepNeighbours (cache, m);
  n.assign (3 * m, 0.0);
  std::int32_t idx[kProjectK];
  float d2[kProjectK];
  const double h = h_;
  for (std::size_t i = 0; i < m; ++i) {
    const int c = neighbours (cache, i, &p[3 * i], kProjectK, idx, d2);
    // The normal from the nearest kNormalK (the list is sorted), as normalsAt; then the projection
    // (Equation 8) along it, from all kProjectK.
    double* ni = &n[3 * i];
    if (!blendNormals (idx, d2, std::min (c, kNormalK), ni)) continue;
    if (i == 0 || i + 1 == m) continue; // endpoints stay
    double sw = 0, st = 0;
    for (int e = 0; e < c; ++e) {
      const float* s = &xyz_[3 * static_cast<std::size_t> (idx[e])];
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

GeodesicPathResult
GeodesicPathSolver::refine (const std::vector<std::int32_t>& ids, int max_iterations) const
{
  GeodesicPathResult r;
  if (ids.empty ()) return r;
  r.reachable = true;
  std::vector<double> p;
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
  std::vector<double> nrm;
  bool all_finite = true;
  for (std::int32_t id : ids) {
    const float* nn = &normals_[3 * static_cast<std::size_t> (id)];
    all_finite = all_finite && std::isfinite (nn[0]) && std::isfinite (nn[1]) && std::isfinite (nn[2]);
    nrm.insert (nrm.end (), {double (nn[0]), double (nn[1]), double (nn[2])});
  }
  if (all_finite) {
    resample (p, h_, &nrm);
  } else {
    resample (p, h_);
    normalsAt (p, nrm);
  }
  double dijkstra_max = 0.0;
  r.dijkstra_mean_curvature = curvature (p, nrm, &dijkstra_max);
  const std::vector<double> graph_points = p; // at the cloud's spacing: the fallback below
  const double h = kSpacing * h_; // the iterations' spacing
  resample (p, h, &nrm);
  double L_prev = polylineLength (p);
  NeighbourCache cache; // the iterations' neighbour lists, reused where provably unchanged
  for (int it = 0; it < max_iterations; ++it) {
    const std::size_t m = p.size () / 3;
    if (m < 3) break;
    // (1) Newton step on Q with the current normals: (sum_i K_i^T P_i K_i + eps I) x = eps x0 - boundary terms.
    const std::size_t nu = 3 * (m - 2);
    const int hb = 8;
    std::vector<std::array<double, 9>> A (nu);
    for (auto& row : A) row.fill (0.0);
    std::vector<double> b (nu, 0.0);
    auto addBlock = [&] (std::size_t u, std::size_t v, double c, const double P[3][3]) { // interior u >= v
      for (int a = 0; a < 3; ++a)
        for (int bb = 0; bb < 3; ++bb) {
          const std::size_t row = 3 * (u - 1) + a, col = 3 * (v - 1) + bb;
          if (col > row) continue;
          A[row][row - col] += c * P[a][bb];
        }
    };
    for (std::size_t i = 1; i + 1 < m; ++i) {
      double P[3][3];
      for (int a = 0; a < 3; ++a)
        for (int bb = 0; bb < 3; ++bb) P[a][bb] = (a == bb ? 1.0 : 0.0) - nrm[3 * i + a] * nrm[3 * i + bb];
      const std::size_t pts[3] = {i - 1, i, i + 1};
      const double cs[3] = {1.0, -2.0, 1.0};
      for (int x = 0; x < 3; ++x) {
        const std::size_t u = pts[x];
        if (u == 0 || u == m - 1) continue;
        for (int y = 0; y < 3; ++y) {
          const std::size_t v = pts[y];
          const double c = cs[x] * cs[y];
          if (v == 0 || v == m - 1) { // boundary: to the right-hand side
            for (int a = 0; a < 3; ++a)
              for (int bb = 0; bb < 3; ++bb) b[3 * (u - 1) + a] -= c * P[a][bb] * p[3 * v + bb];
          } else if (v <= u) {
            addBlock (u, v, c, P);
          }
        }
      }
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
    // (2) normals and (3) projection from one neighbourhood query a point, (4) one Taubin pass (lambda
    // then mu) on the interior points; the normals carried through the resampling (interpolated).
    normalsAndProject (p, nrm, reuse_neighbours_ ? &cache : nullptr);
    for (double s : {0.63, -0.64}) {
      std::vector<double> q = p;
      for (std::size_t i = 1; i + 1 < m; ++i)
        for (int a = 0; a < 3; ++a) q[3 * i + a] = (1 - s) * p[3 * i + a] + s * 0.5 * (p[3 * (i - 1) + a] + p[3 * (i + 1) + a]);
      p.swap (q);
    }
    resample (p, h, &nrm);
    r.iterations = it + 1;
    const double L = polylineLength (p);
    if (std::abs (L - L_prev) < kStableLength * L) break;
    L_prev = L;
  }
  // At the cloud's spacing again, back onto the cloud along fresh normals, then the figures.
  resample (p, h_, &nrm);
  normalsAndProject (p, nrm, reuse_neighbours_ ? &cache : nullptr);
  normalsAt (p, nrm, reuse_neighbours_ ? &cache : nullptr);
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
                           std::vector<GeodesicPathResult>& out, int max_iterations, int threads) const
{
  const std::size_t n = xyz_.size () / 3;
  end = std::min (end, pairs.size ());
  for (std::size_t i = begin; i < end; ++i)
    if (pairs[i].first < 0 || pairs[i].second < 0 || static_cast<std::size_t> (pairs[i].first) >= n || static_cast<std::size_t> (pairs[i].second) >= n)
      throw InvalidArgument ("pcl_multigpu: geodesic path endpoint out of range");
  const std::int64_t b = static_cast<std::int64_t> (begin), e = static_cast<std::int64_t> (end);
  FirstError error;
  if (search_->pool ()->allCuda ()) {
    // The graph paths by chunks on the devices (GeodesicSearch::paths: a block a search, hundreds at
    // once), on one producer thread; the refinements on the host threads as each chunk lands, overlapping
    // the next. Chunks grow from 256 (the refinements start early) to 4096 (the devices kept full).
    const std::int64_t m = e - b;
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
    return;
  }
  // Each host thread: a graph path (the host A*, or a search lane of a device; with the landmarks if any),
  // then its refinement.
  const std::size_t D = search_->pool ()->size ();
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
