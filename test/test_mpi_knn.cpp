// The partitioned kNN across MPI processes (ctest test_mpi_knn_np1..4, label mpi): each rank gives an
// uneven share of one seeded cloud and of the queries, and its rows must equal the rows of that share in
// the single-process, unpartitioned KnnIndex, bit for bit, whatever the rank count: resident, streamed under
// a small device memory budget, with a radius cap, with queries far outside the box; and radius search. mpi_main.h runs the
// tests on every rank. Each rank uses the default pool (PCL_MULTIGPU_DEVICES, else its GPUs, else the CPU).
#include <gtest/gtest.h>

#include <string>

#include "mpi_main.h"
#include "partition_cases.h"
#include "pcl_multigpu/runtime/comm_mpi.h"

using namespace pcl_multigpu_test;
namespace mg = pcl::multigpu;

namespace {

constexpr std::size_t kStride = 3 * sizeof (float);

/** \brief Rank r's share [begin, end) of n items: uneven (rank r's weight r + 1), the last rank's to the end. */
void
share (std::size_t n, int rank, int ranks, std::size_t& begin, std::size_t& end)
{
  const std::size_t total = static_cast<std::size_t> (ranks) * (ranks + 1) / 2;
  auto cut = [&] (int r) { return n * (static_cast<std::size_t> (r) * (r + 1) / 2) / total; };
  begin = cut (rank);
  end = rank + 1 == ranks ? n : cut (rank + 1);
}


} // namespace

TEST (MpiPartitionedKnn, EveryRankGetsTheRowsOfItsShare)
{
  const mg::Communicator::Ptr comm = mg::mpiCommunicator ();
  std::mt19937 rng (31);
  const Cloud ref = mixedCloud (30000, rng);
  const Cloud q = makeQueries (ref, QuerySet::Around, 2000, rng);
  const Cloud far = makeQueries (ref, QuerySet::Far, 200, rng);
  std::size_t b, e, qb, qe, fb, fe;
  share (size (ref), comm->rank (), comm->size (), b, e);
  share (size (q), comm->size () - 1 - comm->rank (), comm->size (), qb, qe); // the other way round
  share (size (far), comm->rank (), comm->size (), fb, fe);
  for (const int k : {1, 16}) {
    const mg::KnnResult want_self = reference (ref, nullptr, k), want_q = reference (ref, &q, k), want_far = reference (ref, &far, k);
    for (const int parts : {0, 3}) {
      mg::PartitionedKnnIndex index (nullptr, comm);
      mg::PartitionOptions o;
      o.parts_per_rank = parts;
      index.setOptions (o);
      index.build (ref.data () + 3 * b, e - b, kStride, k);
      EXPECT_EQ (index.localOffset (), b);
      EXPECT_EQ (index.globalSize (), size (ref));
      const std::string what = "rank " + std::to_string (comm->rank ()) + " of " + std::to_string (comm->size ()) + ", k " + std::to_string (k) +
                               ", parts a rank " + std::to_string (index.stats ().parts_per_rank);
      mg::PartitionedKnnResult got;
      index.selfKnn (k, got);
      expectSameRows (want_self, got, b, what + ", self");
      index.knn (q.data () + 3 * qb, qe - qb, kStride, k, got);
      expectSameRows (want_q, got, qb, what + ", queries");
      index.knn (far.data () + 3 * fb, fe - fb, kStride, k, got);
      expectSameRows (want_far, got, fb, what + ", far queries");
    }
  }
}

TEST (MpiPartitionedKnn, StreamedAndCappedRowsToo)
{
  const mg::Communicator::Ptr comm = mg::mpiCommunicator ();
  std::mt19937 rng (32);
  const Cloud ref = mixedCloud (20000, rng);
  const Cloud q = makeQueries (ref, QuerySet::Inside, 1500, rng);
  std::size_t b, e, qb, qe;
  share (size (ref), comm->rank (), comm->size (), b, e);
  share (size (q), comm->rank (), comm->size (), qb, qe);
  mg::PartitionedKnnIndex index (nullptr, comm);
  mg::PartitionOptions o;
  o.device_memory = 20000 * 64 / 4; // a small budget: several partitions a rank, streamed
  index.setOptions (o);
  index.build (ref.data () + 3 * b, e - b, kStride, 12);
  EXPECT_FALSE (index.stats ().resident);
  const std::string what = "rank " + std::to_string (comm->rank ()) + " of " + std::to_string (comm->size ());
  mg::PartitionedKnnResult got;
  index.selfKnn (12, got);
  expectSameRows (reference (ref, nullptr, 12), got, b, what + ", streamed self");
  index.knn (q.data () + 3 * qb, qe - qb, kStride, 24, got, 0.12f);
  expectSameRows (reference (ref, &q, 24, 0.12f), got, qb, what + ", radius cap");
}

TEST (MpiPartitionedKnn, RadiusRowsOfEachShare)
{
  // A radius of several cells: rows near the cuts are sent on to other ranks' partitions and their
  // pieces merge at the rank that asked.
  const mg::Communicator::Ptr comm = mg::mpiCommunicator ();
  std::mt19937 rng (33);
  const Cloud ref = mixedCloud (20000, rng);
  Cloud q = makeQueries (ref, QuerySet::Around, 1500, rng);
  const Cloud far = makeQueries (ref, QuerySet::Far, 100, rng);
  q.insert (q.end (), far.begin (), far.end ());
  std::size_t b, e, qb, qe;
  share (size (ref), comm->rank (), comm->size (), b, e);
  share (size (q), comm->size () - 1 - comm->rank (), comm->size (), qb, qe);
  mg::PartitionedKnnIndex index (nullptr, comm);
  mg::PartitionOptions o;
  o.parts_per_rank = 2;
  index.setOptions (o);
  index.build (ref.data () + 3 * b, e - b, kStride, 16);
  const std::string what = "rank " + std::to_string (comm->rank ()) + " of " + std::to_string (comm->size ());
  for (const float radius : {0.1f, 1.2f}) {
    mg::PartitionedRadiusResult got;
    index.radiusSearch (q.data () + 3 * qb, qe - qb, kStride, radius, got);
    expectSameRadiusRows (referenceRadius (ref, q, radius), got, qb, what + ", radius " + std::to_string (radius));
  }
}

TEST (MpiPartitionedKnn, BadInputOnOneRankThrowsOnEveryRank)
{
  const mg::Communicator::Ptr comm = mg::mpiCommunicator ();
  std::vector<float> pts (300, 0.25f);
  mg::PartitionedKnnIndex index (nullptr, comm);
  const bool bad = comm->rank () == comm->size () - 1;
  EXPECT_THROW (index.build (bad ? nullptr : pts.data (), 100, kStride, 8), mg::InvalidArgument);
}

int
main (int argc, char** argv)
{
  return runMpiTests (argc, argv, "test_mpi_knn");
}
