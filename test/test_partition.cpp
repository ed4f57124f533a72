// The spatial partition (grid/partition.h) and the partitioned kNN (knn/partitioned_knn.h): every row equal
// to the unpartitioned KnnIndex's, bit for bit, for any number of partitions, streamed or resident, on any
// pool, and over in-process ranks (threadCommunicators); the MPI ranks' cases are in test_mpi_knn.cpp.
#include <gtest/gtest.h>

#include <set>
#include <string>
#include <thread>

#include "pcl_multigpu/grid/partition.h"
#include "pcl_multigpu/knn/partitioned_knn.h"
#include "pcl_multigpu/runtime/comm.h"
#include "partition_cases.h"
#include "test_common.h"

using namespace pcl_multigpu_test;
using pcl::multigpu::DevicePool;
using pcl::multigpu::KnnResult;
using pcl::multigpu::PartitionedKnnIndex;
using pcl::multigpu::PartitionedKnnResult;
using pcl::multigpu::PartitionedRadiusResult;
using pcl::multigpu::PartitionOptions;
using pcl::multigpu::SpatialPartition;

namespace {
constexpr std::size_t kStride = 3 * sizeof (float);
} // namespace

TEST (SpatialPartition, BalancedOwnedOnceAndHaloIsTheTouchingCells)
{
  std::mt19937 rng (11);
  const Cloud c = makeCloud (Shape::Uniform, 40000, rng);
  auto comm = pcl::multigpu::selfCommunicator ();
  for (int parts : {1, 2, 5, 8}) {
    const SpatialPartition sp = SpatialPartition::make (c.data (), size (c), kStride, parts, 16.0, *comm);
    ASSERT_EQ (sp.parts (), parts);
    EXPECT_EQ (sp.validPoints (), size (c));
    std::uint64_t total = 0;
    for (const std::uint64_t s : sp.partSizes ()) {
      total += s;
      // Cuts land within 1/256 of a part's share (and a cell's points) of the target.
      EXPECT_NEAR (static_cast<double> (s), static_cast<double> (size (c)) / parts, 0.02 * size (c) / parts + 64) << parts;
    }
    EXPECT_EQ (total, size (c));
    // The halo of a point: exactly the owners, other than its own, of the 3x3x3 cells around its cell.
    const auto& gp = sp.grid ();
    for (std::size_t i = 0; i < size (c); i += 37) {
      const float* p = &c[3 * i];
      int got[pcl::multigpu::kMaxHaloParts];
      const int n = sp.haloParts (p[0], p[1], p[2], got);
      std::set<int> want;
      const int own = sp.ownerOfPoint (p[0], p[1], p[2]);
      std::int32_t cell[3];
      for (int a = 0; a < 3; ++a)
        cell[a] = std::min (gp.dims[a] - 1, std::max (0, static_cast<std::int32_t> ((p[a] - gp.lo[a]) / gp.h)));
      for (int dz = -1; dz <= 1; ++dz)
        for (int dy = -1; dy <= 1; ++dy)
          for (int dx = -1; dx <= 1; ++dx) {
            const std::int32_t x = cell[0] + dx, y = cell[1] + dy, z = cell[2] + dz;
            if (x < 0 || y < 0 || z < 0 || x >= gp.dims[0] || y >= gp.dims[1] || z >= gp.dims[2]) continue;
            const int o = sp.ownerOfKey (pcl::multigpu::mortonEncode (x, y, z));
            if (o != own) want.insert (o);
          }
      EXPECT_EQ (std::set<int> (got, got + n), want) << "point " << i << " with " << parts << " parts";
    }
  }
}

