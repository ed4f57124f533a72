#include "pcl_multigpu/icp/icp_engine.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>

#include "pcl_multigpu/knn/knn_index_access.h"
#include "pcl_multigpu/normals/normal_estimation.h"
#include "pcl_multigpu/icp/icp_backend.h"
#include "pcl_multigpu/runtime/cuda_api.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/small_linalg.h"

namespace pcl {
namespace multigpu {

namespace {

/** \brief Eigen-decomposition of a symmetric 4x4 matrix by cyclic Jacobi rotations (a fixed sequence:
 *  deterministic); the eigenvector of the largest eigenvalue. */
void
largestEigenvector4 (double A[4][4], double v[4])
{
  double V[4][4] = {{1, 0, 0, 0}, {0, 1, 0, 0}, {0, 0, 1, 0}, {0, 0, 0, 1}};
  for (int sweep = 0; sweep < 60; ++sweep) {
    double off = 0, norm = 0;
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) (i == j ? norm : off) += A[i][j] * A[i][j];
    if (off <= 1e-30 * (norm + off) || off == 0.0) break;
    for (int p = 0; p < 3; ++p)
      for (int q = p + 1; q < 4; ++q) {
        if (A[p][q] == 0.0) continue;
        const double theta = (A[q][q] - A[p][p]) / (2 * A[p][q]);
        const double t = (theta >= 0 ? 1.0 : -1.0) / (std::abs (theta) + std::sqrt (theta * theta + 1));
        const double c = 1 / std::sqrt (t * t + 1), s = t * c;
        for (int k = 0; k < 4; ++k) { // A <- A J
          const double akp = A[k][p], akq = A[k][q];
          A[k][p] = c * akp - s * akq;
          A[k][q] = s * akp + c * akq;
        }
        for (int k = 0; k < 4; ++k) { // A <- J^T A
          const double apk = A[p][k], aqk = A[q][k];
          A[p][k] = c * apk - s * aqk;
          A[q][k] = s * apk + c * aqk;
        }
        for (int k = 0; k < 4; ++k) {
          const double vkp = V[k][p], vkq = V[k][q];
          V[k][p] = c * vkp - s * vkq;
          V[k][q] = s * vkp + c * vkq;
        }
      }
  }
  int best = 0;
  for (int i = 1; i < 4; ++i)
    if (A[i][i] > A[best][best]) best = i;
  for (int k = 0; k < 4; ++k) v[k] = V[k][best];
}

void
identity (double M[16])
{
  for (int i = 0; i < 16; ++i) M[i] = (i % 5 == 0) ? 1.0 : 0.0;
}

/** \brief Rotation matrix of the angle-axis vector w (Rodrigues). */
void
rotationOf (const double w[3], double R[9])
{
  const double th = std::sqrt (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
  if (th < 1e-300) {
    for (int i = 0; i < 9; ++i) R[i] = (i % 4 == 0) ? 1.0 : 0.0;
    return;
  }
  const double k[3] = {w[0] / th, w[1] / th, w[2] / th}, c = std::cos (th), s = std::sin (th), C = 1 - c;
  R[0] = c + k[0] * k[0] * C;
  R[1] = k[0] * k[1] * C - k[2] * s;
  R[2] = k[0] * k[2] * C + k[1] * s;
  R[3] = k[1] * k[0] * C + k[2] * s;
  R[4] = c + k[1] * k[1] * C;
  R[5] = k[1] * k[2] * C - k[0] * s;
  R[6] = k[2] * k[0] * C - k[1] * s;
  R[7] = k[2] * k[1] * C + k[0] * s;
  R[8] = c + k[2] * k[2] * C;
}

} // namespace

namespace detail {

/** \brief Rigid inverse. */
void
icpInverse (const double T[16], double I[16])
{
  for (int i = 0; i < 16; ++i) I[i] = (i % 5 == 0) ? 1.0 : 0.0;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) I[4 * i + j] = T[4 * j + i];
  for (int i = 0; i < 3; ++i) I[4 * i + 3] = -(I[4 * i] * T[3] + I[4 * i + 1] * T[7] + I[4 * i + 2] * T[11]);
}

/** \brief T in the frame recentred on c (both clouds minus c): translate(-c) T translate(c). */
void
icpToShifted (const double T[16], const double c[3], double S[16])
{
  std::memcpy (S, T, 16 * sizeof (double));
  for (int i = 0; i < 3; ++i) S[4 * i + 3] = T[4 * i + 3] + T[4 * i] * c[0] + T[4 * i + 1] * c[1] + T[4 * i + 2] * c[2] - c[i];
}

void
icpToOriginal (const double S[16], const double c[3], double T[16])
{
  std::memcpy (T, S, 16 * sizeof (double));
  for (int i = 0; i < 3; ++i) T[4 * i + 3] = S[4 * i + 3] + c[i] - (S[4 * i] * c[0] + S[4 * i + 1] * c[1] + S[4 * i + 2] * c[2]);
}

void
icpToFloat3x4 (const double M[16], float out[12])
{
  for (int i = 0; i < 12; ++i) out[i] = static_cast<float> (M[i]);
}

void
icpFinishStep (const double* sums, bool plane, const double centre[3], IcpStep& out)
{
  out.pairs = static_cast<std::size_t> (sums[0]);
  out.mse = sums[0] > 0 ? sums[1] / sums[0] : std::numeric_limits<double>::max ();
  double dS[16];
  out.solved = plane ? icpSolvePointToPlane (sums, dS) : icpSolvePointToPoint (sums, dS);
  if (out.solved) icpToOriginal (dS, centre, out.delta);
}

} // namespace detail

void
icpCompose (const double A[16], const double B[16], double C[16])
{
  double t[16];
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) {
      double s = 0;
      for (int k = 0; k < 4; ++k) s += A[4 * i + k] * B[4 * k + j];
      t[4 * i + j] = s;
    }
  std::memcpy (C, t, sizeof t);
}

