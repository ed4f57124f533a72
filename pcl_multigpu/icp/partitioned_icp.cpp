#include "pcl_multigpu/icp/partitioned_icp.h"

#include <omp.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <limits>
#include <stdexcept>
#include <string>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/icp/icp_kernel.h"
#include "pcl_multigpu/normals/partitioned_normals.h"
#include "pcl_multigpu/runtime/comm_records.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {

namespace {

int
ownerOf (const std::vector<std::uint64_t>& off, std::int64_t g)
{
  return static_cast<int> (std::upper_bound (off.begin (), off.end (), static_cast<std::uint64_t> (g)) - off.begin ()) - 1;
}

/** \brief Recentred packed copy of n points (NaN stays NaN) and the largest |coordinate| of the finite ones. */
std::vector<float>
shifted (const float* xyz, std::size_t n, std::size_t stride, const double c[3], float& bound)
{
  std::vector<float> out (3 * n);
  const char* base = reinterpret_cast<const char*> (xyz);
  float b = 0.f;
  for (std::size_t i = 0; i < n; ++i) {
    const float* p = reinterpret_cast<const float*> (base + i * stride);
    for (int a = 0; a < 3; ++a) out[3 * i + a] = static_cast<float> (double (p[a]) - c[a]);
    if (finite3 (out[3 * i], out[3 * i + 1], out[3 * i + 2]))
      b = std::max ({b, std::fabs (out[3 * i]), std::fabs (out[3 * i + 1]), std::fabs (out[3 * i + 2])});
  }
  bound = b;
  return out;
}

float
maxOver (Communicator& comm, float v)
{
  double d = v;
  comm.allreduceMax (&d, 1);
  return static_cast<float> (d);
}

/** \brief A point and (point to plane) its normal, as asked of the rank that holds it. */
struct PointNormal
{
  float p[3], n[3];
};

/** \brief A source point and its forward match (the reverse pass's rule). */
struct SourceEnd
{
  float p[3];
  std::int64_t forward;
};

/** \brief The exact sums: per component a fixed-point grid of 2^-shift, 128-bit integers. */
class ExactSums
{
public:
  ExactSums (const double* bounds, int n) : n_ (n)
  {
    for (int c = 0; c < n; ++c) {
      int e = 0;
      std::frexp (bounds[c] > 0 ? bounds[c] : 1.0, &e); // bound < 2^e
      shift_[c] = 62 - e;
    }
  }
  int size () const { return n_; }
  /** \brief Add one pair's terms to acc; false when a term exceeds its bound (then nothing is added). */
  bool
  add (const double* v, __int128* acc) const
  {
    long long q[kIcpPlaneSums];
    for (int c = 0; c < n_; ++c) {
      const double s = std::ldexp (v[c], shift_[c]);
      if (!(std::fabs (s) < 4611686018427387904.0)) return false; // 2^62: the sums of 2^64 terms fit 128 bits
      q[c] = std::llround (s);
    }
    for (int c = 0; c < n_; ++c) acc[c] += q[c];
    return true;
  }
  /** \brief The sums over the ranks (in 32-bit limbs, so that the integer reduction cannot overflow), as
   *  doubles. */
  void
  total (Communicator& comm, const __int128* acc, double* out) const
  {
    std::vector<std::uint64_t> limbs (4 * static_cast<std::size_t> (n_));
    for (int c = 0; c < n_; ++c) {
      const unsigned __int128 u = static_cast<unsigned __int128> (acc[c]);
      for (int l = 0; l < 4; ++l) limbs[4 * static_cast<std::size_t> (c) + static_cast<std::size_t> (l)] = static_cast<std::uint64_t> (u >> (32 * l)) & 0xffffffffu;
    }
    comm.allreduceSum (limbs.data (), limbs.size ());
    for (int c = 0; c < n_; ++c) {
      unsigned __int128 u = 0;
      for (int l = 0; l < 4; ++l) u += static_cast<unsigned __int128> (limbs[4 * static_cast<std::size_t> (c) + static_cast<std::size_t> (l)]) << (32 * l);
      out[c] = std::ldexp (static_cast<double> (static_cast<__int128> (u)), -shift_[c]);
    }
  }

private:
  int n_;
  int shift_[kIcpPlaneSums];
};

} // namespace

PartitionedIcpEngine::PartitionedIcpEngine (DevicePool::Ptr pool, Communicator::Ptr comm)
  : pool_ (pool ? std::move (pool) : defaultDevicePool ()), comm_ (comm ? std::move (comm) : selfCommunicator ())
{}