TEST (SpatialPartition, TheSameCutsFromAnySplitOfThePointsOverRanks)
{
  std::mt19937 rng (12);
  const Cloud c = mixedCloud (30000, rng);
  const SpatialPartition one = SpatialPartition::make (c.data (), size (c), kStride, 6, 20.0, *pcl::multigpu::selfCommunicator ());
  for (int ranks : {2, 3}) {
    auto comms = pcl::multigpu::threadCommunicators (ranks);
    std::vector<SpatialPartition> got (static_cast<std::size_t> (ranks));
    std::vector<std::thread> threads;
    for (int r = 0; r < ranks; ++r)
      threads.emplace_back ([&, r] {
        // Uneven shares: the last rank takes the rest.
        const std::size_t b = size (c) * static_cast<std::size_t> (r) / (ranks + 1), e = r + 1 == ranks ? size (c) : size (c) * (r + 1) / (ranks + 1);
        got[static_cast<std::size_t> (r)] = SpatialPartition::make (c.data () + 3 * b, e - b, kStride, 6, 20.0, *comms[static_cast<std::size_t> (r)]);
      });
    for (auto& t : threads) t.join ();
    for (const auto& sp : got) {
      EXPECT_EQ (sp.partSizes (), one.partSizes ()) << ranks << " ranks";
      EXPECT_EQ (sp.grid ().h, one.grid ().h) << ranks << " ranks";
    }
  }
}

TEST (SpatialPartition, SurfaceCellsFollowTheOccupiedCellsNotTheBox)
{
  // Points on a plane: the volume rule's cells would hold hundreds of points; the sketch's count of the
  // occupied cells brings them near the target.
  std::mt19937 rng (13);
  const Cloud c = makeCloud (Shape::Planar, 50000, rng);
  Cloud tilted = c;
  for (std::size_t i = 0; i < size (c); ++i) tilted[3 * i + 2] = 0.3f * c[3 * i] + 0.01f * std::sin (40.f * c[3 * i + 1]);
  const SpatialPartition sp = SpatialPartition::make (tilted.data (), size (tilted), kStride, 4, 16.0, *pcl::multigpu::selfCommunicator ());
  const double occupancy = static_cast<double> (size (tilted)) / sp.occupiedCellsEstimate ();
  EXPECT_GT (occupancy, 16.0 / 3.0);
  EXPECT_LT (occupancy, 16.0 * 3.0);
}

using PartitionedKnn = BackendTest;

/** \brief Build index over the cloud in `parts` partitions a rank, with cells sized for k. */
void
buildInParts (PartitionedKnnIndex& index, const Cloud& ref, int parts, int k)
{
  PartitionOptions o;
  o.parts_per_rank = parts;
  index.setOptions (o);
  index.build (ref.data (), size (ref), kStride, k);
}

TEST_P (PartitionedKnn, RowsEqualTheUnpartitionedIndexForAnyPartitionCount)
{
  std::mt19937 rng (21);
  const Cloud ref = mixedCloud (24000, rng);
  const Cloud inside = makeQueries (ref, QuerySet::Around, 3000, rng);
  const Cloud far = makeQueries (ref, QuerySet::Far, 300, rng);
  for (int k : {1, 8, 40}) {
    const KnnResult want_self = reference (ref, nullptr, k);
    const KnnResult want_q = reference (ref, &inside, k);
    const KnnResult want_far = reference (ref, &far, k);
    for (int parts : {1, 2, 3, 7}) {
      PartitionedKnnIndex index (pool_);
      buildInParts (index, ref, parts, k);
      const std::string what = GetParam () + ", k " + std::to_string (k) + ", " + std::to_string (parts) + " parts";
      PartitionedKnnResult got;
      index.selfKnn (k, got);
      expectSameRows (want_self, got, 0, what + ", self");
      index.knn (inside.data (), size (inside), kStride, k, got);
      expectSameRows (want_q, got, 0, what + ", queries around the box");
      index.knn (far.data (), size (far), kStride, k, got);
      expectSameRows (want_far, got, 0, what + ", queries far outside");
      // At k = 40 far queries' k-th neighbours lie beyond one partition's covered blocks: some rows were
      // sent on (the second round ran).
      if (parts > 1 && k == 40) EXPECT_GT (index.stats ().queries_forwarded, 0u) << what;
      if (parts > 1) EXPECT_GT (index.stats ().halo_points, 0u) << what;
    }
  }
}

