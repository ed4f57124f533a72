// MultiGpuCorrespondenceEstimation against pcl::registration::CorrespondenceEstimation, and inside a stock ICP.
#include <gtest/gtest.h>

#include <pcl/common/transforms.h>
#include <pcl/io/pcd_io.h>
#include <pcl/filters/filter.h>
#include <pcl/io/ply_io.h>
#include <pcl/registration/icp.h>

#include <chrono>
#include <fstream>
#include <random>
#include <set>

#include "pcl/multigpu/correspondence_estimation.h"
#include "pcl/multigpu/icp.h"
#include "pcl_multigpu/icp/icp_engine.h"
#include "test_common.h"

using namespace pcl_multigpu_test;
using Cloud3 = pcl::PointCloud<pcl::PointXYZ>;

namespace {

Cloud3::Ptr
load (const std::string& rel)
{
  const std::string path = dataPath (rel);
  Cloud3::Ptr c (new Cloud3);
  return !path.empty () && pcl::io::loadPCDFile (path, *c) == 0 ? c : nullptr;
}

class RegistrationBackend : public BackendTest
{
protected:
  void
  SetUp () override
  {
    BackendTest::SetUp ();
    if (IsSkipped ()) return;
    src_ = load ("pcl/bun0.pcd");
    tgt_ = load ("pcl/bun4.pcd");
    if (!src_ || !tgt_) GTEST_SKIP () << noData ("pcl/bun0.pcd, pcl/bun4.pcd");
  }
  Cloud3::Ptr src_, tgt_;
};

void
expectSame (const pcl::Correspondences& a, const pcl::Correspondences& b)
{
  ASSERT_EQ (a.size (), b.size ());
  for (std::size_t i = 0; i < a.size (); ++i) {
    EXPECT_EQ (a[i].index_query, b[i].index_query);
    EXPECT_EQ (a[i].index_match, b[i].index_match);
    EXPECT_EQ (a[i].distance, b[i].distance);
  }
}

TEST_P (RegistrationBackend, SameCorrespondencesAsPcl)
{
  for (bool subset : {false, true}) {
    pcl::registration::CorrespondenceEstimation<pcl::PointXYZ, pcl::PointXYZ> ref;
    pcl::multigpu::MultiGpuCorrespondenceEstimation<pcl::PointXYZ, pcl::PointXYZ> mg;
    mg.setDevicePool (pool_);
    pcl::IndicesPtr si (new pcl::Indices), ti (new pcl::Indices);
    for (int i = 0; i < static_cast<int> (src_->size ()); i += 2) si->push_back (i);
    for (int i = 1; i < static_cast<int> (tgt_->size ()); i += 2) ti->push_back (i);
    for (pcl::registration::CorrespondenceEstimation<pcl::PointXYZ, pcl::PointXYZ>* ce :
         {&ref, static_cast<pcl::registration::CorrespondenceEstimation<pcl::PointXYZ, pcl::PointXYZ>*> (&mg)}) {
      ce->setInputSource (src_);
      ce->setInputTarget (tgt_);
      if (subset) {
        ce->setIndicesSource (si);
        ce->setIndicesTarget (ti);
      }
    }
    for (double max_d : {0.005, 0.02, std::numeric_limits<double>::max ()}) {
      pcl::Correspondences a, b, ra, rb;
      mg.determineCorrespondences (a, max_d);
      ref.determineCorrespondences (b, max_d);
      expectSame (a, b);
      mg.determineReciprocalCorrespondences (ra, max_d);
      ref.determineReciprocalCorrespondences (rb, max_d);
      expectSame (ra, rb);
      if (max_d > 0.01) EXPECT_GT (b.size (), 0u);
    }
  }
}

TEST_P (RegistrationBackend, BidirectionalIsTheUnionOfBothDirections)
{
  pcl::multigpu::MultiGpuCorrespondenceEstimation<pcl::PointXYZ, pcl::PointXYZ> mg;
  mg.setDevicePool (pool_);
  mg.setBidirectional (true);
  mg.setInputSource (src_);
  mg.setInputTarget (tgt_);
  pcl::registration::CorrespondenceEstimation<pcl::PointXYZ, pcl::PointXYZ> fwd, bwd;
  fwd.setInputSource (src_);
  fwd.setInputTarget (tgt_);
  bwd.setInputSource (tgt_);
  bwd.setInputTarget (src_);
  for (double max_d : {0.005, 0.02}) {
    pcl::Correspondences got, a, b;
    mg.determineCorrespondences (got, max_d);
    fwd.determineCorrespondences (a, max_d);
    bwd.determineCorrespondences (b, max_d);
    std::set<std::pair<int, int>> expect;
    for (const auto& c : a) expect.emplace (c.index_query, c.index_match);
    for (const auto& c : b) expect.emplace (c.index_match, c.index_query); // reversed: (source, target)
    std::set<std::pair<int, int>> have;
    for (const auto& c : got) have.emplace (c.index_query, c.index_match);
    EXPECT_EQ (have.size (), got.size ()); // no duplicates
    EXPECT_EQ (have, expect);
    EXPECT_GT (got.size (), a.size ());
  }
  // In MultiGpuIcp: converges, and the source's search follows the moving source (same transform as a
  // fresh run).
  auto align = [&] () {
    pcl::multigpu::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> icp;
    icp.setDevicePool (pool_);
    icp.setUseBidirectionalCorrespondences (true);
    icp.setInputSource (src_);
    icp.setInputTarget (tgt_);
    icp.setMaximumIterations (50);
    icp.setMaxCorrespondenceDistance (0.05);
    icp.setTransformationEpsilon (1e-8);
    Cloud3 out;
    icp.align (out);
    EXPECT_TRUE (icp.hasConverged ());
    EXPECT_TRUE (icp.usedDeviceLoop ());
    return Eigen::Matrix4f (icp.getFinalTransformation ());
  };
  const Eigen::Matrix4f t1 = align (), t2 = align ();
  EXPECT_EQ (t1, t2);
  // (On this partial-overlap pair it settles 0.019 away from one-way ICP's answer, in matrix entries:
  // a different objective, so no closeness is asserted; scans with ground-truth poses will score it.)
}

TEST_P (RegistrationBackend, StockIcpWithItGivesTheSameTransform)
{
  auto align = [&] (bool multigpu, bool reciprocal) {
    pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ> icp;
    std::shared_ptr<pcl::multigpu::MultiGpuCorrespondenceEstimation<pcl::PointXYZ, pcl::PointXYZ>> ce;
    if (multigpu) {
      ce = std::make_shared<pcl::multigpu::MultiGpuCorrespondenceEstimation<pcl::PointXYZ, pcl::PointXYZ>> ();
      ce->setDevicePool (pool_);
      icp.setCorrespondenceEstimation (ce);
    }
    icp.setInputSource (src_);
    icp.setInputTarget (tgt_);
    icp.setUseReciprocalCorrespondences (reciprocal);
    icp.setMaximumIterations (50);
    icp.setMaxCorrespondenceDistance (0.05);
    icp.setTransformationEpsilon (1e-8);
    Cloud3 out;
    icp.align (out);
    EXPECT_TRUE (icp.hasConverged ());
    // One batch per iteration (two when reciprocal): the device path ran, not a search per point.
    if (ce) {
      EXPECT_GT (ce->batches (), 0u);
      if (reciprocal) EXPECT_EQ (ce->batches () % 2, 0u);
    }
    return Eigen::Matrix4f (icp.getFinalTransformation ());
  };
  for (bool reciprocal : {false, true}) {
    const Eigen::Matrix4f a = align (true, reciprocal), b = align (false, reciprocal);
    EXPECT_LT ((a - b).cwiseAbs ().maxCoeff (), 1e-6f) << a << "\n" << b;
  }
}


} // namespace

