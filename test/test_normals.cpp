// MultiGpuNormalEstimation against pcl::NormalEstimation, and the eigensolver against Eigen.
#include <gtest/gtest.h>

#include <Eigen/Eigenvalues>
#include <pcl/features/normal_3d.h>
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>

#include <fstream>
#include <mutex>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "pcl/multigpu/kd_search.h"
#include "pcl/multigpu/normal_estimation.h"
#include "pcl/multigpu/normal_orientation.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/normals/normal_estimation.h"
#include "pcl_multigpu/normals/normal_kernel.h"
#include "test_common.h"

using namespace pcl_multigpu_test;
using Cloud3 = pcl::PointCloud<pcl::PointXYZ>;
using Normals = pcl::PointCloud<pcl::Normal>;

namespace {

Cloud3::Ptr
loadScan (const std::string& rel, std::string& why)
{
  const std::string path = dataPath (rel);
  Cloud3::Ptr c (new Cloud3);
  const bool ply = rel.substr (rel.size () - 4) == ".ply";
  if (path.empty () || (ply ? pcl::io::loadPLYFile (path, *c) : pcl::io::loadPCDFile (path, *c)) < 0) {
    why = noData (rel);
    return nullptr;
  }
  // PCL's PLY reader lays range_grid scans out organized, with NaN holes, yet may leave is_dense set.
  c->is_dense = std::all_of (c->begin (), c->end (), [] (const pcl::PointXYZ& p) { return pcl::isFinite (p); });
  return c;
}

TEST (Eigensolver, MatchesEigenOnRandomAndDegenerateMatrices)
{
  std::mt19937 rng (7);
  std::normal_distribution<double> g (0.0, 1.0);
  for (int t = 0; t < 20000; ++t) {
    // Random eigenvalues with a controlled gap, random rotation: covers near-planar (l0 << l1 ~ l2),
    // near-linear (l0 ~ l1 << l2) and nearly isotropic spectra.
    Eigen::Vector3d l (std::fabs (g (rng)), std::fabs (g (rng)), std::fabs (g (rng)));
    if (t % 4 == 1) l[0] *= 1e-6;
    if (t % 4 == 2) l[1] = l[0] * (1 + 1e-9);
    if (t % 4 == 3) l[2] = l[1] = l[0] * (1 + 1e-3);
    const Eigen::Matrix3d r = Eigen::Quaterniond (g (rng), g (rng), g (rng), g (rng)).normalized ().toRotationMatrix ();
    const Eigen::Matrix3d a = r * l.asDiagonal () * r.transpose ();
    const double in[6] = {a (0, 0), a (0, 1), a (0, 2), a (1, 1), a (1, 2), a (2, 2)};
    double l0, n[3], trace;
    pcl::multigpu::smallestEigen (in, l0, n, trace);
    Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es (a);
    const double ref0 = es.eigenvalues ()[0];
    // The closed form loses half the digits where two eigenvalues nearly coincide (acos near +-1):
    // still far below float precision, which is what the normals are written in.
    EXPECT_NEAR (l0, ref0, 1e-7 * es.eigenvalues ()[2] + 1e-12) << t;
    const Eigen::Vector3d v (n[0], n[1], n[2]);
    EXPECT_NEAR (v.norm (), 1.0, 1e-9);
    // The residual |A v - l0 v| is what any correct eigenvector achieves, also in degenerate cases.
    EXPECT_LT ((a * v - ref0 * v).norm (), 1e-6 * es.eigenvalues ()[2] + 1e-12) << t;
    if (es.eigenvalues ()[1] - ref0 > 1e-3 * es.eigenvalues ()[2])
      EXPECT_GT (std::fabs (v.dot (es.eigenvectors ().col (0))), 1.0 - 1e-9) << t;
  }
}

using NormalsBackend = BackendTest;

/** \brief |n . n_pcl| >= 1 - 1e-5 and curvature within 1e-4 wherever PCL's normal is finite; NaN where
 *  PCL's is NaN. */
void
expectLikePcl (const Normals& a, const Normals& b, std::size_t min_finite)
{
  ASSERT_EQ (a.size (), b.size ());
  std::size_t finite = 0;
  for (std::size_t i = 0; i < a.size (); ++i) {
    if (!std::isfinite (b[i].normal_x)) {
      if (b[i].curvature == 0.f) {
        // PCL's float covariance of nearly coincident points cancels to exactly zero and its eigen33
        // then divides by zero: NaN normal, curvature 0. The double covariance is not zero; its normal
        // is a unit vector.
        const float len = std::sqrt (a[i].normal_x * a[i].normal_x + a[i].normal_y * a[i].normal_y + a[i].normal_z * a[i].normal_z);
        EXPECT_NEAR (len, 1.f, 1e-5f) << "point " << i;
        EXPECT_LT (a[i].curvature, 1e-4f);
      } else {
        EXPECT_FALSE (std::isfinite (a[i].normal_x)) << "point " << i << " pcl " << b[i] << " ours " << a[i];
      }
      continue;
    }
    ++finite;
    const float dot = a[i].normal_x * b[i].normal_x + a[i].normal_y * b[i].normal_y + a[i].normal_z * b[i].normal_z;
    EXPECT_GE (dot, 1.f - 1e-5f) << "point " << i; // same orientation too: the viewpoint flip is PCL's
    EXPECT_NEAR (a[i].curvature, b[i].curvature, 1e-4f) << "point " << i;
  }
  EXPECT_GE (finite, min_finite);
}

TEST_P (NormalsBackend, SameAsPclOnRealScansKAndRadius)
{
  for (const char* scan : {"bunny/bun000.ply", "pcl/milk.pcd", "pcl/table_scene_mug_stereo_textured.pcd"}) {
    std::string why;
    Cloud3::Ptr cloud = loadScan (scan, why);
    if (!cloud) GTEST_SKIP () << why;
    // PCL's reference reads the same exact neighbourhoods (MultiGpuKdSearch), so only the covariance and
    // eigen arithmetic are compared; equal distances in a quantized scan would otherwise let FLANN pick
    // other k-th neighbours.
    auto tree = std::make_shared<pcl::multigpu::MultiGpuKdSearch<pcl::PointXYZ>> ();
    tree->setDevicePool (pool_);
    for (int mode = 0; mode < 2; ++mode) {
      pcl::NormalEstimation<pcl::PointXYZ, pcl::Normal> ref;
      pcl::multigpu::MultiGpuNormalEstimation<pcl::PointXYZ, pcl::Normal> mg;
      mg.setDevicePool (pool_);
      for (pcl::NormalEstimation<pcl::PointXYZ, pcl::Normal>* ne :
           {static_cast<pcl::NormalEstimation<pcl::PointXYZ, pcl::Normal>*> (&ref), static_cast<pcl::NormalEstimation<pcl::PointXYZ, pcl::Normal>*> (&mg)}) {
        ne->setInputCloud (cloud);
        ne->setSearchMethod (tree);
        if (mode == 0) ne->setKSearch (20);
        else ne->setRadiusSearch (std::string (scan).find ("table") != std::string::npos ? 0.02 : 0.004);
      }
      Normals a, b;
      mg.compute (a);
      ref.compute (b);
      expectLikePcl (a, b, 5000);
      EXPECT_EQ (a.is_dense, b.is_dense) << scan;
    }
  }
}

TEST_P (NormalsBackend, IndicesSearchSurfaceAndViewpoint)
{
  std::string why;
  Cloud3::Ptr cloud = loadScan ("pcl/milk.pcd", why);
  if (!cloud) GTEST_SKIP () << why;
  Cloud3::Ptr sparse (new Cloud3);
  pcl::IndicesPtr idx (new pcl::Indices);
  for (int i = 0; i < static_cast<int> (cloud->size ()); i += 5) {
    idx->push_back (i);
    sparse->push_back ((*cloud)[i]);
  }
  auto tree = std::make_shared<pcl::multigpu::MultiGpuKdSearch<pcl::PointXYZ>> ();
  tree->setDevicePool (pool_);
  pcl::NormalEstimation<pcl::PointXYZ, pcl::Normal> ref;
  pcl::multigpu::MultiGpuNormalEstimation<pcl::PointXYZ, pcl::Normal> mg;
  mg.setDevicePool (pool_);
  for (auto* ne : {static_cast<pcl::NormalEstimation<pcl::PointXYZ, pcl::Normal>*> (&ref), static_cast<pcl::NormalEstimation<pcl::PointXYZ, pcl::Normal>*> (&mg)}) {
    ne->setInputCloud (cloud);
    ne->setIndices (idx);
    ne->setSearchSurface (sparse); // neighbours from a sparser surface than the queries
    ne->setSearchMethod (tree);
    ne->setKSearch (12);
    ne->setViewPoint (1.f, 2.f, 3.f);
  }
  Normals a, b;
  mg.compute (a);
  ref.compute (b);
  EXPECT_EQ (a.size (), idx->size ());
  expectLikePcl (a, b, idx->size () / 2);
  for (std::size_t i = 0; i < a.size (); ++i) {
    const auto& p = (*cloud)[(*idx)[i]];
    if (std::isfinite (a[i].normal_x))
      EXPECT_GE ((1.f - p.x) * a[i].normal_x + (2.f - p.y) * a[i].normal_y + (3.f - p.z) * a[i].normal_z, 0.f);
  }
}

TEST_P (NormalsBackend, DegenerateNeighbourhoodsGiveUnitNormals)
{
  Cloud3::Ptr cloud (new Cloud3);
  for (int i = 0; i < 50; ++i) cloud->push_back (pcl::PointXYZ (0.1f * i, 0.f, 0.f));  // a line
  for (int i = 0; i < 50; ++i) cloud->push_back (pcl::PointXYZ (5.f, 5.f, 5.f));         // one spot, 50 times
  for (int i = 0; i < 100; ++i) cloud->push_back (pcl::PointXYZ (10.f + 0.1f * (i % 10), 0.1f * (i / 10), 2.f)); // a plane
  cloud->push_back (pcl::PointXYZ (std::numeric_limits<float>::quiet_NaN (), 0.f, 0.f));
  cloud->is_dense = false;
  pcl::multigpu::MultiGpuNormalEstimation<pcl::PointXYZ, pcl::Normal> mg;
  mg.setDevicePool (pool_);
  mg.setInputCloud (cloud);
  mg.setKSearch (8);
  Normals a;
  mg.compute (a);
  ASSERT_EQ (a.size (), cloud->size ());
  for (std::size_t i = 0; i < 200; ++i) {
    const float len = std::sqrt (a[i].normal_x * a[i].normal_x + a[i].normal_y * a[i].normal_y + a[i].normal_z * a[i].normal_z);
    EXPECT_NEAR (len, 1.f, 1e-5f) << i;
    EXPECT_TRUE (std::isfinite (a[i].curvature)) << i;
  }
  for (std::size_t i = 0; i < 50; ++i) EXPECT_NEAR (a[i].normal_x, 0.f, 1e-5f); // orthogonal to the line
  for (std::size_t i = 50; i < 100; ++i) EXPECT_EQ (a[i].curvature, 0.f);       // coincident points
  for (std::size_t i = 100; i < 200; ++i) EXPECT_NEAR (std::fabs (a[i].normal_z), 1.f, 1e-6f);
  EXPECT_FALSE (std::isfinite (a[200].normal_x));
  EXPECT_FALSE (a.is_dense);
}

TEST_P (NormalsBackend, SelfNormalsAreTheQueriedNormals)
{
  // The indexed points as their own queries (selfNormals) against the same points sent as queries: the
  // same neighbourhoods, so the same bits; NaN rows for the non-finite points; in chunks too.
  std::mt19937 rng (5);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  std::vector<float> pts;
  for (int i = 0; i < 6000; ++i) {
    const float x = u (rng), y = u (rng);
    pts.insert (pts.end (), {x, y, 0.2f * std::sin (3 * x) * std::cos (2 * y) + 0.002f * u (rng)});
  }
  pts[3 * 17] = std::numeric_limits<float>::quiet_NaN ();
  pts[3 * 4000 + 2] = std::numeric_limits<float>::infinity ();
  const float vp[3] = {0.f, 0.f, 10.f};
  for (std::size_t budget : {std::size_t (0), std::size_t (40000)}) {
    pcl::multigpu::KnnIndex index (pool_);
    index.setMemoryBudget (budget);
    index.build (pts.data (), pts.size () / 3, 12, 20);
    for (int k : {5, 20, 40}) {
      std::vector<float> a, b;
      pcl::multigpu::normals (index, pts.data (), pts.size () / 3, 12, k, 0.f, vp, a);
      pcl::multigpu::selfNormals (index, k, 0.f, vp, b);
      ASSERT_EQ (a.size (), b.size ());
      int differ = 0;
      for (std::size_t i = 0; i < a.size (); ++i) differ += !(a[i] == b[i] || (std::isnan (a[i]) && std::isnan (b[i])));
      EXPECT_EQ (differ, 0) << "k " << k << " budget " << budget;
      EXPECT_TRUE (std::isnan (b[4 * 17]) && std::isnan (b[4 * 4000 + 3]));
      EXPECT_TRUE (std::isfinite (b[4 * 18]));
    }
    std::vector<float> a, b; // radius neighbourhoods (k = 0)
    pcl::multigpu::normals (index, pts.data (), pts.size () / 3, 12, 0, 0.08f, vp, a);
    pcl::multigpu::selfNormals (index, 0, 0.08f, vp, b);
    int differ = 0;
    for (std::size_t i = 0; i < a.size (); ++i) differ += !(a[i] == b[i] || (std::isnan (a[i]) && std::isnan (b[i])));
    EXPECT_EQ (differ, 0) << "radius, budget " << budget;
  }
}

TEST_P (NormalsBackend, ConsistentOrientationOptionAndStandaloneClass)
{
  // A noisy sphere seen from outside, the viewpoint inside it: PCL's per-point flip turns every normal
  // inward; the consistent orientation (anchor: largest z toward +z) turns them all outward, and the
  // standalone NormalOrientation on the unoriented normals gives the same normals, bit for bit.
  std::mt19937 rng (8);
  std::normal_distribution<float> g (0.f, 1.f);
  Cloud3::Ptr cloud (new Cloud3);
  for (int i = 0; i < 20000; ++i) {
    float v[3] = {g (rng), g (rng), g (rng)};
    const float l = std::sqrt (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    const float r = 1.f + 0.002f * g (rng);
    cloud->push_back (pcl::PointXYZ (r * v[0] / l, r * v[1] / l, r * v[2] / l));
  }
  (*cloud)[11].x = std::numeric_limits<float>::quiet_NaN ();
  auto outward = [&] (const Normals& n) {
    std::size_t ok = 0, total = 0;
    for (std::size_t i = 0; i < n.size (); ++i) {
      if (!std::isfinite (n[i].normal_x)) continue;
      ++total;
      const auto& p = (*cloud)[i];
      ok += p.x * n[i].normal_x + p.y * n[i].normal_y + p.z * n[i].normal_z > 0.f;
    }
    return total ? double (ok) / double (total) : 0.0;
  };
  pcl::multigpu::MultiGpuNormalEstimation<pcl::PointXYZ, pcl::Normal> ne;
  ne.setDevicePool (pool_);
  ne.setInputCloud (cloud);
  ne.setKSearch (20);
  ne.setViewPoint (0.f, 0.f, 0.f);
  Normals flipped, oriented;
  ne.compute (flipped);
  EXPECT_LT (outward (flipped), 0.001); // toward the centre
  EXPECT_TRUE (ne.getOrientationResult ().flipped.empty ());
  ne.setConsistentOrientation (true);
  ne.compute (oriented);
  EXPECT_GE (outward (oriented), 0.999);
  EXPECT_EQ (ne.getOrientationResult ().components, 1u);
  EXPECT_TRUE (std::isnan (oriented[11].normal_x));
  for (std::size_t i = 0; i < cloud->size (); ++i)
    if (std::isfinite (oriented[i].curvature)) ASSERT_EQ (oriented[i].curvature, flipped[i].curvature) << i; // untouched
  pcl::multigpu::NormalOrientation<pcl::PointXYZ, pcl::Normal> orient;
  orient.setDevicePool (pool_);
  orient.setInputCloud (cloud);
  Normals standalone = flipped;
  ASSERT_TRUE (orient.orient (standalone));
  std::size_t differ = 0;
  for (std::size_t i = 0; i < cloud->size (); ++i)
    for (int a = 0; a < 3; ++a)
      differ += !(standalone[i].normal[a] == oriented[i].normal[a] || (std::isnan (standalone[i].normal[a]) && std::isnan (oriented[i].normal[a])));
  EXPECT_EQ (differ, 0u);
  EXPECT_EQ (orient.getResult ().tree_edges, ne.getOrientationResult ().tree_edges);
  // A viewpoint anchor far above: the same outward result (the top's normal points up, toward it).
  orient.setViewPoint (0.f, 0.f, 50.f);
  Normals vp = flipped;
  ASSERT_TRUE (orient.orient (vp));
  EXPECT_GE (outward (vp), 0.999);
  // Bad input: an error, the normals untouched.
  Normals short_one (10, 1, pcl::Normal (0.f, 0.f, 1.f));
  EXPECT_FALSE (orient.orient (short_one));
  EXPECT_EQ (short_one[0].normal_z, 1.f);
  pcl::multigpu::NormalOrientation<pcl::PointXYZ, pcl::Normal> none;
  EXPECT_FALSE (none.orient (short_one));
}

/** \brief The (done, total) calls of a progress callback, as they came (it may be called from the pool's
 *  threads: recorded under a lock). */
struct ProgressLog
{
  std::mutex mutex;
  std::vector<std::pair<std::size_t, std::size_t>> calls;
  pcl::multigpu::NormalsProgress
  callback ()
  {
    return [this] (std::size_t done, std::size_t total) {
      std::lock_guard<std::mutex> lock (mutex);
      calls.emplace_back (done, total);
    };
  }
  /** \brief Several calls, each of total, done never decreasing, the last done == total. */
  void
  expectUpTo (std::size_t total, const std::string& what) const
  {
    ASSERT_GE (calls.size (), 2u) << what;
    for (std::size_t i = 0; i < calls.size (); ++i) {
      EXPECT_EQ (calls[i].second, total) << what << " call " << i;
      if (i > 0) EXPECT_GE (calls[i].first, calls[i - 1].first) << what << " call " << i;
    }
    EXPECT_EQ (calls.back ().first, total) << what;
  }
};

bool
sameBits (const std::vector<float>& a, const std::vector<float>& b)
{
  if (a.size () != b.size ()) return false;
  for (std::size_t i = 0; i < a.size (); ++i)
    if (!(a[i] == b[i] || (std::isnan (a[i]) && std::isnan (b[i])))) return false;
  return true;
}

TEST_P (NormalsBackend, ProgressCallbackCountsUpAndChangesNothing)
{
  // 140k queries: with a callback they go in chunks (of 65536 at least), each told; the rows are those
  // of the call without one, bit for bit, on every entry point and through the PCL class.
  std::mt19937 rng (11);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  const std::size_t n = 140000;
  std::vector<float> pts;
  for (std::size_t i = 0; i < n; ++i) {
    const float x = u (rng), y = u (rng);
    pts.insert (pts.end (), {x, y, 0.2f * std::sin (3 * x) * std::cos (2 * y) + 0.002f * u (rng)});
  }
  pts[3 * 5] = std::numeric_limits<float>::quiet_NaN ();
  const float vp[3] = {0.f, 0.f, 10.f};
  pcl::multigpu::KnnIndex index (pool_);
  index.build (pts.data (), n, 12, 10);
  {
    std::vector<float> plain, told;
    ProgressLog log;
    pcl::multigpu::normals (index, pts.data (), n, 12, 10, 0.f, vp, plain);
    pcl::multigpu::normals (index, pts.data (), n, 12, 10, 0.f, vp, told, log.callback ());
    log.expectUpTo (n, "normals");
    EXPECT_TRUE (sameBits (plain, told));
  }
  {
    std::vector<float> plain, told;
    ProgressLog log;
    pcl::multigpu::selfNormals (index, 10, 0.f, vp, plain);
    pcl::multigpu::selfNormals (index, 10, 0.f, vp, told, log.callback ());
    log.expectUpTo (n, "selfNormals");
    EXPECT_TRUE (sameBits (plain, told));
    pcl::multigpu::DeviceNormals dn;
    ProgressLog dlog;
    pcl::multigpu::selfNormalsOnDevices (index, 10, 0.f, vp, dn, dlog.callback ());
    dlog.expectUpTo (n, "selfNormalsOnDevices");
    std::vector<float> down;
    dn.toHost (down);
    EXPECT_TRUE (sameBits (plain, down));
  }
  // The PCL class, its normals and (in one pass with them) their orientation's steps.
  Cloud3::Ptr cloud (new Cloud3);
  for (std::size_t i = 0; i < n; ++i) cloud->push_back (pcl::PointXYZ (pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]));
  pcl::multigpu::MultiGpuNormalEstimation<pcl::PointXYZ, pcl::Normal> ne;
  ne.setDevicePool (pool_);
  ne.setInputCloud (cloud);
  ne.setKSearch (10);
  Normals plain, told;
  ne.compute (plain);
  ProgressLog log;
  ne.setProgressCallback (log.callback ());
  ne.compute (told);
  log.expectUpTo (n, "MultiGpuNormalEstimation");
  ASSERT_EQ (plain.size (), told.size ());
  std::size_t differ = 0;
  for (std::size_t i = 0; i < n; ++i)
    for (int a = 0; a < 4; ++a) {
      const float x = a < 3 ? plain[i].normal[a] : plain[i].curvature, y = a < 3 ? told[i].normal[a] : told[i].curvature;
      differ += !(x == y || (std::isnan (x) && std::isnan (y)));
    }
  EXPECT_EQ (differ, 0u);
  std::vector<std::string> steps;
  pcl::multigpu::OrientationOptions o;
  o.progress = [&steps] (const char* step, std::size_t, std::size_t) {
    if (steps.empty () || steps.back () != step) steps.push_back (step);
  };
  ne.setConsistentOrientation (true, o);
  log.calls.clear ();
  Normals oriented;
  ne.compute (oriented);
  log.expectUpTo (n, "MultiGpuNormalEstimation with the orientation");
  EXPECT_EQ (steps, (std::vector<std::string>{"graph", "forest"})); // the normals' step went to the class's callback
  ne.setProgressCallback (nullptr);
  ne.setConsistentOrientation (true);
  Normals oriented_plain;
  ne.compute (oriented_plain);
  differ = 0;
  for (std::size_t i = 0; i < n; ++i)
    for (int a = 0; a < 4; ++a) {
      const float x = a < 3 ? oriented_plain[i].normal[a] : oriented_plain[i].curvature, y = a < 3 ? oriented[i].normal[a] : oriented[i].curvature;
      differ += !(x == y || (std::isnan (x) && std::isnan (y)));
    }
  EXPECT_EQ (differ, 0u);
}

INSTANTIATE_TEST_SUITE_P (Backends, NormalsBackend, testing::ValuesIn (backendSpecs ()), specName);

} // namespace
