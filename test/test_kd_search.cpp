// MultiGpuKdSearch: the drop-in proof, with stock PCL's answer as the reference.
#include <gtest/gtest.h>

#include <pcl/features/normal_3d.h>
#include <pcl/features/normal_3d_omp.h>
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>
#include <pcl/registration/icp.h>
#include <pcl/search/kdtree.h>
#include <pcl/segmentation/extract_clusters.h>
#include <pcl/segmentation/region_growing.h>
#include <pcl/surface/mls.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <map>
#include <random>

#include "pcl/multigpu/kd_search.h"
#include "test_common.h"

using namespace pcl_multigpu_test;
using pcl::multigpu::MultiGpuKdSearch;
using Cloud3 = pcl::PointCloud<pcl::PointXYZ>;
using pcl::index_t;

namespace {

Cloud3::Ptr
loadOrSkip (const std::string& rel, std::string& why)
{
  const std::string path = dataPath (rel);
  Cloud3::Ptr c (new Cloud3);
  if (path.empty ()) {
    why = noData (rel);
    return nullptr;
  }
  const bool ply = rel.size () > 4 && rel.substr (rel.size () - 4) == ".ply";
  if ((ply ? pcl::io::loadPLYFile (path, *c) : pcl::io::loadPCDFile (path, *c)) < 0 || c->empty ()) {
    why = "could not read " + path;
    return nullptr;
  }
  // PCL's PLY reader lays range_grid scans out organized, with NaN holes, yet may leave is_dense set:
  // say what the cloud really is, so that PCL's consumers skip the holes.
  c->is_dense = std::all_of (c->begin (), c->end (), [] (const pcl::PointXYZ& p) { return pcl::isFinite (p); });
  return c;
}

Cloud3::Ptr
randomCloud (std::size_t n, std::mt19937& rng, bool with_nan = false)
{
  Cloud3::Ptr c (new Cloud3);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  for (std::size_t i = 0; i < n; ++i) {
    pcl::PointXYZ p (u (rng), u (rng), 0.3f * u (rng));
    if (with_nan && i % 13 == 0) p.x = std::numeric_limits<float>::quiet_NaN ();
    c->push_back (p);
  }
  return c;
}

/** \brief Same count, same distances, same index sets among equal distances (FLANN orders ties its own way). */
void
expectSameRow (const pcl::Indices& ai, const std::vector<float>& ad, const pcl::Indices& bi, const std::vector<float>& bd,
               bool sorted, const std::string& what)
{
  ASSERT_EQ (ai.size (), bi.size ()) << what;
  ASSERT_EQ (ad.size (), ai.size ()) << what;
  std::vector<std::pair<float, int>> a, b;
  for (std::size_t j = 0; j < ai.size (); ++j) {
    a.emplace_back (ad[j], ai[j]);
    b.emplace_back (bd[j], bi[j]);
  }
  if (sorted)
    for (std::size_t j = 0; j < ad.size (); ++j) ASSERT_EQ (ad[j], bd[j]) << what << " entry " << j;
  std::sort (a.begin (), a.end ());
  std::sort (b.begin (), b.end ());
  // The last distance may be a tie cut differently (k-th neighbour): compare all but that group by pair.
  const float last = a.empty () ? 0.f : a.back ().first;
  for (std::size_t j = 0; j < a.size (); ++j) {
    ASSERT_EQ (a[j].first, b[j].first) << what;
    if (a[j].first != last) ASSERT_EQ (a[j].second, b[j].second) << what;
  }
}

/** \brief Clusters as sorted index sets, in sorted order: comparable whatever order they come in. */
std::vector<std::vector<int>>
sortedSets (const std::vector<pcl::PointIndices>& clusters)
{
  std::vector<std::vector<int>> sets;
  for (const auto& c : clusters) {
    std::vector<int> v (c.indices.begin (), c.indices.end ());
    std::sort (v.begin (), v.end ());
    sets.push_back (v);
  }
  std::sort (sets.begin (), sets.end ());
  return sets;
}

class KdSearchBackend : public BackendTest
{
protected:
  typename MultiGpuKdSearch<pcl::PointXYZ>::Ptr
  make (bool sorted = true)
  {
    typename MultiGpuKdSearch<pcl::PointXYZ>::Ptr s (new MultiGpuKdSearch<pcl::PointXYZ> (sorted));
    s->setDevicePool (pool_);
    return s;
  }
};

TEST_P (KdSearchBackend, EveryOverloadMatchesKdTree)
{
  for (bool with_nan : {false, true})
    for (bool with_indices : {false, true}) {
      Cloud3::Ptr cloud = randomCloud (4000, rng_, with_nan);
      pcl::IndicesPtr subset;
      if (with_indices) {
        subset.reset (new pcl::Indices);
        for (int i = 0; i < static_cast<int> (cloud->size ()); i += 3) subset->push_back (i);
      }
      pcl::search::KdTree<pcl::PointXYZ> ref;
      ref.setInputCloud (cloud, subset);
      auto mg = make ();
      mg->setInputCloud (cloud, subset);
      EXPECT_EQ (mg->getName (), "MultiGpuKdSearch");
      const std::string tag = std::string (with_nan ? "nan " : "") + (with_indices ? "indices " : "");
      Cloud3::Ptr other = randomCloud (200, rng_); // points that are not elements of the input cloud
      pcl::Indices ai, bi;
      std::vector<float> ad, bd;
      for (int k : {1, 5, 40}) {
        for (std::size_t i = 0; i < other->size (); ++i) {
          EXPECT_EQ (mg->nearestKSearch ((*other)[i], k, ai, ad), ref.nearestKSearch ((*other)[i], k, bi, bd));
          expectSameRow (ai, ad, bi, bd, true, tag + "point k=" + std::to_string (k));
        }
        for (index_t i = 0; i < static_cast<index_t> (cloud->size ()); i += 7) {
          if (!pcl::isFinite ((*cloud)[i])) continue;
          EXPECT_EQ (mg->nearestKSearch (*cloud, i, k, ai, ad), ref.nearestKSearch (*cloud, i, k, bi, bd));
          expectSameRow (ai, ad, bi, bd, true, tag + "cloud,index k=" + std::to_string (k));
          EXPECT_EQ (mg->nearestKSearch ((*cloud)[i], k, ai, ad), ref.nearestKSearch ((*cloud)[i], k, bi, bd));
          expectSameRow (ai, ad, bi, bd, true, tag + "member point k=" + std::to_string (k));
        }
        const index_t n_index = static_cast<index_t> (subset ? subset->size () : cloud->size ());
        for (index_t i = 0; i < n_index; i += 11) {
          const index_t ci = subset ? (*subset)[i] : i;
          if (!pcl::isFinite ((*cloud)[ci])) continue;
          EXPECT_EQ (mg->nearestKSearch (i, k, ai, ad), ref.nearestKSearch (i, k, bi, bd));
          expectSameRow (ai, ad, bi, bd, true, tag + "index k=" + std::to_string (k));
        }
        // Batch over a finite subset of queries.
        pcl::Indices q;
        for (int i = 1; i < static_cast<int> (cloud->size ()); i += 5)
          if (pcl::isFinite ((*cloud)[i])) q.push_back (i);
        std::vector<pcl::Indices> bai, bbi;
        std::vector<std::vector<float>> bad, bbd;
        mg->nearestKSearch (*cloud, q, k, bai, bad);
        ref.nearestKSearch (*cloud, q, k, bbi, bbd);
        ASSERT_EQ (bai.size (), q.size ());
        for (std::size_t i = 0; i < q.size (); ++i) expectSameRow (bai[i], bad[i], bbi[i], bbd[i], true, tag + "batch");
      }
      for (double r : {0.02, 0.08}) {
        for (unsigned max_nn : {0u, 5u}) {
          for (std::size_t i = 0; i < other->size (); i += 3) {
            EXPECT_EQ (mg->radiusSearch ((*other)[i], r, ai, ad, max_nn), ref.radiusSearch ((*other)[i], r, bi, bd, max_nn));
            expectSameRow (ai, ad, bi, bd, true, tag + "radius point");
          }
          for (index_t i = 0; i < static_cast<index_t> (cloud->size ()); i += 17) {
            if (!pcl::isFinite ((*cloud)[i])) continue;
            EXPECT_EQ (mg->radiusSearch (*cloud, i, r, ai, ad, max_nn), ref.radiusSearch (*cloud, i, r, bi, bd, max_nn));
            expectSameRow (ai, ad, bi, bd, true, tag + "radius cloud,index");
          }
        }
      }
    }
}

TEST_P (KdSearchBackend, UnsortedRadiusAndFlatBatchApi)
{
  Cloud3::Ptr cloud = randomCloud (3000, rng_);
  auto mg = make (false);
  mg->setInputCloud (cloud);
  pcl::search::KdTree<pcl::PointXYZ> ref (false);
  ref.setInputCloud (cloud);
  pcl::Indices ai, bi;
  std::vector<float> ad, bd;
  for (index_t i = 0; i < 3000; i += 29) {
    EXPECT_EQ (mg->radiusSearch (i, 0.1, ai, ad), ref.radiusSearch (i, 0.1, bi, bd));
    expectSameRow (ai, ad, bi, bd, false, "unsorted radius");
  }
  pcl::multigpu::KnnResult flat;
  mg->nearestKSearchFlat (*cloud, pcl::Indices (), 8, flat);
  ASSERT_EQ (flat.n_queries, cloud->size ());
  for (std::size_t i = 0; i < cloud->size (); i += 31) {
    ref.nearestKSearch (static_cast<index_t> (i), 8, bi, bd);
    pcl::Indices fi (flat.row (i), flat.row (i) + flat.counts[i]);
    std::vector<float> fd (flat.distRow (i), flat.distRow (i) + flat.counts[i]);
    expectSameRow (fi, fd, bi, bd, true, "flat");
  }
  pcl::multigpu::RadiusResult csr;
  mg->radiusSearchFlat (*cloud, pcl::Indices{0, 5, 9}, 0.1, csr);
  ASSERT_EQ (csr.offsets.size (), 4u);
  ref.setSortedResults (true);
  ref.radiusSearch (9, 0.1, bi, bd);
  EXPECT_EQ (csr.offsets[3] - csr.offsets[2], static_cast<std::int64_t> (bi.size ()));
}

TEST_P (KdSearchBackend, OrganizedCloudWithNaNs)
{
  std::string why;
  Cloud3::Ptr cloud = loadOrSkip ("pcl/table_scene_mug_stereo_textured.pcd", why);
  if (!cloud) GTEST_SKIP () << why;
  auto mg = make ();
  mg->setInputCloud (cloud);
  pcl::search::KdTree<pcl::PointXYZ> ref;
  ref.setInputCloud (cloud);
  pcl::Indices ai, bi;
  std::vector<float> ad, bd;
  std::size_t checked = 0;
  for (index_t i = 0; i < static_cast<index_t> (cloud->size ()); i += 997) {
    if (!pcl::isFinite ((*cloud)[i])) continue;
    ++checked;
    EXPECT_EQ (mg->nearestKSearch (i, 10, ai, ad), ref.nearestKSearch (i, 10, bi, bd));
    expectSameRow (ai, ad, bi, bd, true, "organized");
    for (pcl::index_t j : ai) EXPECT_TRUE (pcl::isFinite ((*cloud)[j]));
  }
  EXPECT_GT (checked, 100u);
}

TEST_P (KdSearchBackend, NormalEstimationAndOmpTakeItUnchanged)
{
  std::string why;
  Cloud3::Ptr cloud = loadOrSkip ("bunny/bun000.ply", why);
  if (!cloud) GTEST_SKIP () << why;
  for (bool omp : {false, true}) {
    pcl::PointCloud<pcl::Normal> a, b;
    auto run = [&] (pcl::search::Search<pcl::PointXYZ>::Ptr tree, pcl::PointCloud<pcl::Normal>& out) {
      if (omp) {
        pcl::NormalEstimationOMP<pcl::PointXYZ, pcl::Normal> ne (2);
        ne.setInputCloud (cloud);
        ne.setSearchMethod (tree);
        ne.setKSearch (20);
        ne.compute (out);
      } else {
        pcl::NormalEstimation<pcl::PointXYZ, pcl::Normal> ne;
        ne.setInputCloud (cloud);
        ne.setSearchMethod (tree);
        ne.setKSearch (20);
        ne.compute (out);
      }
    };
    auto mg = make ();
    pcl::search::KdTree<pcl::PointXYZ>::Ptr flann (new pcl::search::KdTree<pcl::PointXYZ>);
    run (mg, a);
    run (flann, b);
    ASSERT_EQ (a.size (), b.size ());
    // Range scans are quantized, so equal distances are common and FLANN orders (and cuts) ties its own
    // way. Where the two neighbourhoods are the same set, the normals must agree; where they are not,
    // the neighbour distances must (the sets then differ only among equal distances).
    std::size_t compared = 0, valid = 0;
    pcl::Indices ai, bi;
    std::vector<float> ad, bd;
    for (std::size_t i = 0; i < a.size (); ++i) {
      if (!std::isfinite (b[i].normal_x)) continue;
      ++valid;
      mg->nearestKSearch (*cloud, static_cast<index_t> (i), 20, ai, ad);
      flann->nearestKSearch (*cloud, static_cast<index_t> (i), 20, bi, bd);
      ASSERT_EQ (ad, bd) << "point " << i;
      std::sort (ai.begin (), ai.end ());
      std::sort (bi.begin (), bi.end ());
      if (ai != bi) continue;
      ++compared;
      const float dot = a[i].normal_x * b[i].normal_x + a[i].normal_y * b[i].normal_y + a[i].normal_z * b[i].normal_z;
      EXPECT_GT (std::fabs (dot), 1.f - 1e-5f) << "point " << i;
      EXPECT_NEAR (a[i].curvature, b[i].curvature, 1e-5f);
    }
    EXPECT_GT (valid, a.size () / 10);
    EXPECT_GT (compared, valid * 95 / 100);
  }
}

TEST_P (KdSearchBackend, EuclideanClustersAndRegionGrowingAreTheSame)
{
  std::string why;
  Cloud3::Ptr cloud = loadOrSkip ("pcl/milk.pcd", why);
  if (!cloud) GTEST_SKIP () << why;
  auto clusters = [&] (pcl::search::Search<pcl::PointXYZ>::Ptr tree) {
    std::vector<pcl::PointIndices> out;
    pcl::EuclideanClusterExtraction<pcl::PointXYZ> ec;
    ec.setClusterTolerance (0.005);
    ec.setMinClusterSize (5);
    ec.setInputCloud (cloud);
    ec.setSearchMethod (tree);
    ec.extract (out);
    return sortedSets (out);
  };
  const auto a = clusters (make ());
  const auto b = clusters (pcl::search::KdTree<pcl::PointXYZ>::Ptr (new pcl::search::KdTree<pcl::PointXYZ>));
  EXPECT_GT (b.size (), 0u);
  EXPECT_EQ (a, b);

  // Region growing reads normals from k-neighbourhoods, so FLANN's own order among equal distances
  // (common in a quantized scan) would change a few normals: jitter the scan by far less than its
  // resolution so that no two distances tie, then the segments must be identical. A seed of its own: with
  // the fixture's (a new one every run) the segments differed in about one run of thirty, as a tie left
  // at some k-th neighbour would make them (FLANN and this class may keep different points there).
  Cloud3::Ptr jittered (new Cloud3 (*cloud));
  std::mt19937 jitter (2024);
  std::normal_distribution<float> tiny (0.f, 1e-6f);
  for (auto& p : *jittered) p.getVector3fMap () += Eigen::Vector3f (tiny (jitter), tiny (jitter), tiny (jitter));
  auto grow = [&] (pcl::search::Search<pcl::PointXYZ>::Ptr tree) {
    const Cloud3::Ptr& cloud = jittered;
    pcl::PointCloud<pcl::Normal>::Ptr normals (new pcl::PointCloud<pcl::Normal>);
    pcl::NormalEstimation<pcl::PointXYZ, pcl::Normal> ne;
    ne.setInputCloud (cloud);
    ne.setSearchMethod (tree);
    ne.setKSearch (30);
    ne.compute (*normals);
    pcl::RegionGrowing<pcl::PointXYZ, pcl::Normal> rg;
    rg.setMinClusterSize (30);
    rg.setSearchMethod (tree);
    rg.setNumberOfNeighbours (20);
    rg.setInputCloud (cloud);
    rg.setInputNormals (normals);
    rg.setSmoothnessThreshold (5.0f / 180.0f * static_cast<float> (M_PI));
    rg.setCurvatureThreshold (1.0f);
    std::vector<pcl::PointIndices> out;
    rg.extract (out);
    return sortedSets (out);
  };
  const auto ga = grow (make ());
  const auto gb = grow (pcl::search::KdTree<pcl::PointXYZ>::Ptr (new pcl::search::KdTree<pcl::PointXYZ>));
  EXPECT_GT (gb.size (), 0u);
  EXPECT_EQ (ga, gb);
}

TEST_P (KdSearchBackend, IcpAndMlsTakeItUnchanged)
{
  std::string why;
  Cloud3::Ptr src = loadOrSkip ("pcl/bun0.pcd", why), tgt = loadOrSkip ("pcl/bun4.pcd", why);
  if (!src || !tgt) GTEST_SKIP () << why;
  auto align = [&] (pcl::search::KdTree<pcl::PointXYZ>::Ptr tree) {
    pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ> icp;
    icp.setInputSource (src);
    icp.setInputTarget (tgt);
    icp.setSearchMethodTarget (tree);
    icp.setMaximumIterations (50);
    icp.setMaxCorrespondenceDistance (0.05);
    icp.setTransformationEpsilon (1e-8);
    Cloud3 out;
    icp.align (out);
    EXPECT_TRUE (icp.hasConverged ());
    return Eigen::Matrix4f (icp.getFinalTransformation ());
  };
  const Eigen::Matrix4f a = align (make ());
  const Eigen::Matrix4f b = align (pcl::search::KdTree<pcl::PointXYZ>::Ptr (new pcl::search::KdTree<pcl::PointXYZ>));
  EXPECT_LT ((a - b).cwiseAbs ().maxCoeff (), 1e-5f) << a << "\n" << b;

  auto smooth = [&] (pcl::search::KdTree<pcl::PointXYZ>::Ptr tree) {
    pcl::MovingLeastSquares<pcl::PointXYZ, pcl::PointXYZ> mls;
    mls.setInputCloud (tgt);
    mls.setSearchMethod (tree);
    mls.setSearchRadius (0.03);
    mls.setPolynomialOrder (2);
    Cloud3 out;
    mls.process (out);
    return out;
  };
  const Cloud3 ma = smooth (make ()), mb = smooth (pcl::search::KdTree<pcl::PointXYZ>::Ptr (new pcl::search::KdTree<pcl::PointXYZ>));
  ASSERT_EQ (ma.size (), mb.size ());
  for (std::size_t i = 0; i < ma.size (); ++i) EXPECT_LT ((ma[i].getVector3fMap () - mb[i].getVector3fMap ()).norm (), 1e-5f);
}

TEST_P (KdSearchBackend, ConcurrentFirstIndexCallsComputeOnce)
{
  Cloud3::Ptr cloud = randomCloud (20000, rng_);
  auto mg = make ();
  mg->setInputCloud (cloud);
  pcl::search::KdTree<pcl::PointXYZ> ref;
  ref.setInputCloud (cloud);
  std::vector<int> bad (8, 0);
#pragma omp parallel for num_threads(8)
  for (int t = 0; t < 8; ++t) {
    pcl::Indices ai, bi;
    std::vector<float> ad, bd;
    for (index_t i = t; i < 20000; i += 97) {
      mg->nearestKSearch (*cloud, i, 12, ai, ad);
      ref.nearestKSearch (*cloud, i, 12, bi, bd);
      if (ad != bd) ++bad[t];
    }
  }
  for (int b : bad) EXPECT_EQ (b, 0);
}

/** \brief Peak resident memory of the process so far (VmHWM), in bytes; 0 where unknown. */
std::size_t
peakRss ()
{
  std::ifstream f ("/proc/self/status");
  for (std::string line; std::getline (f, line);)
    if (line.rfind ("VmHWM:", 0) == 0) return std::stoull (line.substr (6)) * 1024;
  return 0;
}

// PCL's test_search case Organized_Sparse_Complete_Radius (and its kNN twin): 100 queries at points of
// the mug scene for each radius 0.01 .. 0.08 and each k 1 .. 512. Scattered queries are answered one by
// one: no whole-cloud table (about 17 GB of rows at r = 0.08), the answers KdTree's.
TEST_P (KdSearchBackend, ScatteredQueriesAtCloudPointsMakeNoTable)
{
  std::string why;
  Cloud3::Ptr cloud = loadOrSkip ("pcl/table_scene_mug_stereo_textured.pcd", why);
  if (!cloud) GTEST_SKIP () << why;
  std::vector<index_t> queries;
  std::mt19937 pick (7);
  const std::size_t skip = cloud->size () / 100;
  for (std::size_t i = 0; i < cloud->size () && queries.size () < 100; ++i)
    if (pick () % skip == 0 && pcl::isFinite ((*cloud)[i])) queries.push_back (static_cast<index_t> (i));
  ASSERT_GT (queries.size (), 50u);
  const std::size_t rss0 = peakRss ();
  const auto t0 = std::chrono::steady_clock::now ();
  auto mg = make ();
  mg->setInputCloud (cloud);
  pcl::search::KdTree<pcl::PointXYZ> ref;
  ref.setInputCloud (cloud);
  pcl::Indices ai, bi;
  std::vector<float> ad, bd;
  for (float radius = 0.01f; radius < 0.1f; radius *= 2.0f)
    for (index_t q : queries) {
      ASSERT_EQ (mg->radiusSearch ((*cloud)[q], radius, ai, ad, 0), ref.radiusSearch ((*cloud)[q], radius, bi, bd, 0));
      expectSameRow (ai, ad, bi, bd, true, "radius " + std::to_string (radius));
    }
  for (int k = 1; k <= 512; k <<= 3)
    for (index_t q : queries) {
      ASSERT_EQ (mg->nearestKSearch ((*cloud)[q], k, ai, ad), ref.nearestKSearch ((*cloud)[q], k, bi, bd));
      expectSameRow (ai, ad, bi, bd, true, "k " + std::to_string (k));
    }
  const double s = std::chrono::duration<double> (std::chrono::steady_clock::now () - t0).count ();
  EXPECT_EQ (mg->batches (), 0u);
  EXPECT_EQ (mg->cacheBytes (), 0u);
  const std::size_t rss1 = peakRss ();
  std::printf ("[ info ] %s: %zu queries x 8 in %.2f s (KdTree's included), peak RSS %.0f -> %.0f MB\n", GetParam ().c_str (),
               queries.size (), s, rss0 / 1e6, rss1 / 1e6);
  EXPECT_LT (rss1, rss0 + (std::size_t (512) << 20));
}

// One large-k query at a point of a large cloud is one query, not a table of the whole cloud's rows.
TEST_P (KdSearchBackend, OneLargeKQueryIsAnsweredByItself)
{
  Cloud3::Ptr cloud = randomCloud (1000000, rng_);
  auto mg = make ();
  mg->setInputCloud (cloud);
  pcl::Indices ai;
  std::vector<float> ad;
  const auto t0 = std::chrono::steady_clock::now ();
  ASSERT_EQ (mg->nearestKSearch ((*cloud)[123456], 512, ai, ad), 512);
  const double ms = std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t0).count ();
  std::printf ("[ info ] %s: nearestKSearch (cloud[i], 512) on 1M points: %.2f ms\n", GetParam ().c_str (), ms);
  EXPECT_EQ (mg->batches (), 0u);
  EXPECT_EQ (mg->cacheBytes (), 0u);
  EXPECT_LT (ms, 500.0);
  EXPECT_EQ (ai[0], 123456);
  // The answer is the brute force's.
  std::vector<std::pair<float, int>> all;
  const pcl::PointXYZ& q = (*cloud)[123456];
  for (std::size_t i = 0; i < cloud->size (); ++i) all.emplace_back ((q.getVector3fMap () - (*cloud)[i].getVector3fMap ()).squaredNorm (), static_cast<int> (i));
  std::partial_sort (all.begin (), all.begin () + 512, all.end ());
  for (int j = 0; j < 512; ++j) EXPECT_NEAR (ad[static_cast<std::size_t> (j)], all[static_cast<std::size_t> (j)].first, 1e-6f);
}