namespace {

TEST_P (RegistrationBackend, MultiGpuIcpMatchesPclIcp)
{
  for (bool reciprocal : {false, true}) {
    pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ> ref;
    pcl::multigpu::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> mg;
    mg.setDevicePool (pool_);
    EXPECT_EQ (mg.getClassName (), "MultiGpuIcp");
    for (pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ>* icp :
         {&ref, static_cast<pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ>*> (&mg)}) {
      icp->setInputSource (src_);
      icp->setInputTarget (tgt_);
      icp->setUseReciprocalCorrespondences (reciprocal);
      icp->setMaximumIterations (50);
      icp->setMaxCorrespondenceDistance (0.05);
      icp->setTransformationEpsilon (1e-8);
      Cloud3 out;
      icp->align (out);
      EXPECT_TRUE (icp->hasConverged ());
    }
    const Eigen::Matrix4f a = mg.getFinalTransformation (), b = ref.getFinalTransformation ();
    // PCL's SVD runs in float, ours in double: agreement to float rounding of a converged ICP.
    EXPECT_LT ((a - b).cwiseAbs ().maxCoeff (), 1e-4f) << a << "\n" << b;
    EXPECT_TRUE (mg.usedDeviceLoop ());
    EXPECT_EQ (mg.iterationTimes ().size (), static_cast<std::size_t> (mg.iterations ()));
    // The target's grid: built once, by setInputTarget, whatever align() and its iterations do.
    auto tree = std::dynamic_pointer_cast<pcl::multigpu::MultiGpuKdSearch<pcl::PointXYZ>> (mg.getSearchMethodTarget ());
    ASSERT_TRUE (tree);
    Cloud3 again;
    mg.align (again);
    EXPECT_EQ (tree->builds (), 1u);
    EXPECT_EQ (Eigen::Matrix4f (mg.getFinalTransformation ()), a);
    EXPECT_NEAR (mg.getFitnessScoreFast (), mg.getFitnessScore (), 1e-9);
    EXPECT_NEAR (mg.getFitnessScoreFast (0.0001), mg.getFitnessScore (0.0001), 1e-9);
  }
}

} // namespace