TEST_P (PartitionedKnn, HybridCapKLargerThanTheCloudAndEmptyInputs)
{
  std::mt19937 rng (22);
  const Cloud ref = mixedCloud (3000, rng);
  const Cloud q = makeQueries (ref, QuerySet::Around, 500, rng);
  PartitionedKnnIndex index (pool_);
  buildInParts (index, ref, 4, 16);
  PartitionedKnnResult got;
  index.knn (q.data (), size (q), kStride, 30, got, 0.15f);
  expectSameRows (reference (ref, &q, 30, 0.15f), got, 0, GetParam () + ", radius cap");
  index.selfKnn (5000, got); // k above the cloud: every valid point, the width the valid count
  expectSameRows (reference (ref, nullptr, 5000), got, 0, GetParam () + ", k > n");

  PartitionedKnnIndex empty (pool_);
  PartitionOptions o;
  o.parts_per_rank = 4;
  empty.setOptions (o);
  empty.build (nullptr, 0, kStride, 8);
  empty.knn (q.data (), size (q), kStride, 8, got);
  EXPECT_EQ (got.k, 0);
  EXPECT_EQ (got.n_queries, size (q));
  EXPECT_THROW (index.knn (nullptr, 3, kStride, 8, got), pcl::multigpu::InvalidArgument);
  EXPECT_THROW (index.selfKnn (0, got), pcl::multigpu::InvalidArgument);
}

TEST_P (PartitionedKnn, RadiusRowsEqualTheUnpartitionedIndex)
{
  // Radii from well inside a cell (nearly every row closes in its own partition) to several cells (rows
  // near a cut are sent on, and their pieces merge at the rank that asked); max_nn takes the hybrid path.
  std::mt19937 rng (25);
  const Cloud ref = mixedCloud (20000, rng);
  Cloud q = makeQueries (ref, QuerySet::Around, 1500, rng);
  const Cloud far = makeQueries (ref, QuerySet::Far, 100, rng);
  q.insert (q.end (), far.begin (), far.end ());
  q[3 * 5] = NAN; // finds nothing
  for (const float radius : {0.f, 0.05f, 0.3f, 1.5f})
    for (int parts : {1, 3, 7}) {
      PartitionedKnnIndex index (pool_);
      buildInParts (index, ref, parts, 16);
      const std::string what = GetParam () + ", radius " + std::to_string (radius) + ", " + std::to_string (parts) + " parts";
      PartitionedRadiusResult got;
      index.radiusSearch (q.data (), size (q), kStride, radius, got);
      expectSameRadiusRows (referenceRadius (ref, q, radius), got, 0, what);
      if (parts > 1 && radius >= 1.f) EXPECT_GT (index.stats ().queries_forwarded, 0u) << what;
      index.radiusSearch (q.data (), size (q), kStride, radius, got, 10);
      expectSameRadiusRows (referenceRadius (ref, q, radius, 10), got, 0, what + ", max_nn 10");
    }
  PartitionedKnnIndex index (pool_);
  index.build (ref.data (), size (ref), kStride, 16);
  PartitionedRadiusResult got;
  EXPECT_THROW (index.radiusSearch (q.data (), size (q), kStride, -1.f, got), pcl::multigpu::InvalidArgument);
  EXPECT_THROW (index.radiusSearch (q.data (), size (q), kStride, NAN, got), pcl::multigpu::InvalidArgument);
}