void
PartitionedIcpEngine::setTarget (const float* xyz, std::size_t n, std::size_t stride, const float* normals, std::size_t normal_stride)
{
  Communicator& comm = *comm_;
  if (comm.anyRank (stride < 3 * sizeof (float) || stride % sizeof (float) || (n > 0 && !xyz)))
    throw InvalidArgument ("pcl_multigpu: PartitionedIcpEngine: bad target points or stride on some rank");
  std::uint64_t with[2] = {normals && n > 0 ? 1u : 0u, n > 0 ? 1u : 0u}; // ranks with points: with normals, in all
  comm.allreduceSum (with, 2);
  if (with[0] != 0 && with[0] != with[1])
    throw InvalidArgument ("pcl_multigpu: PartitionedIcpEngine: target normals given on some ranks only");
  double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  const char* base = reinterpret_cast<const char*> (xyz);
  for (std::size_t i = 0; i < n; ++i) {
    const float* p = reinterpret_cast<const float*> (base + i * stride);
    if (!finite3 (p[0], p[1], p[2])) continue;
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min (lo[a], double (p[a]));
      hi[a] = std::max (hi[a], double (p[a]));
    }
  }
  comm.allreduceMin (lo, 3);
  comm.allreduceMax (hi, 3);
  for (int a = 0; a < 3; ++a) centre_[a] = lo[a] <= hi[a] ? std::floor (0.5 * (lo[a] + hi[a])) : 0.0; // IcpEngine's centre
  float b = 0.f;
  target_xyz_ = shifted (xyz, n, stride, centre_, b);
  target_bound_ = maxOver (comm, b);
  target_ = std::make_unique<PartitionedKnnIndex> (pool_, comm_);
  target_->setOptions (options_);
  target_->build (target_xyz_.data (), n, 3 * sizeof (float), 1);
  target_normals_.clear ();
  given_normals_ = with[0] != 0;
  have_normals_ = false;
  if (normals && n > 0) {
    const char* nb = reinterpret_cast<const char*> (normals);
    target_normals_.resize (3 * n);
    for (std::size_t i = 0; i < n; ++i) {
      const float* q = reinterpret_cast<const float*> (nb + i * normal_stride);
      for (int a = 0; a < 3; ++a) target_normals_[3 * i + a] = q[a];
    }
  }
  if (given_normals_) ensureNormals ();
}

void
PartitionedIcpEngine::setSource (const float* xyz, std::size_t n, std::size_t stride)
{
  Communicator& comm = *comm_;
  if (comm.anyRank (!target_ || stride < 3 * sizeof (float) || stride % sizeof (float) || (n > 0 && !xyz)))
    throw InvalidArgument ("pcl_multigpu: PartitionedIcpEngine: setSource before setTarget, or bad source points, on some rank");
  float b = 0.f;
  source_xyz_ = shifted (xyz, n, stride, centre_, b);
  source_bound_ = maxOver (comm, b);
  source_ = std::make_unique<PartitionedKnnIndex> (pool_, comm_);
  source_->setOptions (options_);
  source_->build (source_xyz_.data (), n, 3 * sizeof (float), 1);
}

void
PartitionedIcpEngine::ensureNormals ()
{
  if (have_normals_) return;
  if (!given_normals_) { // IcpEngine's: k nearest, toward the origin of the recentred frame
    std::vector<float> rows;
    const float vp[3] = {0.f, 0.f, 0.f};
    partitionedSelfNormals (*target_, target_xyz_.data (), 3 * sizeof (float), normal_k_, INFINITY, vp, rows);
    target_normals_.resize (3 * target_->localSize ());
    for (std::size_t i = 0; i < target_->localSize (); ++i)
      for (int a = 0; a < 3; ++a) target_normals_[3 * i + a] = rows[4 * i + a];
  }
  float b = 0.f;
  for (const float v : target_normals_)
    if (std::isfinite (v)) b = std::max (b, std::fabs (v));
  normal_bound_ = maxOver (*comm_, b);
  have_normals_ = true;
}