namespace {
INSTANTIATE_TEST_SUITE_P (Backends, RegistrationBackend, testing::ValuesIn (backendSpecs ()), specName);
} // namespace

// ---------------------------------------------------------------------------------------------------
// The device loop against ground truth, across splits, far from the origin, and on degenerate input.
namespace {

using Mat4 = Eigen::Matrix4d;
using pcl::multigpu::DevicePool;

/** \brief The device loop on generated pairs (no data set needed) and on the bunny scans. */
class IcpBackend : public BackendTest
{};

/** \brief A wavy patch over [-1, 1]^2 (diagonal ~2.9), n points, seeded. */
Cloud3::Ptr
wavyPatch (std::size_t n, std::uint32_t seed)
{
  std::mt19937 rng (seed);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  Cloud3::Ptr c (new Cloud3);
  c->resize (n);
  for (auto& p : *c) {
    const float x = u (rng), y = u (rng);
    p = pcl::PointXYZ (x, y, 0.15f * std::sin (3.f * x) * std::cos (2.f * y) + 0.1f * x * x - 0.08f * y * x * x);
  }
  return c;
}

Mat4
rigid (double angle_deg, const Eigen::Vector3d& axis, const Eigen::Vector3d& t, const Eigen::Vector3d& about = Eigen::Vector3d::Zero ())
{
  Mat4 m = Mat4::Identity ();
  const Eigen::Matrix3d r = Eigen::AngleAxisd (angle_deg * M_PI / 180.0, axis.normalized ()).toRotationMatrix ();
  m.topLeftCorner<3, 3> () = r;
  m.block<3, 1> (0, 3) = t + about - r * about;
  return m;
}

/** \brief Rotation (degrees) and translation between two rigid transforms. */
void
poseError (const Mat4& a, const Mat4& b, double& deg, double& dist)
{
  const Mat4 d = a.inverse () * b;
  deg = std::acos (std::min (1.0, std::max (-1.0, 0.5 * (d.topLeftCorner<3, 3> ().trace () - 1.0)))) * 180.0 / M_PI;
  dist = (a.block<3, 1> (0, 3) - b.block<3, 1> (0, 3)).norm ();
}

/** \brief Target: the patch; source: 70% of it (a corner cropped), moved by truth^-1, noise, outliers. */
void
syntheticPair (const Mat4& truth, double noise, double outliers, Cloud3::Ptr& src, Cloud3::Ptr& tgt, const Eigen::Vector3d& offset,
               std::uint32_t seed)
{
  Cloud3::Ptr a = wavyPatch (30000, seed), b = wavyPatch (30000, seed + 1);
  std::mt19937 rng (seed + 2);
  std::normal_distribution<float> g (0.f, static_cast<float> (noise));
  std::uniform_real_distribution<float> u (-1.2f, 1.2f);
  tgt.reset (new Cloud3);
  src.reset (new Cloud3);
  for (const auto& p : *a) tgt->push_back (pcl::PointXYZ (p.x + offset.x (), p.y + offset.y (), p.z + offset.z ()));
  const Mat4 inv = truth.inverse ();
  for (const auto& p : *b) {
    if (p.x > 0.2f && p.y > 0.2f) continue; // ~16% cropped ...
    if (p.x < -0.6f) continue;              // ... and 20% more: ~30% in all
    Eigen::Vector4d q (p.x + offset.x () + g (rng), p.y + offset.y () + g (rng), p.z + offset.z () + g (rng), 1.0);
    q = inv * q;
    src->push_back (pcl::PointXYZ (static_cast<float> (q.x ()), static_cast<float> (q.y ()), static_cast<float> (q.z ())));
  }
  const std::size_t n_out = static_cast<std::size_t> (outliers * src->size ());
  for (std::size_t i = 0; i < n_out; ++i) {
    Eigen::Vector4d q (u (rng) + offset.x (), u (rng) + offset.y (), 0.5 * u (rng) + offset.z (), 1.0);
    q = inv * q;
    src->push_back (pcl::PointXYZ (static_cast<float> (q.x ()), static_cast<float> (q.y ()), static_cast<float> (q.z ())));
  }
}

Mat4
alignDevice (DevicePool::Ptr pool, const Cloud3::Ptr& src, const Cloud3::Ptr& tgt, int mode, bool plane, double max_d, int iters = 60,
             const Mat4& guess = Mat4::Identity (), bool* converged = nullptr)
{
  pcl::multigpu::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> icp;
  icp.setDevicePool (pool);
  icp.setInputSource (src);
  icp.setInputTarget (tgt);
  icp.setUseReciprocalCorrespondences (mode == 1);
  icp.setUseBidirectionalCorrespondences (mode == 2);
  icp.setUsePointToPlane (plane);
  icp.setMaximumIterations (iters);
  icp.setMaxCorrespondenceDistance (max_d);
  icp.setTransformationEpsilon (1e-10);
  icp.setEuclideanFitnessEpsilon (1e-12);
  Cloud3 out;
  icp.align (out, guess.cast<float> ());
  EXPECT_TRUE (icp.usedDeviceLoop ());
  if (converged) *converged = icp.hasConverged ();
  return icp.getFinalTransformation ().cast<double> ();
}

/** \brief The same one-way ICP, from the same guess, by pcl::IterativeClosestPoint (b) and MultiGpuIcp (a),
 *  with the time of each printed. */
void
alignBoth (DevicePool::Ptr pool, const Cloud3::Ptr& src, const Cloud3::Ptr& tgt, const Mat4& guess, int iterations, double max_d,
           Mat4& a, Mat4& b)
{
  pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ> ref;
  pcl::multigpu::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> mg;
  mg.setDevicePool (pool);
  for (pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ>* icp :
       {&ref, static_cast<pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ>*> (&mg)}) {
    icp->setInputSource (src);
    icp->setInputTarget (tgt);
    icp->setMaximumIterations (iterations);
    icp->setMaxCorrespondenceDistance (max_d);
    icp->setTransformationEpsilon (1e-10);
    Cloud3 out;
    const auto t0 = std::chrono::steady_clock::now ();
    icp->align (out, guess.cast<float> ());
    std::printf ("[ info     ] %s: %.0f ms\n", icp->getClassName ().c_str (),
                 std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t0).count ());
  }
  a = mg.getFinalTransformation ().cast<double> ();
  b = ref.getFinalTransformation ().cast<double> ();
}

} // namespace