TEST_P (PartitionedKnn, StreamedOutOfCoreUnderASmallMemoryBudget)
{
  // A budget that holds about a sixth of the points' indexes: the partitions multiply and stream through
  // the devices, built for their queries and given back; the rows do not move.
  std::mt19937 rng (23);
  const Cloud ref = mixedCloud (30000, rng);
  const Cloud q = makeQueries (ref, QuerySet::Inside, 2000, rng);
  PartitionedKnnIndex index (pool_);
  PartitionOptions o;
  o.device_memory = 30000 * 64 / 3; // half of it for an index: 1/6 of the points
  index.setOptions (o);
  index.build (ref.data (), size (ref), kStride, 16);
  EXPECT_FALSE (index.stats ().resident);
  EXPECT_GE (index.stats ().parts, 6);
  EXPECT_EQ (index.stats ().parts % static_cast<int> (pool_->size ()), 0);
  PartitionedKnnResult got;
  index.selfKnn (16, got);
  expectSameRows (reference (ref, nullptr, 16), got, 0, GetParam () + ", streamed self");
  index.knn (q.data (), size (q), kStride, 16, got);
  expectSameRows (reference (ref, &q, 16), got, 0, GetParam () + ", streamed queries");
  // Rows sent on to streamed partitions (round two) are searched over an index of the points within their
  // caps (capIndex) where they are few: the same rows. Queries near the cloud, at k = 16 and 40, and far
  // ones (whose caps reach far: the whole partition's index).
  std::uint64_t capped = 0, forwarded = 0;
  const Cloud around = makeQueries (ref, QuerySet::Around, 3000, rng), far = makeQueries (ref, QuerySet::Far, 200, rng);
  for (const int k : {16, 40}) {
    index.selfKnn (k, got);
    expectSameRows (reference (ref, nullptr, k), got, 0, GetParam () + ", streamed self, k " + std::to_string (k));
    capped += index.stats ().capped_searches;
    forwarded += index.stats ().queries_forwarded;
    EXPECT_LE (index.stats ().capped_points, ref.size () / 3 / 4 * index.stats ().capped_searches);
    index.knn (around.data (), size (around), kStride, k, got);
    expectSameRows (reference (ref, &around, k), got, 0, GetParam () + ", streamed queries around, k " + std::to_string (k));
    capped += index.stats ().capped_searches;
    forwarded += index.stats ().queries_forwarded;
    index.knn (far.data (), size (far), kStride, k, got);
    expectSameRows (reference (ref, &far, k), got, 0, GetParam () + ", streamed far queries, k " + std::to_string (k));
  }
  EXPECT_GT (forwarded, 0u);
  EXPECT_GT (capped, 0u) << "no round-two search over a capped index";
  // Radius search, streamed: a few queries a partition (the capped indexes of round one and two), and
  // many (the partitions' own indexes), at radii inside a cell and across several.
  for (const float radius : {0.05f, 0.3f}) {
    PartitionedRadiusResult rows;
    const Cloud few (around.begin (), around.begin () + 3 * 60);
    index.radiusSearch (few.data (), size (few), kStride, radius, rows);
    expectSameRadiusRows (referenceRadius (ref, few, radius), rows, 0, GetParam () + ", streamed radius, 60 queries, r " + std::to_string (radius));
    EXPECT_GT (index.stats ().capped_searches, 0u) << radius;
    if (radius > 0.1f) EXPECT_GT (index.stats ().capped_points, 0u) << radius; // indexes of some points, not only none
    index.radiusSearch (around.data (), size (around), kStride, radius, rows);
    expectSameRadiusRows (referenceRadius (ref, around, radius), rows, 0, GetParam () + ", streamed radius, r " + std::to_string (radius));
  }
}