bool
icpSolvePointToPoint (const double* v, double out[16])
{
  identity (out);
  const double n = v[0];
  if (n < 3) return false;
  const double qm[3] = {v[2] / n, v[3] / n, v[4] / n}, tm[3] = {v[5] / n, v[6] / n, v[7] / n};
  double S[3][3];
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b) S[a][b] = v[8 + 3 * a + b] - n * qm[a] * tm[b];
  // Horn (1987): the unit quaternion maximising sum t . R q is the top eigenvector of N.
  double N[4][4] = {{S[0][0] + S[1][1] + S[2][2], S[1][2] - S[2][1], S[2][0] - S[0][2], S[0][1] - S[1][0]},
                    {S[1][2] - S[2][1], S[0][0] - S[1][1] - S[2][2], S[0][1] + S[1][0], S[2][0] + S[0][2]},
                    {S[2][0] - S[0][2], S[0][1] + S[1][0], -S[0][0] + S[1][1] - S[2][2], S[1][2] + S[2][1]},
                    {S[0][1] - S[1][0], S[2][0] + S[0][2], S[1][2] + S[2][1], -S[0][0] - S[1][1] + S[2][2]}};
  double q[4];
  largestEigenvector4 (N, q);
  const double len = std::sqrt (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  if (!(len > 0)) return false;
  const double w = q[0] / len, x = q[1] / len, y = q[2] / len, z = q[3] / len;
  const double R[9] = {w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y),
                       2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x),
                       2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z};
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) out[4 * i + j] = R[3 * i + j];
    out[4 * i + 3] = tm[i] - (R[3 * i] * qm[0] + R[3 * i + 1] * qm[1] + R[3 * i + 2] * qm[2]);
  }
  return true;
}

bool
icpSolvePointToPlane (const double* v, double out[16])
{
  identity (out);
  if (v[0] < 6) return false;
  double A[6][6], b[6];
  int k = 2;
  for (int i = 0; i < 6; ++i)
    for (int j = i; j < 6; ++j) A[i][j] = A[j][i] = v[k++];
  for (int i = 0; i < 6; ++i) b[i] = -v[23 + i];
  double x[6];
  if (!detail::choleskySolve<6> (A, b, x)) return false; // degenerate (e.g. a plane slides along itself)
  double R[9];
  rotationOf (x, R);
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) out[4 * i + j] = R[3 * i + j];
    out[4 * i + 3] = x[3 + i];
  }
  return true;
}

IcpEngine::IcpEngine (DevicePool::Ptr pool) : pool_ (pool ? std::move (pool) : defaultDevicePool ()), target_ (pool_), source_ (pool_) {}

void
IcpEngine::setDevicePool (DevicePool::Ptr pool)
{
  pool_ = pool ? std::move (pool) : defaultDevicePool ();
  target_.setDevicePool (pool_);
  source_.setDevicePool (pool_);
  normals_on_device_.clear ();
  scratch_.clear ();
  forward_match_.release ();
  matches_.clear ();
  reverse_matches_.clear ();
  matches_valid_ = false;
  have_normals_ = false;
}