TEST_P (RegistrationBackend, DeviceBidirectionalMatchesPclLoopWithTheSameCorrespondences)
{
  // The device loop's bidirectional pairs against PCL's loop fed by the batched bidirectional estimation.
  pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ> ref;
  auto ce = std::make_shared<pcl::multigpu::MultiGpuCorrespondenceEstimation<pcl::PointXYZ, pcl::PointXYZ>> ();
  ce->setDevicePool (pool_);
  ce->setBidirectional (true);
  ref.setCorrespondenceEstimation (ce);
  ref.setTransformationEstimation (std::make_shared<pcl::multigpu::TransformationEstimationDouble<pcl::PointXYZ, pcl::PointXYZ>> ());
  ref.setInputSource (src_);
  ref.setInputTarget (tgt_);
  ref.setMaximumIterations (50);
  ref.setMaxCorrespondenceDistance (0.05);
  ref.setTransformationEpsilon (1e-8);
  Cloud3 out;
  ref.align (out);
  pcl::multigpu::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> mg;
  mg.setDevicePool (pool_);
  mg.setUseBidirectionalCorrespondences (true);
  mg.setInputSource (src_);
  mg.setInputTarget (tgt_);
  mg.setMaximumIterations (50);
  mg.setMaxCorrespondenceDistance (0.05);
  mg.setTransformationEpsilon (1e-8);
  mg.align (out);
  EXPECT_TRUE (mg.usedDeviceLoop ());
  EXPECT_EQ (ref.hasConverged (), mg.hasConverged ());
  const Eigen::Matrix4f a = mg.getFinalTransformation (), b = ref.getFinalTransformation ();
  EXPECT_LT ((a - b).cwiseAbs ().maxCoeff (), 1e-4f) << a << "\n" << b;
}