IcpStep
PartitionedIcpEngine::step (const double T[16], double max_distance, IcpMode mode, bool plane)
{
  IcpStep out;
  Communicator& comm = *comm_;
  const double t0 = detail::nowMs ();
  if (comm.anyRank (std::isnan (max_distance) || max_distance < 0))
    throw InvalidArgument ("pcl_multigpu: the maximum correspondence distance must be >= 0");
  if (comm.anyRank (!target_ || !source_)) throw InvalidArgument ("pcl_multigpu: PartitionedIcpEngine::step before setTarget and setSource");
  if (source_->validSize () == 0 || target_->validSize () == 0) return out;
  if (plane) ensureNormals ();
  // IcpEngine's transforms and caps.
  double S[16], Si[16];
  detail::icpToShifted (T, centre_, S);
  detail::icpInverse (S, Si);
  float Tf[12], Tif[12];
  detail::icpToFloat3x4 (S, Tf);
  detail::icpToFloat3x4 (Si, Tif);
  const double md2 = max_distance * max_distance;
  const float max_d2 = md2 >= std::numeric_limits<float>::max () ? INFINITY : static_cast<float> (md2);
  const float cap2 = std::isinf (max_d2) ? INFINITY : std::nextafter (max_d2, INFINITY);
  // The partitioned search's cap is radius^2 (strict): a radius whose square passes every d2 <= max_d2.
  float radius = std::isinf (max_d2) ? INFINITY : std::sqrt (cap2);
  while (radius < INFINITY && !(radius * radius > max_d2)) radius = std::nextafter (radius, INFINITY);
  const std::vector<std::uint64_t>&toff = target_->rankOffsets (), &soff = source_->rankOffsets ();
  const std::int64_t tlo = static_cast<std::int64_t> (target_->localOffset ()), slo = static_cast<std::int64_t> (source_->localOffset ());
  const std::size_t ns = source_->localSize (), nt = target_->localSize ();

  // Bounds of the terms (icpTerms), the same on every rank: |q| from the source's extent and the
  // transform, |t| the target's, the normals'; each doubled for the float rounding of q and d2.
  double tmax = 0.0;
  for (int i = 0; i < 3; ++i) tmax = std::max (tmax, std::fabs (S[4 * i + 3]));
  const double Bq = 2.0 * (std::sqrt (3.0) * source_bound_ + tmax) + 1e-30, Bt = 2.0 * target_bound_ + 1e-30;
  const double Bd = std::min (std::isinf (max_d2) ? INFINITY : 2.0 * max_d2, 4.0 * (Bq + Bt) * (Bq + Bt)) + 1e-30;
  double bounds[kIcpPlaneSums];
  const int N = plane ? kIcpPlaneSums : kIcpPointSums;
  bounds[0] = 1.0;
  bounds[1] = Bd;
  if (!plane) {
    for (int a = 0; a < 3; ++a) {
      bounds[2 + a] = Bq;
      bounds[5 + a] = Bt;
      for (int b = 0; b < 3; ++b) bounds[8 + 3 * a + b] = Bq * Bt;
    }
  } else {
    const double Bn = 2.0 * normal_bound_ + 1e-30, Bj = std::max (2.0 * Bq * Bn, Bn), Br = 2.0 * (Bq + Bt) * Bn;
    for (int c = 2; c < 23; ++c) bounds[c] = Bj * Bj;
    for (int c = 23; c < 29; ++c) bounds[c] = Bj * Br;
  }
  const ExactSums exact (bounds, N);

  // Forward: each source point of this rank to its nearest target point under the cap.
  std::vector<float> q (3 * ns);
  for (std::size_t i = 0; i < ns; ++i) icpApply (Tf, source_xyz_[3 * i], source_xyz_[3 * i + 1], source_xyz_[3 * i + 2], &q[3 * i]);
  const double t_search = detail::nowMs ();
  PartitionedKnnResult fwd;
  target_->knn (q.data (), ns, 3 * sizeof (float), 1, fwd, radius);
  std::vector<std::int64_t> forward (ns, -1), wanted;
  std::vector<std::size_t> pair_of;
  for (std::size_t i = 0; i < ns; ++i) {
    const std::int64_t t = fwd.counts[i] > 0 ? fwd.row (i)[0] : -1;
    if (t < 0 || !(fwd.distRow (i)[0] <= max_d2)) continue;
    forward[i] = t;
    wanted.push_back (t);
    pair_of.push_back (i);
  }
  const std::vector<PointNormal> far = ask<PointNormal> (
    comm, wanted, [&toff] (std::int64_t g) { return ownerOf (toff, g); },
    [&] (std::int64_t g) {
      const std::size_t j = static_cast<std::size_t> (g - tlo);
      PointNormal pn;
      for (int a = 0; a < 3; ++a) {
        pn.p[a] = target_xyz_[3 * j + static_cast<std::size_t> (a)];
        pn.n[a] = plane ? target_normals_[3 * j + static_cast<std::size_t> (a)] : 0.f;
      }
      return pn;
    });
  std::vector<std::uint8_t> keep (pair_of.size (), 1);
  if (mode == kIcpReciprocal) { // the target point's nearest source point must be this one
    std::vector<float> u (3 * pair_of.size ());
    for (std::size_t j = 0; j < pair_of.size (); ++j) icpApply (Tif, far[j].p[0], far[j].p[1], far[j].p[2], &u[3 * j]);
    PartitionedKnnResult back;
    source_->knn (u.data (), pair_of.size (), 3 * sizeof (float), 1, back);
    for (std::size_t j = 0; j < pair_of.size (); ++j)
      keep[j] = back.counts[j] > 0 && back.row (j)[0] == slo + static_cast<std::int64_t> (pair_of[j]);
  }
  std::vector<IcpPair> pairs;
  for (std::size_t j = 0; j < pair_of.size (); ++j) {
    if (!keep[j]) continue;
    const std::size_t i = pair_of[j];
    IcpPair p;
    std::memcpy (p.q, &q[3 * i], sizeof p.q);
    std::memcpy (p.t, far[j].p, sizeof p.t);
    std::memcpy (p.n, far[j].n, sizeof p.n);
    p.d2 = fwd.distRow (i)[0];
    if (plane && !finite3 (p.n[0], p.n[1], p.n[2])) continue;
    pairs.push_back (p);
  }
  // Reverse (bidirectional): each target point of this rank to its nearest source point, unless that pair
  // is the source point's forward one.
  if (mode == kIcpBidirectional) {
    std::vector<float> u (3 * nt);
    for (std::size_t j = 0; j < nt; ++j) icpApply (Tif, target_xyz_[3 * j], target_xyz_[3 * j + 1], target_xyz_[3 * j + 2], &u[3 * j]);
    PartitionedKnnResult rev;
    source_->knn (u.data (), nt, 3 * sizeof (float), 1, rev, radius);
    std::vector<std::int64_t> ends;
    std::vector<std::size_t> end_of;
    for (std::size_t j = 0; j < nt; ++j)
      if (rev.counts[j] > 0) {
        ends.push_back (rev.row (j)[0]);
        end_of.push_back (j);
      }
    const std::vector<SourceEnd> se = ask<SourceEnd> (
      comm, ends, [&soff] (std::int64_t g) { return ownerOf (soff, g); },
      [&] (std::int64_t g) {
        const std::size_t i = static_cast<std::size_t> (g - slo);
        SourceEnd e;
        std::memcpy (e.p, &source_xyz_[3 * i], sizeof e.p);
        e.forward = forward[i];
        return e;
      });
    for (std::size_t k = 0; k < ends.size (); ++k) {
      const std::size_t j = end_of[k];
      IcpPair p;
      icpApply (Tf, se[k].p[0], se[k].p[1], se[k].p[2], p.q);
      std::memcpy (p.t, &target_xyz_[3 * j], sizeof p.t);
      p.d2 = squaredDistance (p.q[0], p.q[1], p.q[2], p.t[0], p.t[1], p.t[2]);
      if (!(p.d2 <= max_d2)) continue;
      if (se[k].forward == tlo + static_cast<std::int64_t> (j)) continue; // counted forward
      for (int a = 0; a < 3; ++a) p.n[a] = plane ? target_normals_[3 * j + static_cast<std::size_t> (a)] : 0.f;
      if (plane && !finite3 (p.n[0], p.n[1], p.n[2])) continue;
      pairs.push_back (p);
    }
  }
  out.search_ms = detail::nowMs () - t_search;

  // The exact sums: 128-bit integers per thread, added in any order.
  const int threads = omp_get_max_threads ();
  std::vector<std::array<__int128, kIcpPlaneSums>> part (static_cast<std::size_t> (threads));
  for (auto& a : part) a.fill (0);
  int overflow = 0;
#pragma omp parallel for schedule(static) reduction(| : overflow)
  for (std::int64_t k = 0; k < static_cast<std::int64_t> (pairs.size ()); ++k) {
    double v[kIcpPlaneSums];
    icpTerms (pairs[static_cast<std::size_t> (k)], plane, v);
    if (!exact.add (v, part[static_cast<std::size_t> (omp_get_thread_num ())].data ())) overflow = 1;
  }
  if (comm.anyRank (overflow != 0))
    throw std::logic_error ("pcl_multigpu: PartitionedIcpEngine: a term beyond its bound (an internal error; please report it)");
  __int128 acc[kIcpPlaneSums] = {};
  for (const auto& a : part)
    for (int c = 0; c < N; ++c) acc[c] += a[static_cast<std::size_t> (c)];
  double total[kIcpPlaneSums] = {};
  exact.total (comm, acc, total);
  detail::icpFinishStep (total, plane, centre_, out);
  out.ms = detail::nowMs () - t0;
  return out;
}

} // namespace multigpu
} // namespace pcl