// A sweep over the cloud (index calls in input order, as NormalEstimation makes them) is served from one
// batched query; a new k or radius drops the table and the next sweep makes its own.
TEST_P (KdSearchBackend, SweepsUseOneBatchEach)
{
  Cloud3::Ptr cloud = randomCloud (30000, rng_, true);
  auto mg = make ();
  mg->setInputCloud (cloud);
  pcl::search::KdTree<pcl::PointXYZ> ref;
  ref.setInputCloud (cloud);
  pcl::Indices ai, bi;
  std::vector<float> ad, bd;
  const auto n = static_cast<index_t> (cloud->size ());
  auto knnSweep = [&] (int k) {
    for (index_t i = 0; i < n; ++i) {
      const int got = mg->nearestKSearch (*cloud, i, k, ai, ad);
      if (!pcl::isFinite ((*cloud)[i])) { // KdTree asserts on a NaN query
        ASSERT_EQ (got, 0);
        continue;
      }
      ASSERT_EQ (got, ref.nearestKSearch (*cloud, i, k, bi, bd)) << i;
      if (i % 7 == 0) expectSameRow (ai, ad, bi, bd, true, "sweep k");
    }
  };
  knnSweep (12);
  EXPECT_EQ (mg->batches (), 1u);
  const std::size_t knn_bytes = mg->cacheBytes ();
  EXPECT_EQ (knn_bytes, cloud->size () * 13 * sizeof (std::int32_t));
  knnSweep (8); // a smaller k: the k = 12 rows answer it
  EXPECT_EQ (mg->batches (), 1u);
  // Radii here are powers of two (or small multiples): the engine's bound float(r)^2 is then PCL's
  // float(r * r), and a point at exactly that squared distance (random clouds have some) is outside for both.
  for (index_t i = 0; i < n; ++i) {
    const int got = mg->radiusSearch (i, 0.0625, ai, ad);
    if (!pcl::isFinite ((*cloud)[i])) {
      ASSERT_EQ (got, 0);
      continue;
    }
    ASSERT_EQ (got, ref.radiusSearch (i, 0.0625, bi, bd)) << i;
    if (i % 7 == 0) expectSameRow (ai, ad, bi, bd, true, "sweep radius");
  }
  EXPECT_EQ (mg->batches (), 2u);
  EXPECT_GT (mg->cacheBytes (), knn_bytes);
  knnSweep (20); // a larger k: the k = 12 table goes, the sweep makes a k = 20 one
  EXPECT_EQ (mg->batches (), 3u);
  EXPECT_EQ (mg->budgetFallbacks (), 0u);

  // NormalEstimationOMP's sweep, on its threads.
  auto fresh = make ();
  pcl::NormalEstimationOMP<pcl::PointXYZ, pcl::Normal> ne (2);
  pcl::PointCloud<pcl::Normal> normals;
  ne.setInputCloud (cloud);
  ne.setSearchMethod (fresh);
  ne.setKSearch (16);
  ne.compute (normals);
  EXPECT_EQ (fresh->batches (), 1u);
}