TEST_P (IcpBackend, DeviceLoopIsTheSameOnEverySplit)
{
  const bool cuda = GetParam ().rfind ("cuda", 0) == 0;
  DevicePool::Ptr one = DevicePool::create (cuda ? "cuda:0" : "cpu");
  DevicePool::Ptr many = DevicePool::create (cuda ? "cuda:0x3" : "cpu:3");
  Cloud3::Ptr src, tgt;
  syntheticPair (rigid (8, {1, 2, 3}, {0.05, -0.02, 0.03}), 0.003, 0.05, src, tgt, Eigen::Vector3d::Zero (), 7);
  for (int mode : {0, 1, 2})
    for (bool plane : {false, true}) {
      const Mat4 a = alignDevice (one, src, tgt, mode, plane, 0.2, 15), b = alignDevice (many, src, tgt, mode, plane, 0.2, 15);
      EXPECT_EQ (a, b) << "mode " << mode << " plane " << plane;
    }
}

TEST_P (IcpBackend, PreviousMatchAsFirstBoundChangesNoStep)
{
  // IcpEngine starts each source point's search from its previous match's distance (a tight first bound):
  // every step's pairs, MSE and update must be the same bits as without it, in every mode, on one
  // device and on a split, from a far pose (long first searches) to convergence.
  const bool cuda = GetParam ().rfind ("cuda", 0) == 0;
  Cloud3::Ptr src, tgt;
  syntheticPair (rigid (12, {1, 2, 3}, {0.08, -0.03, 0.04}), 0.003, 0.05, src, tgt, Eigen::Vector3d::Zero (), 5);
  for (const char* spec : {cuda ? "cuda:0" : "cpu", cuda ? "cuda:0x3" : "cpu:3"})
    for (int mode : {0, 1, 2})
      for (bool plane : {false, true}) {
        pcl::multigpu::IcpEngine e[2];
        double T[2][16];
        for (int v = 0; v < 2; ++v) {
          e[v].setDevicePool (DevicePool::create (spec));
          e[v].setReuseMatches (v == 1);
          e[v].setTarget (reinterpret_cast<const float*> (tgt->data ()), tgt->size (), sizeof (pcl::PointXYZ));
          e[v].setSource (reinterpret_cast<const float*> (src->data ()), src->size (), sizeof (pcl::PointXYZ));
          for (int c = 0; c < 16; ++c) T[v][c] = c % 5 == 0 ? 1.0 : 0.0;
        }
        for (int it = 0; it < 8; ++it) {
          pcl::multigpu::IcpStep st[2];
          for (int v = 0; v < 2; ++v) {
            st[v] = e[v].step (T[v], 0.3, static_cast<pcl::multigpu::IcpMode> (mode), plane);
            if (st[v].solved) pcl::multigpu::icpCompose (st[v].delta, T[v], T[v]);
          }
          ASSERT_EQ (st[0].pairs, st[1].pairs) << spec << " mode " << mode << " plane " << plane << " iteration " << it;
          ASSERT_EQ (st[0].mse, st[1].mse) << spec << " mode " << mode << " plane " << plane << " iteration " << it;
          for (int c = 0; c < 16; ++c) ASSERT_EQ (st[0].delta[c], st[1].delta[c]) << spec << " mode " << mode << " iteration " << it;
        }
      }
}

TEST_P (IcpBackend, SyntheticPairsReachTheTruth)
{
  // Rotations of 1-30 degrees, noise 0.5% of the diagonal (~0.0145), 30% cropped, 10% outliers.
  for (double angle : {1.0, 10.0, 30.0})
    for (bool plane : {false, true}) {
      const Mat4 truth = rigid (angle, {0.3, 1, 0.5}, {0.04, 0.02, -0.03});
      Cloud3::Ptr src, tgt;
      syntheticPair (truth, 0.0145, 0.10, src, tgt, Eigen::Vector3d::Zero (), 11);
      // Coarse, then fine (twice the noise): without a rejector, outliers within the coarse distance
      // bias the pose, as they would PCL's.
      const Mat4 coarse = alignDevice (pool_, src, tgt, 0, plane, angle > 15 ? 0.6 : 0.25, 60);
      const Mat4 got = alignDevice (pool_, src, tgt, 0, plane, 0.03, plane ? 60 : 400, coarse); // point to point slides slowly
      double deg, dist;
      poseError (got, truth, deg, dist);
      std::printf ("[ info     ] %2.0f deg, %s: error %.4f deg, %.5f\n", angle, plane ? "point to plane" : "point to point", deg, dist);
      EXPECT_LT (deg, plane ? 0.1 : 1.0) << angle << " plane " << plane; // point to point: still sliding
      EXPECT_LT (dist, 0.015) << angle << " plane " << plane;
    }
}

