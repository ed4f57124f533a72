// Exact grid kNN, hybrid kNN and radius search against brute force, on every backend present.
#include <gtest/gtest.h>

#include <array>
#include <set>
#include <string>

#include "pcl_multigpu/grid/host_grid.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/knn/knn_kernel.h"
#include "test_common.h"

using namespace pcl_multigpu_test;
using pcl::multigpu::DeviceKnnResult;
using pcl::multigpu::DevicePool;
using pcl::multigpu::BoundsSource;
using pcl::multigpu::KnnIndex;
using pcl::multigpu::KnnOptions;
using pcl::multigpu::KnnResult;
using pcl::multigpu::RadiusResult;

namespace {

constexpr std::size_t kStride = 3 * sizeof (float);

void
poison (KnnResult& r, std::size_t nq, int k)
{
  const std::size_t kk = static_cast<std::size_t> (k);
  r.indices.assign (nq * kk, 0x5a5a5a5a);
  r.sqr_distances.assign (nq * kk, -123.f);
  r.counts.assign (nq, -7);
}

/** \brief Every query's row equals brute force: same indices, same squared distances, count, padding. */
void
expectKnnEqual (const Cloud& ref, const Cloud& q, int k, float radius, const KnnResult& r, const std::string& what)
{
  const float cap2 = std::isinf (radius) ? INFINITY : radius * radius;
  std::size_t n_valid = 0;
  for (std::size_t i = 0; i < size (ref); ++i)
    n_valid += std::isfinite (ref[3 * i]) && std::isfinite (ref[3 * i + 1]) && std::isfinite (ref[3 * i + 2]);
  const int kk = static_cast<int> (std::min<std::size_t> (static_cast<std::size_t> (k), n_valid));
  ASSERT_EQ (r.k, kk) << what;
  ASSERT_EQ (r.n_queries, size (q)) << what;
  std::size_t bad = 0;
  for (std::size_t i = 0; i < size (q) && bad < 5; ++i) {
    const auto expect = bruteKnn (ref, &q[3 * i], k, cap2);
    bool ok = r.counts[i] == static_cast<std::int32_t> (expect.size ());
    for (int j = 0; ok && j < kk; ++j) {
      if (j < static_cast<int> (expect.size ()))
        ok = r.row (i)[j] == expect[j].second && r.distRow (i)[j] == expect[j].first;
      else
        ok = r.row (i)[j] == -1 && std::isinf (r.distRow (i)[j]);
    }
    if (!ok) {
      ++bad;
      ADD_FAILURE () << what << ": query " << i << " (" << q[3 * i] << ", " << q[3 * i + 1] << ", " << q[3 * i + 2]
                     << ") count " << r.counts[i] << " expected " << expect.size () << "; first index "
                     << (kk ? r.row (i)[0] : -2) << " expected " << (expect.empty () ? -1 : expect[0].second);
    }
  }
}

using KnnBackend = BackendTest;

TEST_P (KnnBackend, MatchesBruteForceOnEveryShapeAndQuerySet)
{
  const Shape shapes[] = {Shape::Uniform, Shape::Clustered, Shape::Duplicates, Shape::Planar, Shape::Anisotropic};
  const QuerySet sets[] = {QuerySet::Inside, QuerySet::Around, QuerySet::Far};
  const int ks[] = {1, 2, 7, 32, 33, 40, 64, 65, 100, 128, 129}; // the warp kernels' list sizes (32 R) on both sides
  for (Shape shape : shapes) {
    const Cloud ref = makeCloud (shape, 3000 + rng_ () % 2000, rng_);
    KnnIndex index (pool_);
    index.build (ref.data (), size (ref), kStride, 40);
    for (QuerySet set : sets) {
      const Cloud q = makeQueries (ref, set, 300, rng_);
      for (int k : ks) {
        KnnResult r;
        poison (r, size (q), std::min<int> (k, static_cast<int> (size (ref))));
        index.knn (q.data (), size (q), kStride, k, r);
        expectKnnEqual (ref, q, k, INFINITY, r,
                        std::string (shapeName (shape)) + " set " + std::to_string (int (set)) + " k " + std::to_string (k));
      }
    }
  }
}

TEST_P (KnnBackend, LargeKAndKLargerThanTheCloud)
{
  const Cloud ref = makeCloud (Shape::Uniform, 2500, rng_);
  KnnIndex index (pool_);
  index.build (ref.data (), size (ref), kStride, 1024);
  const Cloud q = makeQueries (ref, QuerySet::Around, 40, rng_);
  KnnResult r;
  index.knn (q.data (), size (q), kStride, 1024, r);
  expectKnnEqual (ref, q, 1024, INFINITY, r, "k=1024");
  index.knn (q.data (), size (q), kStride, 5000, r); // k > n returns all n
  EXPECT_EQ (r.k, 2500);
  expectKnnEqual (ref, q, 5000, INFINITY, r, "k>n");
  for (std::size_t i = 0; i < size (q); ++i) EXPECT_EQ (r.counts[i], 2500);
}

TEST_P (KnnBackend, HybridRadiusCap)
{
  const Cloud ref = makeCloud (Shape::Clustered, 6000, rng_);
  KnnIndex index (pool_);
  index.build (ref.data (), size (ref), kStride, 16);
  const Cloud q = makeQueries (ref, QuerySet::Around, 400, rng_);
  for (float radius : {0.01f, 0.05f, 0.2f}) {
    KnnResult r;
    index.knn (q.data (), size (q), kStride, 16, r, radius);
    expectKnnEqual (ref, q, 16, radius, r, "hybrid r=" + std::to_string (radius));
  }
}

TEST_P (KnnBackend, RadiusSearchWithAndWithoutMaxNn)
{
  const Cloud ref = makeCloud (Shape::Uniform, 8000, rng_);
  KnnIndex index (pool_);
  index.build (ref.data (), size (ref), kStride);
  const Cloud q = makeQueries (ref, QuerySet::Around, 300, rng_);
  for (float radius : {0.05f, 0.15f, 0.6f}) {
    RadiusResult sorted, unsorted, capped;
    index.radiusSearch (q.data (), size (q), kStride, radius, sorted, 0, true);
    index.radiusSearch (q.data (), size (q), kStride, radius, unsorted, 0, false);
    index.radiusSearch (q.data (), size (q), kStride, radius, capped, 10, false);
    ASSERT_EQ (sorted.offsets.size (), size (q) + 1);
    for (std::size_t i = 0; i < size (q); ++i) {
      const auto expect = bruteKnn (ref, &q[3 * i], static_cast<int> (size (ref)), radius * radius);
      const std::int64_t o = sorted.offsets[i], c = sorted.offsets[i + 1] - o;
      ASSERT_EQ (c, static_cast<std::int64_t> (expect.size ())) << "radius " << radius << " query " << i;
      for (std::int64_t j = 0; j < c; ++j) {
        EXPECT_EQ (sorted.indices[o + j], expect[j].second);
        EXPECT_EQ (sorted.sqr_distances[o + j], expect[j].first);
      }
      // Unsorted: the same set.
      ASSERT_EQ (unsorted.offsets[i + 1] - unsorted.offsets[i], c);
      std::set<std::int32_t> a (sorted.indices.begin () + o, sorted.indices.begin () + o + c);
      std::set<std::int32_t> b (unsorted.indices.begin () + unsorted.offsets[i], unsorted.indices.begin () + unsorted.offsets[i] + c);
      EXPECT_EQ (a, b);
      // max_nn: the closest max_nn of them, sorted.
      const std::int64_t cc = capped.offsets[i + 1] - capped.offsets[i];
      ASSERT_EQ (cc, std::min<std::int64_t> (c, 10));
      for (std::int64_t j = 0; j < cc; ++j) EXPECT_EQ (capped.indices[capped.offsets[i] + j], expect[j].second);
    }
  }
}

TEST_P (KnnBackend, NonFinitePointsAreSkippedAndNeverReturned)
{
  Cloud ref = makeCloud (Shape::Uniform, 3000, rng_);
  for (std::size_t i = 0; i < size (ref); i += 7) ref[3 * i + (i % 3)] = (i % 2) ? NAN : INFINITY;
  KnnIndex index (pool_);
  index.build (ref.data (), size (ref), kStride, 10);
  Cloud q = makeQueries (ref, QuerySet::Around, 200, rng_);
  q[0] = NAN;
  q[5] = -INFINITY;
  KnnResult r;
  index.knn (q.data (), size (q), kStride, 10, r);
  expectKnnEqual (ref, q, 10, INFINITY, r, "nan");
  EXPECT_EQ (r.counts[0], 0);
  EXPECT_EQ (r.counts[1], 0);
  for (std::size_t i = 0; i < r.indices.size (); ++i)
    if (r.indices[i] >= 0) EXPECT_NE (r.indices[i] % 7, 0);
  // Self queries: the rows of non-finite points find nothing, the others find themselves first.
  KnnResult s;
  index.selfKnn (5, s);
  expectKnnEqual (ref, ref, 5, INFINITY, s, "self with nan");
  for (std::size_t i = 0; i < size (ref); i += 7) { // nothing found: -1 and +inf, as every short row
    EXPECT_EQ (s.counts[i], 0);
    EXPECT_EQ (s.row (i)[0], -1);
    EXPECT_EQ (s.distRow (i)[4], INFINITY);
  }
  // The same into caller-owned, uninitialised arrays (filled with garbage first).
  const int w = index.rowWidth (5);
  ASSERT_EQ (w, 5);
  std::vector<std::int32_t> oi (size (ref) * 5, 12345), oc (size (ref), 777);
  std::vector<float> od (size (ref) * 5, -3.f);
  index.selfKnnInto (5, pcl::multigpu::KnnOutput{oi.data (), od.data (), oc.data ()});
  EXPECT_EQ (oi, s.indices);
  EXPECT_EQ (od, s.sqr_distances);
  EXPECT_EQ (oc, s.counts);
  std::vector<std::int32_t> qi (size (q) * 10, 9), qc (size (q), 9);
  std::vector<float> qd (size (q) * 10, 9.f);
  index.knnInto (q.data (), size (q), kStride, 10, pcl::multigpu::KnnOutput{qi.data (), qd.data (), qc.data ()});
  EXPECT_EQ (qi, r.indices);
  EXPECT_EQ (qd, r.sqr_distances);
  EXPECT_EQ (qc, r.counts);
  // Indices only (no distance array): the same rows, and the distances recomputed with the engine's
  // formula are its own bits.
  std::vector<std::int32_t> ni (size (q) * 10, 9), nc (size (q), 9), si (size (ref) * 5, 3), sc (size (ref), 3);
  index.knnInto (q.data (), size (q), kStride, 10, pcl::multigpu::KnnOutput{ni.data (), nullptr, nc.data ()});
  index.selfKnnInto (5, pcl::multigpu::KnnOutput{si.data (), nullptr, sc.data ()});
  EXPECT_EQ (ni, r.indices);
  EXPECT_EQ (nc, r.counts);
  EXPECT_EQ (si, s.indices);
  EXPECT_EQ (sc, s.counts);
  int differ = 0;
  for (std::size_t i = 0; i < size (q); ++i)
    for (int j = 0; j < r.counts[i]; ++j) {
      const std::size_t p = static_cast<std::size_t> (ni[10 * i + j]);
      const float d = pcl::multigpu::squaredDistance (q[3 * i], q[3 * i + 1], q[3 * i + 2], ref[3 * p], ref[3 * p + 1], ref[3 * p + 2]);
      differ += d != r.sqr_distances[10 * i + j];
    }
  EXPECT_EQ (differ, 0);
}

TEST_P (KnnBackend, EmptyInputs)
{
  KnnIndex index (pool_);
  index.build (nullptr, 0, kStride);
  const Cloud q = {0.f, 0.f, 0.f, 1.f, 2.f, 3.f};
  KnnResult r;
  index.knn (q.data (), 2, kStride, 5, r);
  EXPECT_EQ (r.k, 0);
  EXPECT_EQ (r.counts, (std::vector<std::int32_t>{0, 0}));
  RadiusResult rr;
  index.radiusSearch (q.data (), 2, kStride, 1.f, rr);
  EXPECT_EQ (rr.offsets, (std::vector<std::int64_t>{0, 0, 0}));
  // All-NaN cloud: an empty index too.
  const Cloud nan3 = {NAN, 0.f, 0.f, 0.f, NAN, 0.f};
  index.build (nan3.data (), 2, kStride);
  EXPECT_EQ (index.validSize (), 0u);
  index.knn (q.data (), 2, kStride, 3, r);
  EXPECT_EQ (r.counts, (std::vector<std::int32_t>{0, 0}));
  // Empty query set on a real index.
  const Cloud ref = makeCloud (Shape::Uniform, 100, rng_);
  index.build (ref.data (), size (ref), kStride);
  index.knn (q.data (), 0, kStride, 3, r);
  EXPECT_EQ (r.n_queries, 0u);
  EXPECT_TRUE (r.indices.empty ());
  // Bad arguments are exceptions.
  EXPECT_THROW (index.knn (q.data (), 2, kStride, 0, r), pcl::multigpu::InvalidArgument);
  EXPECT_THROW (index.knn (q.data (), 2, 8, 3, r), pcl::multigpu::InvalidArgument);
}

TEST_P (KnnBackend, SelfKnnAndFarFromOrigin)
{
  // A scan 10 km from the origin: float spacing there is ~1 mm, the points are 1 m apart on average.
  const Cloud ref = makeCloud (Shape::Planar, 4000, rng_, 0.f);
  Cloud far = ref;
  for (std::size_t i = 0; i < size (far); ++i) {
    far[3 * i] = far[3 * i] * 50.f + 10000.f;
    far[3 * i + 1] = far[3 * i + 1] * 50.f - 10000.f;
    far[3 * i + 2] += 100.f;
  }
  KnnIndex index (pool_);
  index.build (far.data (), size (far), kStride, 12);
  KnnResult r;
  index.selfKnn (12, r);
  expectKnnEqual (far, far, 12, INFINITY, r, "self far");
  for (std::size_t i = 0; i < size (far); ++i) EXPECT_EQ (r.row (i)[0] == static_cast<std::int32_t> (i) || r.distRow (i)[0] == 0.f, true);
}

TEST_P (KnnBackend, StridedInputReadsInPlace)
{
  // 32-byte points (like pcl::PointNormal): xyz then 5 other floats.
  const Cloud ref = makeCloud (Shape::Clustered, 2000, rng_);
  std::vector<float> wide (8 * size (ref), 99.f);
  for (std::size_t i = 0; i < size (ref); ++i) std::copy_n (&ref[3 * i], 3, &wide[8 * i]);
  KnnIndex index (pool_);
  index.build (wide.data (), size (ref), 8 * sizeof (float));
  const Cloud q = makeQueries (ref, QuerySet::Inside, 100, rng_);
  std::vector<float> wq (4 * size (q));
  for (std::size_t i = 0; i < size (q); ++i) std::copy_n (&q[3 * i], 3, &wq[4 * i]);
  KnnResult r;
  index.knn (wq.data (), size (q), 4 * sizeof (float), 9, r);
  expectKnnEqual (ref, q, 9, INFINITY, r, "strided");
}

TEST_P (KnnBackend, ChunkedEqualsUnchunkedAndDeviceResultsEqualHost)
{
  const Cloud ref = makeCloud (Shape::Uniform, 20000, rng_);
  const Cloud q = makeQueries (ref, QuerySet::Around, 5000, rng_);
  KnnIndex index (pool_);
  index.build (ref.data (), size (ref), kStride, 20);
  KnnResult whole, chunked, self_whole, self_chunked;
  index.knn (q.data (), size (q), kStride, 20, whole);
  EXPECT_EQ (index.lastTimings ().chunks, pool_->size ());
  index.selfKnn (20, self_whole);
  index.setMemoryBudget (16 * 1024); // forces many chunks per device
  index.knn (q.data (), size (q), kStride, 20, chunked);
  EXPECT_GT (index.lastTimings ().chunks, pool_->size ());
  index.selfKnn (20, self_chunked);
  EXPECT_EQ (whole.indices, chunked.indices);
  EXPECT_EQ (whole.sqr_distances, chunked.sqr_distances);
  EXPECT_EQ (whole.counts, chunked.counts);
  EXPECT_EQ (self_whole.indices, self_chunked.indices);
  index.setMemoryBudget (0);
  DeviceKnnResult dev;
  index.knnOnDevices (q.data (), size (q), kStride, 20, dev);
  EXPECT_EQ (dev.parts.size (), pool_->size ());
  const KnnResult back = dev.toHost ();
  EXPECT_EQ (back.indices, whole.indices);
  EXPECT_EQ (back.sqr_distances, whole.sqr_distances);
  expectKnnEqual (ref, q, 20, INFINITY, whole, "whole");
}

TEST_P (KnnBackend, RowLabelsNameThePointsInEveryKindOfRow)
{
  // setRowLabels(): every row's index v becomes labels[v], on the device where the rows are found; with
  // ascending labels the rows are those of the unlabelled index mapped entry by entry (ties included),
  // chunked or not, on the devices or in host memory, kNN, self-kNN and radius search; null clears.
  Cloud ref = makeCloud (Shape::Uniform, 12000, rng_);
  for (std::size_t i = 0; i < size (ref); i += 50) std::copy_n (&ref[3 * (i / 2)], 3, &ref[3 * i]); // duplicates: exact ties
  const Cloud q = makeQueries (ref, QuerySet::Around, 3000, rng_);
  std::vector<std::int32_t> labels (size (ref));
  for (std::size_t i = 0; i < labels.size (); ++i) labels[i] = static_cast<std::int32_t> (3 * i + 7);
  KnnIndex index (pool_);
  index.build (ref.data (), size (ref), kStride, 12);
  KnnResult plain_q, plain_self, got;
  RadiusResult plain_r, got_r;
  index.knn (q.data (), size (q), kStride, 12, plain_q);
  index.selfKnn (12, plain_self);
  index.radiusSearch (q.data (), size (q), kStride, 0.05f, plain_r);
  index.setRowLabels (labels.data ());
  EXPECT_TRUE (index.hasRowLabels ());
  auto mapped = [&] (const std::vector<std::int32_t>& v) {
    std::vector<std::int32_t> m (v);
    for (auto& x : m)
      if (x >= 0) x = labels[static_cast<std::size_t> (x)];
    return m;
  };
  for (const std::size_t budget : {std::size_t (0), std::size_t (16 * 1024)}) {
    index.setMemoryBudget (budget);
    index.knn (q.data (), size (q), kStride, 12, got);
    EXPECT_EQ (got.indices, mapped (plain_q.indices)) << budget;
    EXPECT_EQ (got.sqr_distances, plain_q.sqr_distances) << budget;
    index.selfKnn (12, got);
    EXPECT_EQ (got.indices, mapped (plain_self.indices)) << budget;
    index.radiusSearch (q.data (), size (q), kStride, 0.05f, got_r);
    EXPECT_EQ (got_r.offsets, plain_r.offsets) << budget;
    EXPECT_EQ (got_r.indices, mapped (plain_r.indices)) << budget;
    EXPECT_EQ (got_r.sqr_distances, plain_r.sqr_distances) << budget;
  }
  index.setMemoryBudget (0);
  DeviceKnnResult dev;
  index.knnOnDevices (q.data (), size (q), kStride, 12, dev);
  EXPECT_EQ (dev.toHost ().indices, mapped (plain_q.indices));
  index.setRowLabels (nullptr);
  EXPECT_FALSE (index.hasRowLabels ());
  index.knn (q.data (), size (q), kStride, 12, got);
  EXPECT_EQ (got.indices, plain_q.indices);
  labels[5] = -1;
  EXPECT_THROW (index.setRowLabels (labels.data ()), pcl::multigpu::InvalidArgument);
}

TEST_P (KnnBackend, WorkingMemoryWithinATenthOfTheResults)
{
  // Issue 7's bound: the search's own memory (a chunk's copy of the queries and their sort) within 10% of
  // the results, at k = 10, where one sort of every query would be a third of them; 2^20 queries a device
  // (chunks of at least 2^16 queries). The rows stay exact.
  const std::size_t per_device = std::size_t (1) << 20, nq = per_device * pool_->size ();
  const Cloud ref = makeCloud (Shape::Uniform, 50000, rng_);
  const Cloud q = makeQueries (ref, QuerySet::Around, nq, rng_);
  KnnIndex index (pool_);
  index.build (ref.data (), size (ref), kStride, 10);
  DeviceKnnResult dev;
  index.knnOnDevices (q.data (), nq, kStride, 10, dev);
  const double results = static_cast<double> (per_device) * (10 * (sizeof (std::int32_t) + sizeof (float)) + sizeof (std::int32_t));
  EXPECT_GT (index.lastTimings ().chunks, pool_->size ());
  EXPECT_LE (static_cast<double> (index.lastTimings ().scratch_bytes), 0.10 * results) << pool_->describe ();
  EXPECT_GT (index.lastTimings ().scratch_bytes, 0u);
  const KnnResult all = dev.toHost ();
  const Cloud sample (q.begin (), q.begin () + 3 * 200);
  KnnResult head;
  head.k = all.k;
  head.n_queries = 200;
  head.indices.assign (all.indices.begin (), all.indices.begin () + 200 * 10);
  head.sqr_distances.assign (all.sqr_distances.begin (), all.sqr_distances.begin () + 200 * 10);
  head.counts.assign (all.counts.begin (), all.counts.begin () + 200);
  expectKnnEqual (ref, sample, 10, INFINITY, head, "chunked k = 10");
}

TEST_P (KnnBackend, MultiDeviceIdenticalToOneDevice)
{
  const std::string spec = GetParam ();
  const std::string single = spec.rfind ("cpu", 0) == 0 ? "cpu" : "cuda:0";
  auto one = DevicePool::create (single);
  const Cloud ref = makeCloud (Shape::Clustered, 30000, rng_);
  const Cloud q = makeQueries (ref, QuerySet::Around, 7001, rng_);
  KnnIndex a (pool_), b (one);
  a.build (ref.data (), size (ref), kStride, 40);
  b.build (ref.data (), size (ref), kStride, 40);
  KnnResult ra, rb;
  a.knn (q.data (), size (q), kStride, 40, ra);
  b.knn (q.data (), size (q), kStride, 40, rb);
  EXPECT_EQ (ra.indices, rb.indices);
  EXPECT_EQ (ra.sqr_distances, rb.sqr_distances);
  RadiusResult xa, xb;
  a.radiusSearch (q.data (), size (q), kStride, 0.05f, xa, 0, false);
  b.radiusSearch (q.data (), size (q), kStride, 0.05f, xb, 0, false);
  EXPECT_EQ (xa.offsets, xb.offsets);
  EXPECT_EQ (xa.indices, xb.indices); // the same grid order on every device, so even unsorted rows agree
}

TEST_P (KnnBackend, CellSizeDoesNotChangeResults)
{
  const Cloud ref = makeCloud (Shape::Anisotropic, 5000, rng_);
  const Cloud q = makeQueries (ref, QuerySet::Around, 300, rng_);
  KnnResult base;
  for (double h : {0.0, 0.003, 0.05, 1.0, 30.0}) {
    KnnIndex index (pool_);
    index.setCellSize (h);
    index.build (ref.data (), size (ref), kStride);
    KnnResult r;
    index.knn (q.data (), size (q), kStride, 13, r);
    if (h == 0.0) {
      expectKnnEqual (ref, q, 13, INFINITY, r, "auto cell");
      base = r;
    } else {
      EXPECT_EQ (r.indices, base.indices) << "cell " << h;
    }
  }
  // Nor does the order the queries are visited in.
  KnnIndex index (pool_);
  index.setQueryCellOrder (false);
  index.build (ref.data (), size (ref), kStride);
  KnnResult r;
  index.knn (q.data (), size (q), kStride, 13, r);
  EXPECT_EQ (r.indices, base.indices) << "queries in the given order";
  EXPECT_EQ (r.sqr_distances, base.sqr_distances) << "queries in the given order";
}

TEST_P (KnnBackend, BoundsFromTheDevicesGiveTheSameGrid)
{
  // BoundsSource::Devices: each device takes the bounding box of its own copy (on CUDA a reduction on the
  // device) instead of the host pass. The same box, so the same grid: the same valid count and
  // occupied cells, the same kNN rows and the same unsorted radius rows (their order is the grid's), on
  // clouds with NaN points, far from the origin, with -0 and +0 as their lowest coordinate, one point,
  // none valid, and none.
  std::vector<Cloud> clouds;
  Cloud c = makeCloud (Shape::Clustered, 20000, rng_);
  for (std::size_t i = 0; i < 200; ++i) c[3 * (97 * i % 20000) + i % 3] = i % 2 ? NAN : INFINITY;
  clouds.push_back (c);
  Cloud far = makeCloud (Shape::Anisotropic, 8000, rng_);
  for (std::size_t i = 0; i < far.size (); ++i) far[i] = far[i] * 3.f + (i % 3 == 0 ? 1e6f : -2.5e5f);
  clouds.push_back (far);
  Cloud zeros = makeCloud (Shape::Uniform, 6000, rng_);
  for (std::size_t i = 0; i < zeros.size (); ++i) zeros[i] = std::fabs (zeros[i]);
  for (std::size_t i = 0; i < 40; ++i) zeros[3 * (131 * i % 6000) + i % 3] = i % 2 ? -0.f : 0.f;
  clouds.push_back (zeros);
  clouds.push_back (Cloud{0.25f, -1.f, 3.f});
  clouds.push_back (Cloud (30, NAN));
  clouds.push_back (Cloud ());
  for (std::size_t s = 0; s < clouds.size (); ++s) {
    const Cloud& ref = clouds[s];
    const std::size_t n = size (ref);
    const Cloud q = n > 3 ? makeQueries (ref, QuerySet::Around, 1500, rng_) : Cloud{0.f, 0.f, 0.f, 1.f, 2.f, 3.f};
    KnnResult ka, kb;
    RadiusResult ra, rb;
    std::size_t valid[2], cells[2];
    for (int mode = 0; mode < 2; ++mode) {
      KnnIndex index (pool_);
      KnnOptions options;
      options.bounds = mode ? BoundsSource::Devices : BoundsSource::Host;
      index.setOptions (options);
      index.build (ref.data (), n, kStride, 16);
      valid[mode] = index.validSize ();
      cells[mode] = index.occupiedCells ();
      index.knn (q.data (), size (q), kStride, 16, mode ? kb : ka);
      index.radiusSearch (q.data (), size (q), kStride, n > 3 ? 0.05f : 1.f, mode ? rb : ra, 0, false);
    }
    const std::string what = "cloud " + std::to_string (s) + " on " + pool_->describe ();
    EXPECT_EQ (valid[0], valid[1]) << what;
    EXPECT_EQ (cells[0], cells[1]) << what;
    EXPECT_EQ (ka.counts, kb.counts) << what;
    EXPECT_EQ (ka.indices, kb.indices) << what;
    EXPECT_EQ (ka.sqr_distances, kb.sqr_distances) << what;
    EXPECT_EQ (ra.offsets, rb.offsets) << what;
    EXPECT_EQ (ra.indices, rb.indices) << what;
    if (s == 0) expectKnnEqual (ref, q, 16, INFINITY, kb, what + ", bounds from the devices");
  }
}

/** \brief n_other uniform points in [-1, 1]^3 and n_dup copies of one point among them, at random
 *  places in the index order (so that the cluster's tie order is not its storage order). */
Cloud
coincidentCluster (std::size_t n_other, std::size_t n_dup, std::mt19937& rng)
{
  Cloud c = makeCloud (Shape::Uniform, n_other + n_dup, rng);
  std::vector<std::size_t> order (n_other + n_dup);
  for (std::size_t i = 0; i < order.size (); ++i) order[i] = i;
  std::shuffle (order.begin (), order.end (), rng);
  for (std::size_t j = 0; j < n_dup; ++j) {
    c[3 * order[j]] = 0.1f;
    c[3 * order[j] + 1] = -0.2f;
    c[3 * order[j] + 2] = 0.3f;
  }
  return c;
}

TEST (KnnFunctor, CoincidentClusterCostsAboutKCandidatesAQuery)
{
  // 40,000 copies of one point beside 5,000 others: a query at the cluster used to look at all 40,000
  // (L^2 for the cluster's self kNN: 20 s for 100,000 copies on two cores). Now it stops each cell once
  // its list is full of coincident points, with the same rows as brute force (the k smallest indices).
  std::mt19937 rng (7);
  const Cloud ref = coincidentCluster (5000, 40000, rng);
  pcl::multigpu::HostGrid hg;
  hg.build (ref.data (), size (ref), kStride, 16);
  const pcl::multigpu::GridView g = hg.view ();
  const float q0[3] = {0.1f, -0.2f, 0.3f};
  for (int k : {1, 16, 100}) {
    std::vector<std::uint64_t> keys (static_cast<std::size_t> (k));
    pcl::multigpu::KnnList list{keys.data (), k, 0};
    std::uint32_t seen = 0;
    pcl::multigpu::knnSearch (g, q0[0], q0[1], q0[2], INFINITY, list, &seen);
    const auto expect = bruteKnn (ref, q0, k);
    ASSERT_EQ (list.count, k);
    for (int j = 0; j < k; ++j) {
      EXPECT_EQ (list.index (j), expect[static_cast<std::size_t> (j)].second) << "k " << k << " entry " << j;
      EXPECT_EQ (list.dist (j), 0.f);
    }
    // The cluster's cell up to its k-th lowest index, and the (ordinary) cells around it.
    EXPECT_LT (seen, 3000u) << "k " << k;
  }
  // A query beside the cluster still gets every candidate it needs.
  const float q1[3] = {0.1f + 1e-3f, -0.2f, 0.3f};
  std::vector<std::uint64_t> keys (16);
  pcl::multigpu::KnnList list{keys.data (), 16, 0};
  pcl::multigpu::knnSearch (g, q1[0], q1[1], q1[2], INFINITY, list);
  const auto expect = bruteKnn (ref, q1, 16);
  for (int j = 0; j < 16; ++j) EXPECT_EQ (list.index (j), expect[static_cast<std::size_t> (j)].second);
}

TEST_P (KnnBackend, CoincidentClusterBesideOtherPoints)
{
  // 60,000 copies of one point among 20,000 others, searched on the backend (the warp kernel on CUDA
  // skips the rest of a cell as the functor does): sampled self rows and query rows (at the cluster,
  // just beside it, anywhere) equal brute force, for both kernels.
  const Cloud ref = coincidentCluster (20000, 60000, rng_);
  Cloud q;
  std::vector<std::size_t> sample;
  std::uniform_int_distribution<std::size_t> pick (0, size (ref) - 1);
  for (int i = 0; i < 300; ++i) sample.push_back (pick (rng_));
  for (std::size_t i : sample) q.insert (q.end (), &ref[3 * i], &ref[3 * i] + 3);
  for (int i = 0; i < 100; ++i) {
    const float e = 1e-4f * static_cast<float> (i + 1);
    q.insert (q.end (), {0.1f + e, -0.2f - 0.5f * e, 0.3f});
  }
  const Cloud around = makeQueries (ref, QuerySet::Around, 100, rng_);
  q.insert (q.end (), around.begin (), around.end ());
  for (int k : {16, 40, 129}) {
    for (auto kernel : {pcl::multigpu::KnnKernel::Warp, pcl::multigpu::KnnKernel::ThreadPerQuery}) {
      KnnIndex index (pool_);
      index.setKernel (kernel);
      index.build (ref.data (), size (ref), kStride, k);
      KnnResult r;
      index.knn (q.data (), size (q), kStride, k, r);
      expectKnnEqual (ref, q, k, INFINITY, r, "cluster queries k " + std::to_string (k));
      KnnResult self;
      index.selfKnn (k, self);
      for (std::size_t t = 0; t < sample.size (); ++t) {
        const std::size_t i = sample[t];
        for (int j = 0; j < self.k; ++j) {
          ASSERT_EQ (self.row (i)[j], r.row (t)[j]) << "self row " << i << " k " << k;
          ASSERT_EQ (self.distRow (i)[j], r.distRow (t)[j]) << "self row " << i << " k " << k;
        }
      }
    }
  }
}

TEST_P (KnnBackend, ThreadAndWarpKernelsGiveTheSameRows)
{
  // KnnKernel::ThreadPerQuery runs the portable functor (knn_kernel.h) a thread a query; the default, a warp
  // a query (knn_warp.cuh), must give the same rows, bit for bit, at every list size (k <= 128 on CUDA;
  // larger k always take the thread kernel). On the CPU backend both are the one loop.
  const Cloud ref = makeCloud (Shape::Clustered, 30000, rng_);
  const Cloud q = makeQueries (ref, QuerySet::Around, 4000, rng_);
  for (int k : {1, 7, 32, 33, 64, 65, 128}) {
    KnnResult r[2];
    for (int v = 0; v < 2; ++v) {
      KnnIndex index (pool_);
      index.setKernel (v ? pcl::multigpu::KnnKernel::ThreadPerQuery : pcl::multigpu::KnnKernel::Warp);
      index.build (ref.data (), size (ref), kStride, k);
      index.knn (q.data (), size (q), kStride, k, r[v]);
    }
    EXPECT_EQ (r[0].counts, r[1].counts) << "k " << k;
    EXPECT_EQ (r[0].indices, r[1].indices) << "k " << k;
    EXPECT_EQ (r[0].sqr_distances, r[1].sqr_distances) << "k " << k;
  }
}

INSTANTIATE_TEST_SUITE_P (Backends, KnnBackend, testing::ValuesIn (backendSpecs ()), specName);

} // namespace
