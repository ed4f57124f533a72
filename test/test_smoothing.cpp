// Elliptic Gabriel Taubin smoothing: the neighbourhoods against a brute-force reference written from the
// definition (a local frame, in double), the passes against a double-precision reference, the device split
// (bit for bit), quality on noisy analytic surfaces, and the PCL filter.
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <array>
#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <random>
#include <set>
#include <string>
#include <vector>

#include "pcl/multigpu/gabriel_taubin_filter.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/runtime/env.h"
#include "pcl_multigpu/smoothing/gabriel_kernel.h"
#include "pcl_multigpu/smoothing/smooth_backend.h"
#include "pcl_multigpu/smoothing/taubin_smoother.h"
#include "test_common.h"

using namespace pcl_multigpu_test;
using pcl::multigpu::DevicePool;
using pcl::multigpu::TaubinSmoother;

namespace {


using V3 = std::array<double, 3>;

V3 sub (const V3& a, const V3& b) { return {a[0] - b[0], a[1] - b[1], a[2] - b[2]}; }
double dot (const V3& a, const V3& b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
V3 at (const Cloud& c, std::size_t i) { return {c[3 * i], c[3 * i + 1], c[3 * i + 2]}; }

/** \brief EGN of point i from the definition: the k nearest (brute force, itself excluded), then for each
 *  candidate the ellipsoid in a local frame (centre, unit axis, axial and radial parts), in double. */
std::vector<std::int32_t>
referenceEgn (const Cloud& c, std::size_t i, int k, double alpha)
{
  std::vector<std::int32_t> out;
  const auto knn = bruteKnn (c, &c[3 * i], k + 1);
  std::vector<std::int32_t> cand;
  for (const auto& e : knn)
    if (static_cast<std::size_t> (e.second) != i && static_cast<int> (cand.size ()) < k) cand.push_back (e.second);
  const V3 p = at (c, i);
  for (std::size_t j = 0; j < cand.size (); ++j) {
    const V3 a = sub (at (c, static_cast<std::size_t> (cand[j])), p);
    const double len = std::sqrt (dot (a, a));
    if (len == 0.0) continue; // a duplicate of p
    const double d = 0.5 * len;
    const V3 e = {a[0] / len, a[1] / len, a[2] / len};
    const V3 o = {p[0] + 0.5 * a[0], p[1] + 0.5 * a[1], p[2] + 0.5 * a[2]};
    bool keep = true;
    for (std::size_t l = 0; l < cand.size () && keep; ++l) {
      if (l == j) continue;
      // The ellipsoid's poles (duplicates of p or of c_j) lie on its surface, not inside.
      const V3 cl = at (c, static_cast<std::size_t> (cand[l]));
      if (cl == p || cl == at (c, static_cast<std::size_t> (cand[j]))) continue;
      const V3 u = sub (at (c, static_cast<std::size_t> (cand[l])), o);
      const double t = dot (u, e);
      const double r2 = std::max (0.0, dot (u, u) - t * t);
      if (t * t / (d * d) + r2 / (alpha * alpha * d * d) < 1.0) keep = false;
    }
    if (keep) out.push_back (cand[j]);
  }
  return out;
}

Cloud
noisySphere (std::size_t n, float noise, std::uint32_t seed, float offset = 0.f)
{
  std::mt19937 rng (seed);
  std::normal_distribution<float> g (0.f, 1.f);
  Cloud c (3 * n);
  for (std::size_t i = 0; i < n; ++i) {
    float x, y, z, l;
    do {
      x = g (rng);
      y = g (rng);
      z = g (rng);
      l = std::sqrt (x * x + y * y + z * z);
    } while (l < 1e-3f);
    c[3 * i] = x / l + noise * g (rng) + offset;
    c[3 * i + 1] = y / l + noise * g (rng) + offset;
    c[3 * i + 2] = z / l + noise * g (rng);
  }
  return c;
}

/** \brief c with 40 of its points duplicated (appended) and 10 others NaN. */
Cloud
withDuplicatesAndHoles (Cloud c)
{
  for (std::size_t i = 0; i < 40; ++i) { // duplicates (copied first: inserting a vector's own elements)
    const std::array<float, 3> p = {c[3 * (7 * i)], c[3 * (7 * i) + 1], c[3 * (7 * i) + 2]};
    c.insert (c.end (), p.begin (), p.end ());
  }
  for (std::size_t i = 0; i < 10; ++i) c[3 * (13 * i + 5)] = NAN;
  return c;
}

/** \brief An analytic surface: samples and the signed distance of a point to it. */
struct Surface
{
  const char* name;
  double size;     ///< the object's extent: noise is a fraction of it
  double feature;  ///< the length shrinkage is measured against (radius, tube radius, bump height)
  double area;     ///< sampled at a fixed density: noise relative to the spacing is the same on all
  double (*distance) (const double* q);
  void (*sample) (std::mt19937& rng, double* p);
};

double sphereDistance (const double* q) { return std::sqrt (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]) - 1.0; }
void
sphereSample (std::mt19937& rng, double* p)
{
  std::normal_distribution<double> g (0.0, 1.0);
  double l;
  do {
    p[0] = g (rng);
    p[1] = g (rng);
    p[2] = g (rng);
    l = std::sqrt (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
  } while (l < 1e-3);
  for (int a = 0; a < 3; ++a) p[a] /= l;
}

constexpr double kTorusR = 1.0, kTorusr = 0.35;
double
torusDistance (const double* q)
{
  const double s = std::sqrt (q[0] * q[0] + q[1] * q[1]) - kTorusR;
  return std::sqrt (s * s + q[2] * q[2]) - kTorusr;
}
void
torusSample (std::mt19937& rng, double* p)
{
  std::uniform_real_distribution<double> u (0.0, 1.0);
  double a, b;
  do { // area-uniform: accept with probability (R + r cos b) / (R + r)
    a = 2 * M_PI * u (rng);
    b = 2 * M_PI * u (rng);
  } while (u (rng) * (kTorusR + kTorusr) > kTorusR + kTorusr * std::cos (b));
  p[0] = (kTorusR + kTorusr * std::cos (b)) * std::cos (a);
  p[1] = (kTorusR + kTorusr * std::cos (b)) * std::sin (a);
  p[2] = kTorusr * std::sin (b);
}

constexpr double kBumpH = 0.3, kBumpW = 0.5;
double bumpHeight (double x, double y) { return kBumpH * std::exp (-(x * x + y * y) / kBumpW); }
double
bumpDistance (const double* q)
{
  // Closest point of the height field by Gauss-Newton from (x, y), then the signed distance.
  double u = q[0], v = q[1];
  for (int it = 0; it < 20; ++it) {
    const double h = bumpHeight (u, v), hu = -2 * u / kBumpW * h, hv = -2 * v / kBumpW * h;
    const double r[3] = {u - q[0], v - q[1], h - q[2]};
    const double gu = r[0] + r[2] * hu, gv = r[1] + r[2] * hv;
    const double a = 1 + hu * hu, b = hu * hv, c = 1 + hv * hv, det = a * c - b * b;
    u -= (c * gu - b * gv) / det;
    v -= (a * gv - b * gu) / det;
  }
  const double h = bumpHeight (u, v), hu = -2 * u / kBumpW * h, hv = -2 * v / kBumpW * h;
  const double d[3] = {q[0] - u, q[1] - v, q[2] - h};
  const double len = std::sqrt (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
  return (d[2] - hu * d[0] - hv * d[1]) >= 0 ? len : -len; // normal (-hu, -hv, 1)
}
void
bumpSample (std::mt19937& rng, double* p)
{
  std::uniform_real_distribution<double> u (-1.0, 1.0);
  p[0] = u (rng);
  p[1] = u (rng);
  p[2] = bumpHeight (p[0], p[1]);
}

const Surface kSurfaces[] = {{"sphere", 2.0, 1.0, 4 * M_PI, sphereDistance, sphereSample},
                             {"torus", 2 * (kTorusR + kTorusr), kTorusr, 4 * M_PI * M_PI * kTorusR * kTorusr, torusDistance, torusSample},
                             {"plane with a bump", 2.0, kBumpH, 4.4, bumpDistance, bumpSample}};

Cloud
noisySurface (const Surface& s, std::size_t n, double noise, std::uint32_t seed)
{
  std::mt19937 rng (seed);
  std::normal_distribution<double> g (0.0, noise);
  Cloud c (3 * n);
  for (std::size_t i = 0; i < n; ++i) {
    double p[3];
    s.sample (rng, p);
    for (int a = 0; a < 3; ++a) c[3 * i + a] = static_cast<float> (p[a] + g (rng));
  }
  return c;
}

/** \brief RMS and mean of the signed distance to the surface. */
void
surfaceError (const Surface& s, const Cloud& c, double& rms, double& mean)
{
  double s2 = 0, s1 = 0;
  for (std::size_t i = 0; i < size (c); ++i) {
    const double q[3] = {c[3 * i], c[3 * i + 1], c[3 * i + 2]};
    const double d = s.distance (q);
    s2 += d * d;
    s1 += d;
  }
  rms = std::sqrt (s2 / static_cast<double> (size (c)));
  mean = s1 / static_cast<double> (size (c));
}

Cloud
smoothed (const Cloud& in, DevicePool::Ptr pool, int k, float alpha, int iterations, double sigma = 0.0)
{
  TaubinSmoother s (pool);
  s.build (in.data (), size (in), 12, k, alpha);
  s.smooth (iterations, 0.63f, -0.64f, sigma);
  Cloud out = in;
  s.result (out.data (), 12);
  return out;
}

class Smoothing : public BackendTest
{};

/** \brief CSR rows for the encoder and pass tests: row r (point begin + r) holds length(r) distinct
 *  positions within +-spread of its point, the first of them 40,000 positions away where far(r), in no
 *  order. */
template <typename Length, typename Far>
void
randomRows (std::mt19937& rng, std::size_t begin, std::size_t rows, std::size_t n, std::int64_t spread, Length length, Far far,
            std::vector<std::int64_t>& off, std::vector<std::int32_t>& nbr)
{
  off.assign (1, 0);
  nbr.clear ();
  for (std::size_t r = 0; r < rows; ++r) {
    const std::int64_t i = static_cast<std::int64_t> (begin + r);
    const int c = length (r);
    const bool away = far (r);
    std::set<std::int32_t> row;
    while (static_cast<int> (row.size ()) < c) {
      const std::int64_t j = away && row.empty () ? i + 40000 : i - spread + static_cast<std::int64_t> (rng () % static_cast<std::uint32_t> (2 * spread));
      if (j != i && j >= 0 && j < static_cast<std::int64_t> (n)) row.insert (static_cast<std::int32_t> (j));
    }
    std::vector<std::int32_t> shuffled (row.begin (), row.end ());
    std::shuffle (shuffled.begin (), shuffled.end (), rng);
    nbr.insert (nbr.end (), shuffled.begin (), shuffled.end ());
    off.push_back (static_cast<std::int64_t> (nbr.size ()));
  }
}

/** \brief CSR rows uploaded to a device and encoded there (the encoder and pass tests). */
struct EncodedRows
{
  pcl::multigpu::DeviceBuffer<std::int64_t> off;
  pcl::multigpu::DeviceBuffer<std::int32_t> nbr;
  pcl::multigpu::DeviceBuffer<pcl::multigpu::RowHeader> hdr;
  pcl::multigpu::DeviceBuffer<std::int16_t> n16;
  pcl::multigpu::DeviceBuffer<std::int32_t> n32;

  void
  upload (pcl::multigpu::detail::SmoothDevice& dev, const pcl::multigpu::Device& where, const std::vector<std::int64_t>& o,
          const std::vector<std::int32_t>& b)
  {
    off.reserve (where, o.size ());
    nbr.reserve (where, b.size ());
    dev.copy (off.data (), o.data (), o.size () * sizeof (std::int64_t));
    dev.copy (nbr.data (), b.data (), b.size () * sizeof (std::int32_t));
    dev.sync ();
  }
  pcl::multigpu::DeviceBuffer<std::uint32_t> halo;
  std::vector<std::uint32_t> halo_host;

  void encode (pcl::multigpu::detail::SmoothDevice& dev, std::size_t begin, std::size_t rows) { dev.encode (off.data (), nbr.data (), begin, rows, hdr, n16, n32); }
  /** \brief Encoded in local positions (SmoothDevice::LocalRows): the halo, every entry outside the rows'
   *  own range, ascending, uploaded first. */
  void
  encodeLocal (pcl::multigpu::detail::SmoothDevice& dev, const pcl::multigpu::Device& where, const std::vector<std::int32_t>& b,
               std::size_t begin, std::size_t rows)
  {
    halo_host.clear ();
    for (std::int32_t j : b)
      if (j < static_cast<std::int64_t> (begin) || j >= static_cast<std::int64_t> (begin + rows)) halo_host.push_back (static_cast<std::uint32_t> (j));
    std::sort (halo_host.begin (), halo_host.end ());
    halo_host.erase (std::unique (halo_host.begin (), halo_host.end ()), halo_host.end ());
    halo.reserve (where, halo_host.size ());
    dev.copy (halo.data (), halo_host.data (), halo_host.size () * sizeof (std::uint32_t));
    const pcl::multigpu::detail::SmoothDevice::LocalRows places{halo.data (), halo_host.size ()};
    dev.encode (off.data (), nbr.data (), begin, rows, hdr, n16, n32, &places);
  }
  /** \brief The sorted position of local point j (encodeLocal's numbering). */
  std::size_t global (std::size_t j, std::size_t begin, std::size_t rows) const { return j < rows ? begin + j : halo_host[j - rows]; }
};

} // namespace

TEST (Gabriel, HandExample)
{
  // p at the origin, c0 = (1, 0, 0), c1 = (2, 0.3, 0). c0 lies inside c1's ellipsoid for alpha = 0.5
  // (t^2/d^2 + r^2/(alpha d)^2 = 0.087) and outside it for alpha = 0.1 (2.15).
  const float cx[2] = {1.f, 2.f}, cy[2] = {0.f, 0.3f}, cz[2] = {0.f, 0.f};
  EXPECT_TRUE (pcl::multigpu::ellipticGabriel (cx, cy, cz, 0, 0.25f));
  EXPECT_FALSE (pcl::multigpu::ellipticGabriel (cx, cy, cz, 1, 0.25f));
  EXPECT_TRUE (pcl::multigpu::ellipticGabriel (cx, cy, cz, 1, 0.01f));
  // A candidate coincident with p is never a neighbour; a duplicate of p does not hide anyone.
  const float dx[2] = {0.f, 1.f}, dy[2] = {0.f, 0.f}, dz[2] = {0.f, 0.f};
  EXPECT_FALSE (pcl::multigpu::ellipticGabriel (dx, dy, dz, 0, 0.25f));
  EXPECT_TRUE (pcl::multigpu::ellipticGabriel (dx, dy, dz, 1, 0.25f));
}

TEST (Gabriel, PortableExp2)
{
  // exp2Weight, the weights' 2^x on every backend: within 2.5e-7 (relative) of exp2 over [-126, 0],
  // exactly 1 at 0 and -0 (uniform weights), exact at the integers, 0 below -126, never subnormal, and
  // non-increasing toward -126 (a farther neighbour never weighs more).
  using pcl::multigpu::exp2Weight;
  EXPECT_EQ (exp2Weight (0.f), 1.f);
  EXPECT_EQ (exp2Weight (-0.f), 1.f);
  for (int e = -126; e <= 0; ++e) EXPECT_EQ (exp2Weight (static_cast<float> (e)), std::ldexp (1.f, e)) << e;
  EXPECT_EQ (exp2Weight (-126.0001f), 0.f);
  EXPECT_EQ (exp2Weight (-1000.f), 0.f);
  EXPECT_EQ (exp2Weight (-std::numeric_limits<float>::infinity ()), 0.f);
  double worst = 0;
  float last = 1.f;
  std::size_t rising = 0;
  for (int i = 0; i <= 2000000; ++i) {
    const float x = -126.f * static_cast<float> (i) / 2000000.f;
    const float w = exp2Weight (x);
    ASSERT_TRUE (w == 0.f || std::isnormal (w)) << x;
    worst = std::max (worst, std::abs (double (w) / std::exp2 (double (x)) - 1.0));
    rising += w > last ? 1 : 0;
    last = w;
  }
  EXPECT_LT (worst, 2.5e-7);
  EXPECT_EQ (rising, 0u);
}

TEST_P (Smoothing, NeighbourhoodsMatchTheDefinition)
{
  // A noisy sphere with duplicated points and NaN holes.
  const Cloud c = withDuplicatesAndHoles (noisySphere (3000, 0.01f, 11));
  for (float alpha : {0.25f, 0.65f, 1.0f}) {
    TaubinSmoother s (pool_);
    const int k = 20;
    s.build (c.data (), size (c), 12, k, alpha);
    std::vector<std::int64_t> off;
    std::vector<std::int32_t> nbr;
    s.graph (off, nbr);
    ASSERT_EQ (off.size (), size (c) + 1);
    ASSERT_EQ (static_cast<std::size_t> (off.back ()), s.edges ());
    std::size_t edges = 0, mismatched_rows = 0;
    double len = 0;
    for (std::size_t i = 0; i < size (c); ++i) {
      std::vector<std::int32_t> ref = referenceEgn (c, i, k, alpha);
      std::vector<std::int32_t> got (nbr.begin () + off[i], nbr.begin () + off[i + 1]);
      std::sort (ref.begin (), ref.end ()); // a neighbourhood is a set (the lists keep their own order)
      std::sort (got.begin (), got.end ());
      edges += ref.size ();
      if (got != ref) ++mismatched_rows;
      for (std::int32_t j : got) len += std::sqrt (dot (sub (at (c, static_cast<std::size_t> (j)), at (c, i)), sub (at (c, static_cast<std::size_t> (j)), at (c, i))));
    }
    // Float (ours) against double (the reference): only a candidate within rounding of an ellipsoid's
    // surface may differ.
    EXPECT_LE (mismatched_rows, 3u) << "alpha " << alpha;
    EXPECT_NEAR (static_cast<double> (s.edges ()), static_cast<double> (edges), 3.0) << "alpha " << alpha;
    EXPECT_NEAR (s.meanEdgeLength (), len / static_cast<double> (s.edges ()), 1e-5);
  }
}

TEST_P (Smoothing, EncoderSortsTheRowsByPosition)
{
  // The backend's encoder on rows of 0 to 127 distinct positions each, some of them farther than 16
  // bits reach (wide rows), given in no order: every row decoded is its positions ascending (RowHeader);
  // on CUDA, with SmoothRowLayout::Automatic every narrow row is strided, lane r % 32 of its warp's
  // pieces, and with Packed every narrow row is in entry order.
  namespace d = pcl::multigpu::detail;
  using pcl::multigpu::SmoothRowLayout;
  std::mt19937 rng (5);
  // 40,000 rows: more than a 16-bit delta spans, so that local rows (their far entries in the halo, after
  // the own points) are wide near the range's start and narrow near its end.
  const std::size_t begin = 700, rows = 40000, n = 200000;
  std::vector<std::int64_t> off;
  std::vector<std::int32_t> nbr;
  randomRows (
      rng, begin, rows, n, 600, [&] (std::size_t r) { return r % 97 == 0 ? 127 : r % 89 == 0 ? 0 : static_cast<int> (rng () % 48); },
      [] (std::size_t r) { return r % 7 == 0; }, off, nbr);
  const bool cuda = pool_->device (0).isCuda ();
  for (SmoothRowLayout layout : {SmoothRowLayout::Automatic, SmoothRowLayout::Packed}) {
    if (!cuda && layout != SmoothRowLayout::Automatic) break;
    const bool strided = cuda && layout == SmoothRowLayout::Automatic;
    const int knob = static_cast<int> (layout);
    for (const bool local : {false, true}) {
    std::unique_ptr<d::SmoothDevice> dev = cuda ? d::makeCudaSmoothDevice (*pool_, 0, layout) : d::makeCpuSmoothDevice (*pool_, 0);
    EncodedRows e;
    e.upload (*dev, pool_->device (0), off, nbr);
    if (local) e.encodeLocal (*dev, pool_->device (0), nbr, begin, rows);
    else e.encode (*dev, begin, rows);
    std::vector<pcl::multigpu::RowHeader> hdr (e.hdr.size ());
    std::vector<std::int16_t> n16 (e.n16.size ());
    std::vector<std::int32_t> n32 (e.n32.size ());
    dev->copy (hdr.data (), e.hdr.data (), hdr.size () * sizeof (pcl::multigpu::RowHeader));
    if (!n16.empty ()) dev->copy (n16.data (), e.n16.data (), n16.size () * sizeof (std::int16_t));
    if (!n32.empty ()) dev->copy (n32.data (), e.n32.data (), n32.size () * sizeof (std::int32_t));
    dev->sync ();
    ASSERT_EQ (hdr.size (), rows) << knob;
    std::size_t wrong = 0, wide = 0, misaligned = 0;
    for (std::size_t r = 0; r < rows; ++r) {
      std::vector<std::int32_t> want (nbr.begin () + off[r], nbr.begin () + off[r + 1]);
      std::sort (want.begin (), want.end ());
      ASSERT_EQ (hdr[r].count, want.size ()) << knob << " row " << r;
      std::vector<std::int32_t> got;
      // Local rows: row r is local point r, entries renumbered into the local array, the order the same.
      for (int c = 0; c < hdr[r].count; ++c)
        got.push_back (static_cast<std::int32_t> (local ? e.global (pcl::multigpu::rowNeighbour (hdr[r], r, n16.data (), n32.data (), c), begin, rows)
                                                        : pcl::multigpu::rowNeighbour (hdr[r], begin + r, n16.data (), n32.data (), c)));
      wrong += got != want ? 1 : 0;
      const bool narrow = hdr[r].kind != pcl::multigpu::kRowWide;
      wide += narrow ? 0 : 1;
      if (narrow)
        misaligned += strided ? hdr[r].kind != pcl::multigpu::kRowStrided || hdr[r].start % 32 != r % 32 ||
                                    (hdr[r].count > 0 && pcl::multigpu::stridedSlot (hdr[r].start, hdr[r].count - 1) >= n16.size ())
                              : hdr[r].kind != pcl::multigpu::kRowNarrow || hdr[r].start + hdr[r].count > n16.size ();
    }
    EXPECT_EQ (wrong, 0u) << "layout " << knob << ", local " << local;
    EXPECT_EQ (misaligned, 0u) << "layout " << knob << ", local " << local;
    EXPECT_GT (wide, local ? rows / 100 : rows / 10) << "layout " << knob << ", local " << local;
    if (local) EXPECT_GT (e.halo_host.size (), rows / 10); // the rows reach outside their range
    }
  }
}

TEST_P (Smoothing, EncodeRejectsRowsOverTheLimit)
{
  // CUDA: a row of 128 entries (one more than k <= 127 allows) is an InvalidArgument from encode, not a
  // wrapped start or a row cut short; 127 is encoded.
  if (!pool_->device (0).isCuda ()) GTEST_SKIP () << "a CUDA path";
  namespace d = pcl::multigpu::detail;
  for (int longest : {127, 128}) {
    std::mt19937 rng (11);
    const std::size_t begin = 0, rows = 100, n = 5000;
    std::vector<std::int64_t> off;
    std::vector<std::int32_t> nbr;
    randomRows (
        rng, begin, rows, n, 300, [&] (std::size_t r) { return r == 37 ? longest : 20; }, [] (std::size_t) { return false; }, off, nbr);
    std::unique_ptr<d::SmoothDevice> dev = d::makeCudaSmoothDevice (*pool_, 0);
    EncodedRows e;
    e.upload (*dev, pool_->device (0), off, nbr);
    if (longest > 127)
      EXPECT_THROW (e.encode (*dev, begin, rows), pcl::multigpu::InvalidArgument);
    else
      EXPECT_NO_THROW (e.encode (*dev, begin, rows));
  }
}

Cloud
smoothedWith (const Cloud& in, DevicePool::Ptr pool, pcl::multigpu::SmoothRowLayout layout,
              pcl::multigpu::SmoothArithmetic arithmetic = pcl::multigpu::SmoothArithmetic::Portable)
{
  TaubinSmoother s (pool);
  s.setRowLayout (layout);
  s.setArithmetic (arithmetic);
  s.build (in.data (), size (in), 12, 40, 0.65f);
  s.smooth (6, 0.63f, -0.64f, 0.05);
  Cloud out = in;
  s.result (out.data (), 12);
  return out;
}

TEST_P (Smoothing, MeanEdgeIsTheSameBitsOnEveryBackendAndSplit)
{
  // The default sigma follows the mean edge length, the exact sum of the rows' float lengths rounded once:
  // this backend on one and on three logical devices (the CPU on two and three) gives one CPU device's bits,
  // and so do the smoothed points with that sigma (Portable arithmetic).
  Cloud c = withDuplicatesAndHoles (noisySphere (40000, 0.01f, 23));
  TaubinSmoother ref (DevicePool::create ("cpu"));
  ref.build (c.data (), size (c), 12, 24, 0.65f);
  ref.smooth (3, 0.63f, -0.64f);
  Cloud want = c;
  ref.result (want.data (), 12);
  EXPECT_GT (ref.meanEdgeLength (), 0.0);
  const bool cuda = pool_->device (0).isCuda ();
  const std::string one = cuda ? "cuda:" + std::to_string (pool_->device (0).ordinal) : "cpu";
  for (const std::string& s : {cuda ? one : std::string ("cpu:2"), cuda ? one + "x3" : std::string ("cpu:3")}) {
    TaubinSmoother t (DevicePool::create (s));
    t.setArithmetic (pcl::multigpu::SmoothArithmetic::Portable);
    t.build (c.data (), size (c), 12, 24, 0.65f);
    EXPECT_EQ (t.meanEdgeLength (), ref.meanEdgeLength ()) << s;
    t.smooth (3, 0.63f, -0.64f);
    Cloud got = c;
    t.result (got.data (), 12);
    EXPECT_EQ (0, std::memcmp (want.data (), got.data (), c.size () * sizeof (float))) << s;
  }
  // Every split of the rows over 2 to 7 devices, at several k: the one-device bits.
  for (const int k : {8, 13, 31}) {
    TaubinSmoother r1 (DevicePool::create ("cpu"));
    r1.build (c.data (), size (c), 12, k, 0.65f);
    for (const int d : {2, 3, 5, 7}) {
      const std::string s = cuda ? one + "x" + std::to_string (d) : "cpu:" + std::to_string (d);
      TaubinSmoother t (DevicePool::create (s));
      t.build (c.data (), size (c), 12, k, 0.65f);
      EXPECT_EQ (t.meanEdgeLength (), r1.meanEdgeLength ()) << s << ", k " << k;
    }
  }
}

TEST_P (Smoothing, EveryBackendAndLayoutGivesTheSameBits)
{
  // One arithmetic (gabriel_kernel.h's taubinUpdate): this backend, with either row layout on CUDA
  // (strided rows a thread a point, packed rows four lanes a point), gives the bits of the CPU backend,
  // NaN holes included, with SmoothArithmetic::Portable; with Fast (the SFU's 2^x, the CUDA default) it
  // is within 1e-6 of them, and Fast's layouts agree with each other bit for bit.
  using pcl::multigpu::SmoothRowLayout;
  Cloud c = noisySphere (30000, 0.01f, 21);
  for (std::size_t i = 0; i < 30; ++i) c[3 * (911 * i + 3)] = NAN;
  const Cloud cpu = smoothedWith (c, DevicePool::create ("cpu"), SmoothRowLayout::Automatic);
  double moved = 0;
  for (std::size_t t = 0; t < c.size (); ++t)
    if (std::isfinite (c[t])) moved = std::max (moved, std::abs (double (cpu[t]) - c[t]));
  EXPECT_GT (moved, 1e-3);
  for (SmoothRowLayout layout : {SmoothRowLayout::Automatic, SmoothRowLayout::Packed}) {
    const Cloud got = smoothedWith (c, pool_, layout);
    EXPECT_EQ (0, std::memcmp (cpu.data (), got.data (), c.size () * sizeof (float))) << "layout " << static_cast<int> (layout);
  }
  if (!pool_->device (0).isCuda ()) return;
  const Cloud fast = smoothedWith (c, pool_, SmoothRowLayout::Automatic, pcl::multigpu::SmoothArithmetic::Fast);
  const Cloud fast_packed = smoothedWith (c, pool_, SmoothRowLayout::Packed, pcl::multigpu::SmoothArithmetic::Fast);
  EXPECT_EQ (0, std::memcmp (fast.data (), fast_packed.data (), c.size () * sizeof (float)));
  double off = 0;
  for (std::size_t t = 0; t < c.size (); ++t)
    if (std::isfinite (c[t])) off = std::max (off, std::abs (double (fast[t]) - cpu[t]));
  EXPECT_LT (off, 1e-6);
}

TEST_P (Smoothing, PassesAgreeOnEveryRowLength)
{
  // One pass over rows of 0 to 127 entries in no order, a seventh of them wide (an entry 40,000 positions
  // away), on random points, weighted (sigma 0.05) and uniform: this backend in each of its layouts writes
  // the CPU backend's bits.
  namespace d = pcl::multigpu::detail;
  using pcl::multigpu::SmoothRowLayout;
  std::mt19937 rng (8);
  const std::size_t begin = 300, rows = 3000, n = 100000;
  std::vector<std::int64_t> off;
  std::vector<std::int32_t> nbr;
  randomRows (
      rng, begin, rows, n, 250, [] (std::size_t r) { return static_cast<int> (r % 128); }, [] (std::size_t r) { return r % 7 == 0; }, off,
      nbr);
  std::uniform_real_distribution<float> u (0.f, 0.1f);
  std::vector<pcl::multigpu::SmoothPoint> P (n);
  for (auto& p : P) p = {u (rng), u (rng), u (rng), 0.f};
  DevicePool::Ptr cpu = DevicePool::create ("cpu");
  const bool cuda = pool_->device (0).isCuda ();
  for (float inv_sigma2 : {1.f / (0.05f * 0.05f), 0.f}) {
    auto run = [&] (const DevicePool& pool, std::unique_ptr<d::SmoothDevice> dev) {
      const pcl::multigpu::Device& where = pool.device (0);
      EncodedRows e;
      e.upload (*dev, where, off, nbr);
      pcl::multigpu::DeviceBuffer<pcl::multigpu::SmoothPoint> in (where, n), out (where, n);
      dev->copy (in.data (), P.data (), n * sizeof (pcl::multigpu::SmoothPoint));
      dev->copy (out.data (), P.data (), n * sizeof (pcl::multigpu::SmoothPoint));
      dev->sync ();
      e.encode (*dev, begin, rows);
      dev->pass (in.data (), out.data (), begin, begin + rows, e.hdr.data (), e.n16.data (), e.n32.data (), 0.63f, inv_sigma2);
      std::vector<pcl::multigpu::SmoothPoint> got (n);
      dev->copy (got.data (), out.data (), n * sizeof (pcl::multigpu::SmoothPoint));
      dev->sync ();
      return got;
    };
    // The same pass on a local array (SmoothDevice::LocalRows: the rows' own points, then their halo, the
    // rows renumbered): the same bits for the own points.
    auto runLocal = [&] (const DevicePool& pool, std::unique_ptr<d::SmoothDevice> dev) {
      const pcl::multigpu::Device& where = pool.device (0);
      EncodedRows e;
      e.upload (*dev, where, off, nbr);
      e.encodeLocal (*dev, where, nbr, begin, rows);
      const std::size_t m = rows + e.halo_host.size ();
      std::vector<pcl::multigpu::SmoothPoint> L (m);
      for (std::size_t j = 0; j < m; ++j) L[j] = P[e.global (j, begin, rows)];
      pcl::multigpu::DeviceBuffer<pcl::multigpu::SmoothPoint> in (where, m), out (where, m);
      dev->copy (in.data (), L.data (), m * sizeof (pcl::multigpu::SmoothPoint));
      dev->pass (in.data (), out.data (), 0, rows, e.hdr.data (), e.n16.data (), e.n32.data (), 0.63f, inv_sigma2);
      std::vector<pcl::multigpu::SmoothPoint> got (P);
      dev->copy (got.data () + begin, out.data (), rows * sizeof (pcl::multigpu::SmoothPoint));
      dev->sync ();
      return got;
    };
    const std::vector<pcl::multigpu::SmoothPoint> want = run (*cpu, d::makeCpuSmoothDevice (*cpu, 0));
    {
      const std::vector<pcl::multigpu::SmoothPoint> got = runLocal (*cpu, d::makeCpuSmoothDevice (*cpu, 0));
      EXPECT_EQ (0, std::memcmp (want.data (), got.data (), n * sizeof (pcl::multigpu::SmoothPoint))) << "local, inv_sigma2 " << inv_sigma2;
    }
    std::size_t moved = 0;
    for (std::size_t r = 0; r < rows; ++r) moved += want[begin + r].x != P[begin + r].x ? 1 : 0;
    EXPECT_GT (moved, rows / 2);
    // The reference: the same update in double, entries in any order.
    double worst = 0;
    for (std::size_t r = 0; r < rows; ++r) {
      const auto& p = P[begin + r];
      double sx = 0, sy = 0, sz = 0, sw = 0;
      for (std::int64_t e = off[r]; e < off[r + 1]; ++e) {
        const auto& q = P[static_cast<std::size_t> (nbr[e])];
        const double dx = double (q.x) - p.x, dy = double (q.y) - p.y, dz = double (q.z) - p.z;
        const double w = std::exp (-(dx * dx + dy * dy + dz * dz) * inv_sigma2);
        sx += w * dx, sy += w * dy, sz += w * dz, sw += w;
      }
      const double x = sw > 0 ? p.x + 0.63 * sx / sw : p.x;
      worst = std::max (worst, std::abs (x - want[begin + r].x));
    }
    EXPECT_LT (worst, 2e-6) << inv_sigma2;
    if (!cuda) continue;
    for (SmoothRowLayout layout : {SmoothRowLayout::Automatic, SmoothRowLayout::Packed}) {
      const std::vector<pcl::multigpu::SmoothPoint> got =
          run (*pool_, d::makeCudaSmoothDevice (*pool_, 0, layout, pcl::multigpu::SmoothArithmetic::Portable));
      EXPECT_EQ (0, std::memcmp (want.data (), got.data (), n * sizeof (pcl::multigpu::SmoothPoint)))
          << "layout " << static_cast<int> (layout) << ", inv_sigma2 " << inv_sigma2;
      const std::vector<pcl::multigpu::SmoothPoint> local =
          runLocal (*pool_, d::makeCudaSmoothDevice (*pool_, 0, layout, pcl::multigpu::SmoothArithmetic::Portable));
      EXPECT_EQ (0, std::memcmp (want.data (), local.data (), n * sizeof (pcl::multigpu::SmoothPoint)))
          << "local, layout " << static_cast<int> (layout) << ", inv_sigma2 " << inv_sigma2;
    }
  }
}

TEST_P (Smoothing, GabrielRowsFromTheWarpKnnAreTheSame)
{
  // GabrielKernel::ThreadTest and WarpTest (CUDA): the rows from the warp kNN's lists, then the test by a
  // thread or a warp a point, against ThreadSearch, the thread-a-point search and test (the portable
  // functor): the same graph, row for row (duplicates and NaN holes included), the same mean edge length.
  if (!pool_->device (0).isCuda ()) GTEST_SKIP () << "a CUDA path";
  const pcl::multigpu::GabrielKernel kernels[3] = {pcl::multigpu::GabrielKernel::ThreadSearch, pcl::multigpu::GabrielKernel::ThreadTest,
                                                   pcl::multigpu::GabrielKernel::WarpTest};
  const Cloud c = withDuplicatesAndHoles (noisySphere (20000, 0.01f, 12));
  for (int k : {10, 31, 40, 100}) {
    std::vector<std::int64_t> off[3];
    std::vector<std::int32_t> nbr[3];
    double mean[3] = {0, 0, 0};
    for (int v = 0; v < 3; ++v) {
      TaubinSmoother s (pool_);
      s.setGabrielKernel (kernels[v]);
      s.build (c.data (), size (c), 12, k, 0.65f);
      s.graph (off[v], nbr[v]);
      mean[v] = s.meanEdgeLength ();
    }
    for (int v = 1; v < 3; ++v) {
      EXPECT_EQ (off[0], off[v]) << "k " << k << ", variant " << v;
      EXPECT_EQ (nbr[0], nbr[v]) << "k " << k << ", variant " << v;
      EXPECT_EQ (mean[0], mean[v]) << "k " << k << ", variant " << v;
    }
  }
}

TEST_P (Smoothing, PassesMatchADoubleReference)
{
  const Cloud c = noisySphere (2000, 0.02f, 3);
  TaubinSmoother s (pool_);
  s.build (c.data (), size (c), 12, 16, 0.65f);
  std::vector<std::int64_t> off;
  std::vector<std::int32_t> nbr;
  s.graph (off, nbr);
  const double sigma = 0.07;
  const int iterations = 4;
  s.smooth (iterations, 0.63f, -0.64f, sigma);
  Cloud got = c;
  s.result (got.data (), 12);
  // The reference: Equation 1 in double on the same graph.
  std::vector<double> P (c.begin (), c.end ()), Q (P.size ());
  for (int pass = 0; pass < 2 * iterations; ++pass) {
    const double scale = pass % 2 ? -0.64 : 0.63;
    for (std::size_t i = 0; i < size (c); ++i) {
      double acc[3] = {0, 0, 0}, sw = 0;
      for (std::int64_t e = off[i]; e < off[i + 1]; ++e) {
        const std::size_t j = static_cast<std::size_t> (nbr[static_cast<std::size_t> (e)]);
        double d[3], d2 = 0;
        for (int a = 0; a < 3; ++a) {
          d[a] = P[3 * j + a] - P[3 * i + a];
          d2 += d[a] * d[a];
        }
        const double w = std::exp (-d2 / (sigma * sigma));
        for (int a = 0; a < 3; ++a) acc[a] += w * d[a];
        sw += w;
      }
      for (int a = 0; a < 3; ++a) Q[3 * i + a] = P[3 * i + a] + (sw > 0 ? scale * acc[a] / sw : 0.0);
    }
    std::swap (P, Q);
  }
  double worst = 0;
  for (std::size_t t = 0; t < c.size (); ++t) worst = std::max (worst, std::abs (P[t] - got[t]));
  EXPECT_LT (worst, 2e-5) << "largest coordinate difference from the double reference";
  // Something moved.
  double moved = 0;
  for (std::size_t t = 0; t < c.size (); ++t) moved = std::max (moved, std::abs (double (got[t]) - c[t]));
  EXPECT_GT (moved, 1e-3);
}

TEST_P (Smoothing, EachDeviceHoldsItsShareNotTheWholeCloud)
{
  // Issue 29: a logical device keeps its own points and its halo, not the whole cloud. After build(), what
  // the smoother holds on each of D devices (DevicePool::memoryUse, less what a KnnIndex of the same
  // points holds there: the grid, still on every device) is at most 1.25 / D of what it holds on one
  // device, and smooth() allocates nothing.
  const bool cuda = pool_->device (0).isCuda ();
  const std::string one = cuda ? "cuda:" + std::to_string (pool_->device (0).ordinal) : "cpu";
  const Cloud c = noisySphere (200000, 0.01f, 9);
  auto held = [&] (const std::string& spec) {
    std::vector<std::size_t> grid, out;
    {
      DevicePool::Ptr p = DevicePool::create (spec);
      pcl::multigpu::KnnIndex index (p);
      index.build (c.data (), size (c), 12, 31);
      for (std::size_t d = 0; d < p->size (); ++d) grid.push_back (p->memoryUse (d).current);
    }
    DevicePool::Ptr p = DevicePool::create (spec);
    TaubinSmoother s (p);
    s.build (c.data (), size (c), 12, 30, 0.65f);
    p->resetMemoryPeaks ();
    s.smooth (2, 0.63f, -0.64f);
    for (std::size_t d = 0; d < p->size (); ++d) {
      const DevicePool::MemoryUse u = p->memoryUse (d);
      EXPECT_EQ (u.peak, u.current) << spec << " device " << d << ": smooth() allocated";
      EXPECT_GT (u.current, grid[d]) << spec << " device " << d;
      out.push_back (u.current - grid[d]);
    }
    return out;
  };
  const std::size_t whole = held (one)[0];
  for (const int D : {3, 4}) {
    const std::vector<std::size_t> each = held ((cuda ? one + "x" : std::string ("cpu:")) + std::to_string (D));
    for (std::size_t d = 0; d < each.size (); ++d)
      EXPECT_LE (static_cast<double> (each[d]), 1.25 * static_cast<double> (whole) / D) << D << " devices, device " << d << ": " << each[d]
                                                                                       << " bytes, one device " << whole;
  }
}

TEST_P (Smoothing, OneDeviceAndManyGiveTheSameBits)
{
  // The reference: one device of the same backend.
  const bool cuda = GetParam ().rfind ("cuda", 0) == 0;
  DevicePool::Ptr one = DevicePool::create (cuda ? "cuda:0" : "cpu");
  DevicePool::Ptr many = DevicePool::create (cuda ? "cuda:0x3" : "cpu:3");
  Cloud c = noisySphere (20000, 0.01f, 5);
  for (std::size_t i = 0; i < 20; ++i) c[3 * (977 * i + 1)] = NAN;
  const Cloud a = smoothed (c, one, 30, 0.65f, 7);
  for (int variant = 0; variant < 3; ++variant) {
    DevicePool::Ptr pool = variant == 0 ? pool_ : many;
    TaubinSmoother s (pool);
    s.setStagedExchange (variant == 2); // through pinned host memory, as between GPUs without peer access
    s.build (c.data (), size (c), 12, 30, 0.65f);
    s.smooth (3, 0.63f, -0.64f); // in two calls: the exchange state carries over
    s.smooth (4, 0.63f, -0.64f);
    Cloud b = c;
    s.result (b.data (), 12);
    EXPECT_EQ (0, std::memcmp (a.data (), b.data (), a.size () * sizeof (float))) << pool->describe () << " variant " << variant;
    if (pool->size () > 1) {
      EXPECT_EQ (s.timings ().staged, variant == 2);
      EXPECT_GT (s.timings ().halo_points, 0u);
      EXPECT_LT (s.timings ().halo_points, size (c) / 2) << "the exchange should be a small part of the cloud";
    }
    // NaN points untouched.
    for (std::size_t i = 0; i < 20; ++i) EXPECT_TRUE (std::isnan (b[3 * (977 * i + 1)]));
    // reset() starts over.
    s.reset ();
    s.smooth (7, 0.63f, -0.64f);
    s.result (b.data (), 12);
    EXPECT_EQ (0, std::memcmp (a.data (), b.data (), a.size () * sizeof (float))) << pool->describe () << " after reset()";
  }
}

TEST_P (Smoothing, NoisySurfacesGetCloserWithoutShrinking)
{
  for (const Surface& surf : kSurfaces)
    for (double fraction : {0.005, 0.02}) {
      // 2400 points per unit area: 30000 on the unit sphere.
      const Cloud c = noisySurface (surf, static_cast<std::size_t> (2400 * surf.area), fraction * surf.size, 17);
      double rms0, mean0, rms1, mean1;
      surfaceError (surf, c, rms0, mean0);
      const Cloud out = smoothed (c, pool_, 40, 0.65f, 100);
      surfaceError (surf, out, rms1, mean1);
      const double shrink = std::abs (mean1 - mean0) / surf.feature;
      std::printf ("[ info     ] %s, noise %.1f%% of the size: RMS distance %.5f -> %.5f (%.1fx), shrinkage %.3f%%\n",
                   surf.name, 100 * fraction, rms0, rms1, rms0 / rms1, 100 * shrink);
      EXPECT_GE (rms0 / rms1, 3.0) << surf.name << " noise " << fraction;
      EXPECT_LE (shrink, 0.01) << surf.name << " noise " << fraction;
    }
}

TEST_P (Smoothing, CubeEdgesStaySharperThanAKnnLaplacian)
{
  // A cube [-1, 1]^3 sampled on its faces, noise 0.5% of the side; error near the edges after smoothing
  // with the elliptic Gabriel Taubin filter and with a uniform-weight Laplacian over the k nearest.
  const std::size_t n = 30000;
  std::mt19937 rng (23);
  std::uniform_real_distribution<double> u (-1.0, 1.0);
  std::normal_distribution<double> g (0.0, 0.01);
  Cloud c (3 * n);
  std::vector<char> near_edge (n, 0);
  for (std::size_t i = 0; i < n; ++i) {
    double p[3] = {u (rng), u (rng), u (rng)};
    const int face = static_cast<int> (rng () % 6);
    p[face / 2] = face % 2 ? 1.0 : -1.0;
    int close = 0;
    for (int a = 0; a < 3; ++a) close += std::abs (p[a]) > 0.9 ? 1 : 0;
    near_edge[i] = close >= 2;
    for (int a = 0; a < 3; ++a) c[3 * i + a] = static_cast<float> (p[a] + g (rng));
  }
  auto cubeDistance = [] (const float* q) {
    double out2 = 0, in = 1e9;
    for (int a = 0; a < 3; ++a) {
      const double e = std::abs (q[a]) - 1.0;
      if (e > 0) out2 += e * e;
      in = std::min (in, -e);
    }
    return out2 > 0 ? std::sqrt (out2) : in;
  };
  auto edgeRms = [&] (const Cloud& x) {
    double s = 0;
    std::size_t m = 0;
    for (std::size_t i = 0; i < n; ++i)
      if (near_edge[i]) {
        const double d = cubeDistance (&x[3 * i]);
        s += d * d;
        ++m;
      }
    return std::sqrt (s / static_cast<double> (m));
  };
  const int k = 40, iterations = 30;
  const Cloud egt = smoothed (c, pool_, k, 0.65f, iterations);
  // The uniform-weight kNN Laplacian, Taubin's lambda|mu, in double.
  pcl::multigpu::KnnIndex index (pool_);
  index.build (c.data (), n, 12, k + 1);
  pcl::multigpu::KnnResult knn;
  index.selfKnn (k + 1, knn);
  std::vector<double> P (c.begin (), c.end ()), Q (P.size ());
  for (int pass = 0; pass < 2 * iterations; ++pass) {
    const double scale = pass % 2 ? -0.64 : 0.63;
    for (std::size_t i = 0; i < n; ++i) {
      double acc[3] = {0, 0, 0};
      int m = 0;
      for (int e = 0; e < knn.k; ++e) {
        const std::int32_t j = knn.row (i)[e];
        if (j < 0 || static_cast<std::size_t> (j) == i) continue;
        for (int a = 0; a < 3; ++a) acc[a] += P[3 * static_cast<std::size_t> (j) + a] - P[3 * i + a];
        ++m;
      }
      for (int a = 0; a < 3; ++a) Q[3 * i + a] = P[3 * i + a] + (m ? scale * acc[a] / m : 0.0);
    }
    std::swap (P, Q);
  }
  const Cloud lap (P.begin (), P.end ());
  const double e0 = edgeRms (c), e_egt = edgeRms (egt), e_lap = edgeRms (lap);
  std::printf ("[ info     ] cube, RMS distance near the edges: noisy %.5f, elliptic Gabriel Taubin %.5f, uniform kNN "
               "Laplacian %.5f\n",
               e0, e_egt, e_lap);
  EXPECT_LT (e_egt, e_lap);
  EXPECT_LT (e_egt, e0);
}

TEST_P (Smoothing, BadAndDegenerateInput)
{
  TaubinSmoother s (pool_);
  // Empty, all-NaN, a single point, fewer points than k.
  Cloud empty;
  s.build (empty.data (), 0, 12, 40, 0.65f);
  EXPECT_NO_THROW (s.smooth (5, 0.63f, -0.64f));
  EXPECT_NO_THROW (s.result (empty.data (), 12));
  Cloud nan (30, NAN);
  s.build (nan.data (), 10, 12, 40, 0.65f);
  s.smooth (5, 0.63f, -0.64f);
  s.result (nan.data (), 12);
  for (float v : nan) EXPECT_TRUE (std::isnan (v));
  Cloud one = {1.f, 2.f, 3.f};
  s.build (one.data (), 1, 12, 40, 0.65f);
  s.smooth (5, 0.63f, -0.64f);
  s.result (one.data (), 12);
  EXPECT_EQ (one, (Cloud{1.f, 2.f, 3.f}));
  Cloud few = noisySphere (12, 0.f, 2);
  s.build (few.data (), 12, 12, 40, 0.65f);
  EXPECT_EQ (s.validSize (), 12u);
  EXPECT_GT (s.edges (), 0u);
  EXPECT_NO_THROW (s.smooth (2, 0.63f, -0.64f));
  // Bad arguments.
  EXPECT_THROW (s.build (few.data (), 12, 12, 0, 0.65f), pcl::multigpu::InvalidArgument);
  EXPECT_THROW (s.build (few.data (), 12, 12, 128, 0.65f), pcl::multigpu::InvalidArgument);
  EXPECT_THROW (s.build (few.data (), 12, 12, 10, 0.f), pcl::multigpu::InvalidArgument);
  EXPECT_THROW (s.build (few.data (), 12, 12, 10, 1.5f), pcl::multigpu::InvalidArgument);
  s.build (few.data (), 12, 12, 10, 0.65f);
  EXPECT_THROW (s.smooth (-1, 0.63f, -0.64f), pcl::multigpu::InvalidArgument);
  EXPECT_THROW (s.smooth (1, 0.63f, -0.64f, -1.0), pcl::multigpu::InvalidArgument);
  EXPECT_THROW (s.smooth (1, NAN, -0.64f), pcl::multigpu::InvalidArgument);
  // Every point twice: the copies get the same neighbourhood and stay together.
  Cloud twice = noisySphere (3000, 0.01f, 8);
  twice.insert (twice.end (), twice.begin (), twice.end ());
  const Cloud t = smoothed (twice, pool_, 20, 0.65f, 10);
  for (std::size_t i = 0; i < 3000; ++i)
    for (int a = 0; a < 3; ++a) ASSERT_EQ (t[3 * i + a], t[3 * (i + 3000) + a]) << "point " << i;
  // Far from the origin (10 km): as good as at the origin.
  for (float offset : {0.f, 1e4f}) {
    const Cloud c = noisySphere (20000, 0.01f, 9, offset);
    const Cloud out = smoothed (c, pool_, 40, 0.65f, 50);
    double before = 0, after = 0;
    for (std::size_t i = 0; i < size (c); ++i) {
      auto r = [&] (const Cloud& x) {
        const double dx = double (x[3 * i]) - offset, dy = double (x[3 * i + 1]) - offset, dz = x[3 * i + 2];
        return std::sqrt (dx * dx + dy * dy + dz * dz) - 1.0;
      };
      before += r (c) * r (c);
      after += r (out) * r (out);
    }
    EXPECT_GE (std::sqrt (before / after), 3.0) << "offset " << offset;
  }
}

TEST_P (Smoothing, ProgressIsReported)
{
  const Cloud c = noisySphere (5000, 0.01f, 4);
  TaubinSmoother s (pool_);
  s.build (c.data (), size (c), 12, 20, 0.65f);
  std::vector<int> seen;
  s.smooth (250, 0.63f, -0.64f, 0.0, [&] (int done, int total) {
    EXPECT_EQ (total, 250);
    seen.push_back (done);
  });
  ASSERT_FALSE (seen.empty ());
  EXPECT_EQ (seen.back (), 250);
  EXPECT_GE (seen.size (), 50u);
  for (std::size_t i = 1; i < seen.size (); ++i) EXPECT_GT (seen[i], seen[i - 1]);
  EXPECT_EQ (s.timings ().passes, 500u);
}

TEST_P (Smoothing, PclFilterKeepsFieldsAndLayout)
{
  // An organized 120 x 100 RGB cloud of a noisy bump, with NaN holes.
  pcl::PointCloud<pcl::PointXYZRGB>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZRGB> (120, 100));
  std::mt19937 rng (31);
  std::normal_distribution<float> g (0.f, 0.01f);
  for (std::size_t r = 0; r < cloud->height; ++r)
    for (std::size_t col = 0; col < cloud->width; ++col) {
      pcl::PointXYZRGB& p = (*cloud) (col, r);
      p.x = -1.f + 2.f * col / 119.f;
      p.y = -1.f + 2.f * r / 99.f;
      p.z = static_cast<float> (bumpHeight (p.x, p.y)) + g (rng);
      p.r = static_cast<std::uint8_t> (col);
      p.g = static_cast<std::uint8_t> (r);
      p.b = 7;
      if ((r * 131 + col) % 97 == 0) p.x = p.y = p.z = std::numeric_limits<float>::quiet_NaN ();
    }
  cloud->is_dense = false;
  pcl::multigpu::GabrielTaubinFilter<pcl::PointXYZRGB> f;
  f.setDevicePool (pool_);
  f.setInputCloud (cloud);
  f.setIterations (20);
  int calls = 0;
  f.setProgressCallback ([&] (int, int) { ++calls; });
  pcl::PointCloud<pcl::PointXYZRGB> out;
  f.filter (out);
  ASSERT_EQ (out.width, cloud->width);
  ASSERT_EQ (out.height, cloud->height);
  EXPECT_GT (calls, 0);
  EXPECT_GT (f.getEdges (), 0u);
  EXPECT_GT (f.getSigmaUsed (), 0.0);
  double before = 0, after = 0;
  for (std::size_t i = 0; i < out.size (); ++i) {
    const auto& a = (*cloud)[i];
    const auto& b = out[i];
    EXPECT_EQ (a.rgba, b.rgba);
    if (!std::isfinite (a.x)) {
      EXPECT_TRUE (std::isnan (b.x) && std::isnan (b.y) && std::isnan (b.z));
      continue;
    }
    const double qa[3] = {a.x, a.y, a.z}, qb[3] = {b.x, b.y, b.z};
    before += bumpDistance (qa) * bumpDistance (qa);
    after += bumpDistance (qb) * bumpDistance (qb);
  }
  EXPECT_LT (after, before / 4) << "the squared error should drop";
  // With indices: only the indexed points move.
  pcl::IndicesPtr half (new pcl::Indices);
  for (std::size_t i = 0; i < cloud->size (); i += 2) half->push_back (static_cast<int> (i));
  f.setIndices (half);
  f.filter (out);
  ASSERT_EQ (out.size (), cloud->size ());
  std::size_t moved_odd = 0, moved_even = 0;
  for (std::size_t i = 0; i < out.size (); ++i) {
    const bool moved = std::isfinite ((*cloud)[i].z) && out[i].z != (*cloud)[i].z;
    (i % 2 ? moved_odd : moved_even) += moved ? 1 : 0;
  }
  EXPECT_EQ (moved_odd, 0u);
  EXPECT_GT (moved_even, out.size () / 4);
}

INSTANTIATE_TEST_SUITE_P (Backends, Smoothing, testing::Values ("cpu", "cpu:3", "cuda:0", "cuda:0x3"), specName);