TEST_P (IcpBackend, FarFromTheOriginAsGoodAsAtIt)
{
  // The same pair at the origin and 10 km away (rotation about the cloud's own centre).
  double err[2][2];
  int k = 0;
  for (const Eigen::Vector3d offset : {Eigen::Vector3d (0, 0, 0), Eigen::Vector3d (1e4, -7e3, 2e3)}) {
    const Mat4 truth = rigid (6, {1, 0.2, 0.4}, {0.03, -0.02, 0.01}, offset);
    Cloud3::Ptr src, tgt;
    syntheticPair (truth, 0.003, 0.0, src, tgt, offset, 5);
    const Mat4 got = alignDevice (pool_, src, tgt, 0, false, 0.25, 80);
    // Compared in the cloud's own frame (a rotation about a point 10 km away moves the matrix's
    // translation by kilometres per radian).
    Mat4 to = Mat4::Identity (), from = Mat4::Identity ();
    to.block<3, 1> (0, 3) = -offset;
    from.block<3, 1> (0, 3) = offset;
    poseError (to * got * from, to * truth * from, err[k][0], err[k][1]);
    ++k;
  }
  std::printf ("[ info     ] at the origin: %.5f deg, %.6f; at 10 km: %.5f deg, %.6f\n", err[0][0], err[0][1], err[1][0], err[1][1]);
  EXPECT_LT (err[1][0], std::max (2 * err[0][0], 0.02));
  EXPECT_LT (err[1][1], std::max (2 * err[0][1], 0.002)); // the input itself is float: ~1 mm steps at 10 km
}

TEST_P (IcpBackend, DegenerateInputGetsPclsAnswer)
{
  // Disjoint clouds: nothing within the maximum distance: not converged, identity.
  Cloud3::Ptr a = wavyPatch (2000, 3), b (new Cloud3);
  for (const auto& p : *a) b->push_back (pcl::PointXYZ (p.x + 50.f, p.y, p.z));
  bool conv = true;
  const Mat4 m = alignDevice (pool_, a, b, 0, false, 0.5, 10, Mat4::Identity (), &conv);
  EXPECT_FALSE (conv);
  EXPECT_EQ (m, Mat4::Identity ());
  // Fewer than 3 points, and an empty source: both loops refuse the same way.
  for (std::size_t n : {0u, 2u}) {
    Cloud3::Ptr tiny (new Cloud3);
    for (std::size_t i = 0; i < n; ++i) tiny->push_back ((*a)[i]);
    pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ> ref;
    pcl::multigpu::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> mg;
    mg.setDevicePool (pool_);
    for (pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ>* icp :
         {&ref, static_cast<pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ>*> (&mg)}) {
      icp->setInputSource (tiny);
      icp->setInputTarget (a);
      Cloud3 out;
      EXPECT_NO_THROW (icp->align (out));
    }
    EXPECT_EQ (ref.hasConverged (), mg.hasConverged ()) << n << " points";
    EXPECT_EQ (ref.getFinalTransformation (), mg.getFinalTransformation ()) << n << " points";
  }
  // NaN points are ignored.
  Cloud3::Ptr holes (new Cloud3 (*a));
  for (std::size_t i = 0; i < holes->size (); i += 10) (*holes)[i].x = std::numeric_limits<float>::quiet_NaN ();
  Cloud3::Ptr moved (new Cloud3);
  pcl::transformPointCloud (*a, *moved, rigid (3, {0, 0, 1}, {0.01, 0, 0}).cast<float> ());
  const Mat4 got = alignDevice (pool_, holes, moved, 0, false, 0.2, 50);
  double deg, dist;
  poseError (got, rigid (3, {0, 0, 1}, {0.01, 0, 0}), deg, dist);
  EXPECT_LT (deg, 0.05);
  EXPECT_LT (dist, 1e-3);
}