TEST_P (PartitionedKnn, InProcessRanksGiveEachTheirRowsOfTheSameAnswer)
{
  std::mt19937 rng (24);
  const Cloud ref = mixedCloud (20000, rng);
  const Cloud q = makeQueries (ref, QuerySet::Around, 2400, rng);
  const int k = 12;
  const KnnResult want_self = reference (ref, nullptr, k);
  const KnnResult want_q = reference (ref, &q, k);
  const pcl::multigpu::RadiusResult want_radius = referenceRadius (ref, q, 0.9f);
  for (int ranks : {2, 3, 4}) {
    auto comms = pcl::multigpu::threadCommunicators (ranks);
    std::vector<PartitionedKnnResult> self (static_cast<std::size_t> (ranks)), rows (static_cast<std::size_t> (ranks));
    std::vector<PartitionedRadiusResult> radius_rows (static_cast<std::size_t> (ranks));
    std::vector<std::size_t> p0 (static_cast<std::size_t> (ranks)), q0 (static_cast<std::size_t> (ranks));
    std::vector<std::thread> threads;
    std::vector<std::string> errors (static_cast<std::size_t> (ranks));
    for (int r = 0; r < ranks; ++r)
      threads.emplace_back ([&, r] {
        try {
          // Uneven shares: rank 0 the first third; with more than two ranks rank 1 none (it still owns
          // partitions and answers queries) and ranks 2.. the rest in equal parts.
          const std::size_t n = size (ref), third = n / 3;
          const int rest = ranks == 2 ? 1 : ranks - 2, first_rest = ranks == 2 ? 1 : 2;
          auto cut = [&] (int c) {
            return c == 0 ? 0 : (c < first_rest ? third : third + (n - third) * static_cast<std::size_t> (c - first_rest) / rest);
          };
          const std::size_t b = cut (r), e = r + 1 == ranks ? n : cut (r + 1);
          const std::size_t qb = size (q) * static_cast<std::size_t> (r) / ranks, qe = size (q) * (r + 1) / ranks;
          p0[static_cast<std::size_t> (r)] = b;
          q0[static_cast<std::size_t> (r)] = qb;
          PartitionedKnnIndex index (DevicePool::create (GetParam ()), comms[static_cast<std::size_t> (r)]);
          PartitionOptions o;
          o.parts_per_rank = r % 2 ? 1 : 2; // agreed by the largest
          index.setOptions (o);
          index.build (ref.data () + 3 * b, e - b, kStride, k);
          index.selfKnn (k, self[static_cast<std::size_t> (r)]);
          index.knn (q.data () + 3 * qb, qe - qb, kStride, k, rows[static_cast<std::size_t> (r)]);
          index.radiusSearch (q.data () + 3 * qb, qe - qb, kStride, 0.9f, radius_rows[static_cast<std::size_t> (r)]);
        } catch (const std::exception& ex) {
          errors[static_cast<std::size_t> (r)] = ex.what ();
        }
      });
    for (auto& t : threads) t.join ();
    for (int r = 0; r < ranks; ++r) {
      ASSERT_EQ (errors[static_cast<std::size_t> (r)], "") << "rank " << r;
      const std::string what = GetParam () + ", rank " + std::to_string (r) + " of " + std::to_string (ranks);
      expectSameRows (want_self, self[static_cast<std::size_t> (r)], p0[static_cast<std::size_t> (r)], what + ", self");
      expectSameRows (want_q, rows[static_cast<std::size_t> (r)], q0[static_cast<std::size_t> (r)], what + ", queries");
      expectSameRadiusRows (want_radius, radius_rows[static_cast<std::size_t> (r)], q0[static_cast<std::size_t> (r)], what + ", radius");
    }
  }
}

TEST (PartitionedKnnRanks, BadInputOnOneRankThrowsOnEveryRank)
{
  auto comms = pcl::multigpu::threadCommunicators (3);
  std::vector<int> threw (3, 0);
  std::vector<std::thread> threads;
  for (int r = 0; r < 3; ++r)
    threads.emplace_back ([&, r] {
      std::vector<float> pts (300, 0.5f);
      PartitionedKnnIndex index (DevicePool::create ("cpu"), comms[static_cast<std::size_t> (r)]);
      try {
        index.build (r == 1 ? nullptr : pts.data (), 100, kStride, 8);
      } catch (const pcl::multigpu::InvalidArgument&) {
        threw[static_cast<std::size_t> (r)] = 1;
      }
    });
  for (auto& t : threads) t.join ();
  EXPECT_EQ (threw, std::vector<int> (3, 1));
}

INSTANTIATE_TEST_SUITE_P (Backends, PartitionedKnn, testing::ValuesIn (backendSpecs ()), specName);