// A sweep whose table does not fit the budget is answered query by query, with the same answers.
TEST_P (KdSearchBackend, OverBudgetSweepsFallBackToSingleQueries)
{
  Cloud3::Ptr cloud = randomCloud (20000, rng_, true);
  auto mg = make ();
  mg->setCacheBudget (64 << 10);
  EXPECT_EQ (mg->getCacheBudget (), std::size_t (64) << 10);
  mg->setInputCloud (cloud);
  pcl::search::KdTree<pcl::PointXYZ> ref;
  ref.setInputCloud (cloud);
  pcl::Indices ai, bi;
  std::vector<float> ad, bd;
  const auto n = static_cast<index_t> (cloud->size ());
  for (index_t i = 0; i < n; ++i) {
    if (!pcl::isFinite ((*cloud)[i])) {
      ASSERT_EQ (mg->nearestKSearch (i, 10, ai, ad), 0);
      ASSERT_EQ (mg->radiusSearch ((*cloud)[i], 0.046875, ai, ad, 5), 0);
      continue;
    }
    ASSERT_EQ (mg->nearestKSearch (i, 10, ai, ad), ref.nearestKSearch (i, 10, bi, bd)) << i;
    expectSameRow (ai, ad, bi, bd, true, "over budget k");
    // 0.046875 = 3 / 64: its square is exact in float (see SweepsUseOneBatchEach).
    ASSERT_EQ (mg->radiusSearch ((*cloud)[i], 0.046875, ai, ad, 5), ref.radiusSearch ((*cloud)[i], 0.046875, bi, bd, 5)) << i;
    expectSameRow (ai, ad, bi, bd, true, "over budget radius, max_nn");
  }
  EXPECT_EQ (mg->batches (), 0u);
  EXPECT_EQ (mg->budgetFallbacks (), 2u);
  EXPECT_EQ (mg->cacheBytes (), 0u);
  // Under the default budget the same sweep has its table.
  mg->setCacheBudget (0);
  for (index_t i = 0; i < n; ++i) mg->nearestKSearch (i, 10, ai, ad);
  EXPECT_EQ (mg->batches (), 1u);
  EXPECT_GT (mg->cacheBudgetBytes (), std::size_t (64) << 20);
}