TEST_P (IcpBackend, BunnyScansAgainstTheirRecordedPoses)
{
  // bun045 -> bun000, bun.conf's poses as ground truth (p000 = R(q)^T p + t), from seeded perturbations
  // of the true pose (up to 10 degrees and 5 mm): MultiGpuIcp within 1e-3 of pcl::IterativeClosestPoint
  // and at least as close to the truth.
  const std::string p0 = dataPath ("bunny/bun000.ply"), p45 = dataPath ("bunny/bun045.ply");
  if (p0.empty () || p45.empty ()) GTEST_SKIP () << noData ("bunny/bun000.ply, bun045.ply");
  Cloud3::Ptr tgt (new Cloud3), src (new Cloud3);
  ASSERT_EQ (pcl::io::loadPLYFile (p0, *tgt), 0);
  ASSERT_EQ (pcl::io::loadPLYFile (p45, *src), 0);
  // The range_grid PLYs hold NaN holes yet load flagged dense, which sends FLANN's tree (PCL's ICP) into
  // a crawl: drop them for both.
  for (Cloud3::Ptr c : {tgt, src}) {
    c->is_dense = false;
    pcl::Indices keep;
    pcl::removeNaNFromPointCloud (*c, *c, keep);
  }
  const Eigen::Quaterniond q (0.955586, 0.00548449, -0.294635, -0.0038555); // (w, x, y, z) of bun045
  Mat4 truth = Mat4::Identity ();
  truth.topLeftCorner<3, 3> () = q.normalized ().toRotationMatrix ().transpose ();
  truth.block<3, 1> (0, 3) = Eigen::Vector3d (-0.0520211, -0.000383981, -0.0109223);
  std::mt19937 rng (99);
  std::uniform_real_distribution<double> u (-1.0, 1.0);
  const Eigen::Vector3d centre (-0.02, 0.1, 0.0);
  for (int trial = 0; trial < 2; ++trial) {
    const Mat4 perturb = rigid (10.0 * std::abs (u (rng)), {u (rng), u (rng), u (rng)}, 0.005 * Eigen::Vector3d (u (rng), u (rng), u (rng)).normalized (), centre);
    const Mat4 guess = perturb * truth;
    Mat4 a, b;
    alignBoth (pool_, src, tgt, guess, 60, 0.01, a, b);
    double deg_ab, dist_ab, deg_a, dist_a, deg_b, dist_b;
    poseError (a, b, deg_ab, dist_ab);
    poseError (a, truth, deg_a, dist_a);
    poseError (b, truth, deg_b, dist_b);
    std::printf ("[ info     ] trial %d: ours %.4f deg %.5f m from the truth, PCL %.4f deg %.5f m; between them %.5f deg %.6f m\n", trial,
                 deg_a, dist_a, deg_b, dist_b, deg_ab, dist_ab);
    EXPECT_LT (deg_ab, 1e-3 * 57.3) << "trial " << trial; // 1e-3 rad
    EXPECT_LT (dist_ab, 1e-3 * 0.15) << "trial " << trial; // 1e-3 of the bunny's size
    EXPECT_LE (deg_a, deg_b + 1e-3) << "trial " << trial;
  }
}

namespace {
INSTANTIATE_TEST_SUITE_P (Backends, IcpBackend, testing::ValuesIn (backendSpecs ()), specName);
} // namespace

TEST_P (IcpBackend, VelodynePairAgainstItsRecordedPose)
{
  // The outdoor Velodyne pair with T_target_source as ground truth, from a seeded 0.5 m / 2 degree
  // perturbation: MultiGpuIcp within 1e-3 of pcl::IterativeClosestPoint (same settings, same start) and
  // at least as close to the truth.
  const std::string ps = dataPath ("velodyne/source.ply"), pt = dataPath ("velodyne/target.ply"), pT = dataPath ("velodyne/T_target_source.txt");
  if (ps.empty () || pt.empty () || pT.empty ()) GTEST_SKIP () << noData ("velodyne/");
  Cloud3::Ptr src (new Cloud3), tgt (new Cloud3);
  ASSERT_EQ (pcl::io::loadPLYFile (ps, *src), 0);
  ASSERT_EQ (pcl::io::loadPLYFile (pt, *tgt), 0);
  Mat4 truth;
  std::ifstream tf (pT);
  for (int i = 0; i < 16; ++i) tf >> truth (i / 4, i % 4);
  ASSERT_TRUE (tf) << pT;
  const Mat4 guess = rigid (2.0, {0.1, 0.2, 1.0}, Eigen::Vector3d (0.3, -0.35, 0.1).normalized () * 0.5) * truth;
  Mat4 a, b;
  alignBoth (pool_, src, tgt, guess, 50, 1.0, a, b);
  double deg_ab, dist_ab, deg_a, dist_a, deg_b, dist_b;
  poseError (a, b, deg_ab, dist_ab);
  poseError (a, truth, deg_a, dist_a);
  poseError (b, truth, deg_b, dist_b);
  std::printf ("[ info     ] ours %.4f deg %.4f m from the truth, PCL %.4f deg %.4f m; between them %.5f deg %.5f m\n", deg_a, dist_a, deg_b,
               dist_b, deg_ab, dist_ab);
  EXPECT_LT (deg_ab, 1e-3 * 57.3);
  EXPECT_LT (dist_ab, 0.05); // 1e-3 of the scan's ~50 m extent
  EXPECT_LE (deg_a, deg_b + 1e-3);
}