void
IcpEngine::setTarget (const float* xyz, std::size_t n, std::size_t stride, const float* normals, std::size_t normal_stride)
{
  if (stride < 3 * sizeof (float) || stride % sizeof (float)) throw InvalidArgument ("pcl_multigpu: bad stride for the ICP target");
  // The centre: the bounding box of the finite points, in double.
  double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  const char* base = reinterpret_cast<const char*> (xyz);
  for (std::size_t i = 0; i < n; ++i) {
    const float* p = reinterpret_cast<const float*> (base + i * stride);
    if (!(std::isfinite (p[0]) && std::isfinite (p[1]) && std::isfinite (p[2]))) continue;
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min (lo[a], double (p[a]));
      hi[a] = std::max (hi[a], double (p[a]));
    }
  }
  for (int a = 0; a < 3; ++a) centre_[a] = lo[a] <= hi[a] ? std::floor (0.5 * (lo[a] + hi[a])) : 0.0;
  target_shifted_.resize (3 * n);
  for (std::size_t i = 0; i < n; ++i) {
    const float* p = reinterpret_cast<const float*> (base + i * stride);
    for (int a = 0; a < 3; ++a) target_shifted_[3 * i + a] = static_cast<float> (double (p[a]) - centre_[a]);
  }
  target_.build (target_shifted_.data (), n, 12, 1);
  matches_valid_ = false; // they name points of the old target
  normals_on_device_.clear ();
  have_normals_ = false;
  target_normals_.clear ();
  if (normals) {
    const char* nb = reinterpret_cast<const char*> (normals);
    target_normals_.resize (3 * n);
    for (std::size_t i = 0; i < n; ++i) {
      const float* q = reinterpret_cast<const float*> (nb + i * normal_stride);
      for (int a = 0; a < 3; ++a) target_normals_[3 * i + a] = q[a];
    }
  }
}

void
IcpEngine::setSource (const float* xyz, std::size_t n, std::size_t stride)
{
  if (stride < 3 * sizeof (float) || stride % sizeof (float)) throw InvalidArgument ("pcl_multigpu: bad stride for the ICP source");
  std::vector<float> shifted (3 * n);
  const char* base = reinterpret_cast<const char*> (xyz);
  for (std::size_t i = 0; i < n; ++i) {
    const float* p = reinterpret_cast<const float*> (base + i * stride);
    for (int a = 0; a < 3; ++a) shifted[3 * i + a] = static_cast<float> (double (p[a]) - centre_[a]);
  }
  source_.build (shifted.data (), n, 12, 1);
  matches_valid_ = false;
}

void
IcpEngine::ensureNormals ()
{
  if (have_normals_) return;
  const std::size_t n = target_shifted_.size () / 3;
  if (target_normals_.empty ()) {
    std::vector<float> out;
    const float vp[3] = {0.f, 0.f, 0.f};
    ::pcl::multigpu::normals (target_, target_shifted_.data (), n, 12, normal_k_, INFINITY, vp, out);
    target_normals_.resize (3 * n);
    for (std::size_t i = 0; i < n; ++i)
      for (int a = 0; a < 3; ++a) target_normals_[3 * i + a] = out[4 * i + a];
  }
  normals_on_device_.clear ();
  normals_on_device_.resize (pool_->size ());
  pool_->run ([&] (std::size_t d) {
    normals_on_device_[d].reserve (pool_->device (d), target_normals_.size ());
    if (!target_normals_.empty ()) detail::KnnIndexAccess::grid (target_, d).copy (normals_on_device_[d].data (), target_normals_.data (), target_normals_.size () * sizeof (float));
  });
  have_normals_ = true;
}