// Tables made and freed while other threads read them: readers sweep with k = 6 on 6 threads, while a
// writer sweeps with k = 7 .. 12 in turn (each within a factor of two of 6: one sweep of the readers'
// too). Every new k frees the table the readers are reading from and makes a larger one, which then
// answers them. Every answer on every thread is KdTree's; one table a writer step.
TEST_P (KdSearchBackend, TablesFreedWhileOtherThreadsRead)
{
  Cloud3::Ptr cloud = randomCloud (20000, rng_);
  const auto n = static_cast<index_t> (cloud->size ());
  pcl::search::KdTree<pcl::PointXYZ> ref;
  ref.setInputCloud (cloud);
  // KdTree's distances for every k used (compared by distance: ties may be ordered differently).
  std::map<int, std::vector<std::vector<float>>> want;
  for (int k = 6; k <= 12; ++k) {
    auto& rows = want[k];
    rows.resize (cloud->size ());
    pcl::Indices idx;
    for (index_t i = 0; i < n; ++i) ref.nearestKSearch (i, k, idx, rows[static_cast<std::size_t> (i)]);
  }
  auto mg = make ();
  mg->setInputCloud (cloud);
  std::atomic<bool> writing{true};
  std::vector<std::size_t> bad (7, 0), asked (7, 0);
#pragma omp parallel for num_threads(7) schedule(static, 1)
  for (int t = 0; t < 7; ++t) {
    pcl::Indices ai;
    std::vector<float> ad;
    if (t == 0) {
      for (int k = 7; k <= 12; ++k)
        for (index_t i = 0; i < n; ++i) {
          mg->nearestKSearch (i, k, ai, ad);
          bad[0] += ad != want.at (k)[static_cast<std::size_t> (i)] ? 1 : 0;
          ++asked[0];
        }
      writing = false;
      continue;
    }
    // Readers: sweeps from their own starting points until the writer is done (and at least one).
    do
      for (index_t j = 0; j < n; ++j) {
        const index_t i = (j + t * n / 7) % n;
        mg->nearestKSearch (i, 6, ai, ad);
        bad[static_cast<std::size_t> (t)] += ad != want.at (6)[static_cast<std::size_t> (i)] ? 1 : 0;
        ++asked[static_cast<std::size_t> (t)];
      }
    while (writing);
  }
  for (std::size_t t = 0; t < bad.size (); ++t) EXPECT_EQ (bad[t], 0u) << "thread " << t << " of " << asked[t] << " calls";
  // One table for each writer step, and maybe one for the readers' k = 6 before the writer's first.
  EXPECT_GE (mg->batches (), 6u);
  EXPECT_LE (mg->batches (), 7u);
  EXPECT_EQ (mg->cacheBytes (), cloud->size () * 13 * sizeof (std::int32_t)); // the k = 12 table
}

INSTANTIATE_TEST_SUITE_P (Backends, KdSearchBackend, testing::ValuesIn (backendSpecs ()), specName);

} // namespace