namespace {

/** \brief n points of the view from direction v (those whose direction from the centre is within ~87
 *  degrees of v) of a smooth blob: a unit sphere stretched along x and z, seeded. */
Cloud3::Ptr
blobView (std::size_t n, const Eigen::Vector3d& v, std::uint32_t seed)
{
  std::mt19937 rng (seed);
  std::normal_distribution<double> g;
  Cloud3::Ptr c (new Cloud3);
  while (c->size () < n) {
    Eigen::Vector3d d (g (rng), g (rng), g (rng));
    d.normalize ();
    if (d.dot (v) < 0.05) continue;
    const Eigen::Vector3d p = (1.0 + 0.2 * d.z () * d.z () + 0.3 * d.x () * d.x ()) * d;
    c->push_back (pcl::PointXYZ (static_cast<float> (p.x ()), static_cast<float> (p.y ()), static_cast<float> (p.z ())));
  }
  return c;
}

} // namespace

TEST_P (IcpBackend, SmoothBlobStopsOnPclsRoundingNotOurs)
{
  // Two views 11.5 degrees apart of a smooth blob, 60k points each, 3 degrees and 7 cm from the truth:
  // point to point slides along the surface, ~0.04 degrees an iteration. PCL's transformation test reads
  // its float Umeyama rotation, whose trace carries ~1e-7 of rounding, and stops at iteration 46; ours,
  // solved in double, reads no rotation only later (60 here), 0.45 degrees on (see MultiGpuIcp's comment).
  // With a rotation epsilon above float resolution both stop on the same test and agree.
  if (GetParam () != "cpu" && GetParam () != "cuda:0") GTEST_SKIP () << "one split is enough";
  const Cloud3::Ptr tgt = blobView (60000, {0, 0, 1}, 1), view = blobView (60000, {std::sin (0.2), 0, std::cos (0.2)}, 2);
  const Mat4 truth = rigid (3, {0.3, 1, 0.2}, {0.05, -0.03, 0.04});
  Cloud3::Ptr src (new Cloud3);
  pcl::transformPointCloud (*view, *src, Eigen::Matrix4f (truth.inverse ().cast<float> ()));
  for (double rot_eps : {0.0, 1.0 - 1e-6}) {
    pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ> ref;
    pcl::multigpu::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> mg;
    mg.setDevicePool (pool_);
    for (pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ>* icp :
         {&ref, static_cast<pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ>*> (&mg)}) {
      icp->setInputSource (src);
      icp->setInputTarget (tgt);
      icp->setMaximumIterations (60);
      icp->setMaxCorrespondenceDistance (0.2);
      icp->setTransformationEpsilon (1e-8);
      icp->setTransformationRotationEpsilon (rot_eps);
      Cloud3 out;
      icp->align (out);
      EXPECT_TRUE (icp->hasConverged ());
    }
    const Mat4 a = mg.getFinalTransformation ().cast<double> (), b = ref.getFinalTransformation ().cast<double> ();
    const double between = Eigen::AngleAxisd (Eigen::Matrix3d (a.topLeftCorner<3, 3> ().transpose () * b.topLeftCorner<3, 3> ())).angle () * 180.0 / M_PI;
    double deg_a, dist_a, deg_b, dist_b;
    poseError (a, truth, deg_a, dist_a);
    poseError (b, truth, deg_b, dist_b);
    std::printf ("[ info     ] rotation epsilon %.6f: PCL %.4f deg from the truth; ours %.4f deg after %d iterations; between %.5f deg\n",
                 rot_eps, deg_b, deg_a, mg.iterations (), between);
    EXPECT_LT (between, rot_eps > 0 ? 0.03 : 0.6); // at float resolution: at most 15 iterations of sliding apart
  }
}