IcpStep
IcpEngine::step (const double T[16], double max_distance, IcpMode mode, bool plane)
{
  IcpStep out;
  const double t0 = detail::nowMs ();
  if (std::isnan (max_distance) || max_distance < 0) throw InvalidArgument ("pcl_multigpu: the maximum correspondence distance must be >= 0");
  const std::size_t ns = source_.validSize (), nt = target_.validSize ();
  if (ns == 0 || nt == 0) return out;
  if (plane) ensureNormals ();
  double S[16], Si[16];
  detail::icpToShifted (T, centre_, S);
  detail::icpInverse (S, Si);
  IcpArgs a;
  detail::icpToFloat3x4 (S, a.T);
  detail::icpToFloat3x4 (Si, a.Ti);
  const double md2 = max_distance * max_distance;
  a.max_d2 = md2 >= std::numeric_limits<float>::max () ? INFINITY : static_cast<float> (md2);
  a.cap2 = std::isinf (a.max_d2) ? INFINITY : std::nextafter (a.max_d2, INFINITY);
  a.mode = mode;
  a.plane = plane;
  const std::size_t unit = kIcpBlock * kIcpUnit;
  const std::vector<Range> fu = pool_->split (detail::icpUnits (ns));
  const std::vector<Range> tu = pool_->split (mode == kIcpBidirectional ? detail::icpUnits (nt) : 0);
  const std::size_t D = pool_->size ();
  std::vector<std::vector<double>> sums (D);
  if (scratch_.size () != D) scratch_.resize (D);
  std::vector<std::size_t> fwd_units (D);
  if (reuse_matches_ && (matches_.size () != D || (mode == kIcpBidirectional) != (reverse_matches_.size () == D))) {
    // A new pool, or a mode that starts or stops the reverse matches: all start again.
    matches_.clear ();
    matches_.resize (D);
    reverse_matches_.clear ();
    if (mode == kIcpBidirectional) reverse_matches_.resize (D);
    matches_valid_ = false;
  }
  const double t_search = detail::nowMs ();
  pool_->run ([&] (std::size_t d) {
    IcpArgs b = a;
    const detail::DeviceGrid& tr = detail::KnnIndexAccess::grid (target_, d);
    const detail::DeviceGrid& sr = detail::KnnIndexAccess::grid (source_, d);
    b.target = tr.view ();
    b.source = sr.view ();
    b.target_where = tr.positions ();
    b.source_where = sr.positions ();
    b.target_normals = plane ? normals_on_device_[d].data () : nullptr;
    if (D == 1 && mode == kIcpBidirectional) { // the reverse pass reads the forward matches (same pairs)
      if (forward_match_.size () < source_.size ()) forward_match_.reserve (pool_->device (d), source_.size ());
      b.forward_match = forward_match_.data ();
    }
    if (reuse_matches_) { // each device's own range's entries: source points by source input index, and
                          // (bidirectional) target points by target input index
      auto ready = [&] (DeviceBuffer<std::int32_t>& m, std::size_t n) {
        if (m.size () != n) m.reserve (pool_->device (d), n);
        if (matches_valid_) return m.data ();
        if (pool_->device (d).isCuda ()) {
          cuda::memsetAsync (m.data (), 0xff, n * sizeof (std::int32_t), pool_->stream (d));
          cuda::streamSynchronize (pool_->stream (d));
        } else {
          std::fill (m.data (), m.data () + n, -1);
        }
        return m.data ();
      };
      b.match = ready (matches_[d], source_.size ());
      if (mode == kIcpBidirectional) b.reverse_match = ready (reverse_matches_[d], target_.size ());
    }
    const Range fwd{std::min (ns, fu[d].begin * unit), std::min (ns, fu[d].end * unit)};
    const Range rev{std::min (nt, tu[d].begin * unit), std::min (nt, tu[d].end * unit)};
    fwd_units[d] = detail::icpUnits (fwd.size ());
    if (pool_->device (d).isCuda ()) detail::icpSumsCuda (*pool_, d, b, fwd, rev, sums[d], scratch_[d]);
    else detail::icpSumsCpu (*pool_, d, b, fwd, rev, sums[d]);
  });
  out.search_ms = detail::nowMs () - t_search;
  matches_valid_ = reuse_matches_;
  // Units in global order: every device's forward units, then every device's reverse units.
  const int N = plane ? kIcpPlaneSums : kIcpPointSums;
  double total[kIcpPlaneSums] = {};
  for (int pass = 0; pass < 2; ++pass)
    for (std::size_t d = 0; d < D; ++d) {
      const std::size_t u0 = pass ? fwd_units[d] : 0, u1 = pass ? sums[d].size () / N : fwd_units[d];
      for (std::size_t u = u0; u < u1; ++u)
        for (int c = 0; c < N; ++c) total[c] += sums[d][u * N + c];
    }
  detail::icpFinishStep (total, plane, centre_, out);
  out.ms = detail::nowMs () - t0;
  return out;
}

} // namespace multigpu
} // namespace pcl
