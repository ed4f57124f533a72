// MultiGpuCorrespondenceEstimation against pcl::registration::CorrespondenceEstimation, and inside a stock ICP.
#include <gtest/gtest.h>

#include <pcl/common/transforms.h>
#include <pcl/io/pcd_io.h>
#include <pcl/registration/icp.h>

#include <fstream>
#include <random>
#include <set>

#include "pcl/multigpu/correspondence_estimation.h"
#include "pcl/multigpu/icp.h"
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
    EXPECT_GT (icp.correspondenceEstimation ()->batches (), 1u);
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
    EXPECT_GT (mg.correspondenceEstimation ()->batches (), 0u);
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
