// DistributedKdSearch (the PCL-facing distributed search, issue 29) on in-process ranks of every backend:
// each rank's rows equal MultiGpuKdSearch's on the whole cloud, resident and streamed; collective errors.
// The normals and their orientation over partitions: each rank's equal one process's on the whole cloud.
// The partitioned ICP: IcpEngine's pairs, and the same pose bits for every rank count.
// The smoothing over ranks: each rank's points equal one TaubinSmoother's on the whole cloud.
// test_mpi_search runs the same cases on MPI ranks.
#include <gtest/gtest.h>

#include <thread>

#include "distributed_icp_cases.h"
#include "distributed_normals_cases.h"
#include "distributed_search_cases.h"
#include "distributed_smoothing_cases.h"
#include "test_common.h"

using namespace pcl_multigpu_test;
namespace mg = pcl::multigpu;

using DistributedSearch = BackendTest;

TEST_P (DistributedSearch, EachRankGetsTheWholeCloudsRowsOfItsShare)
{
  for (const int ranks : {1, 2, 3})
    for (const bool streamed : {false, true}) {
      auto comms = mg::threadCommunicators (ranks);
      std::vector<std::string> errors (static_cast<std::size_t> (ranks));
      std::vector<std::thread> threads;
      for (int r = 0; r < ranks; ++r)
        threads.emplace_back ([&, r] {
          mg::PartitionOptions o;
          if (streamed) o.device_memory = 12000 * 64 / 4; // several partitions a rank, streamed
          try {
            errors[static_cast<std::size_t> (r)] = distributedSearchMismatch (comms[static_cast<std::size_t> (r)], mg::DevicePool::create (GetParam ()), o);
          } catch (const std::exception& ex) {
            errors[static_cast<std::size_t> (r)] = std::string ("threw: ") + ex.what ();
          }
        });
      for (auto& t : threads) t.join ();
      for (int r = 0; r < ranks; ++r)
        EXPECT_EQ (errors[static_cast<std::size_t> (r)], "") << GetParam () << ", rank " << r << " of " << ranks << (streamed ? ", streamed" : "");
    }
}

/** \brief Run case(comm, pool, options) on `ranks` thread ranks; each rank's message ("" when it passed). */
template <typename Case>
std::vector<std::string>
onThreadRanks (int ranks, const std::string& spec, const mg::PartitionOptions& o, const Case& run_case)
{
  auto comms = mg::threadCommunicators (ranks);
  std::vector<std::string> errors (static_cast<std::size_t> (ranks));
  std::vector<std::thread> threads;
  for (int r = 0; r < ranks; ++r)
    threads.emplace_back ([&, r] {
      try {
        errors[static_cast<std::size_t> (r)] = run_case (comms[static_cast<std::size_t> (r)], mg::DevicePool::create (spec), o);
      } catch (const std::exception& ex) {
        errors[static_cast<std::size_t> (r)] = std::string ("threw: ") + ex.what ();
      }
    });
  for (auto& t : threads) t.join ();
  return errors;
}

/** \brief run_case on 1, 2 and 3 thread ranks of the backend `spec`, on 2 streamed (several partitions a rank
 *  under a device budget of `points` x 16 B); every rank's message must be empty. */
template <typename Case>
void
expectOnOneToThreeRanks (const std::string& spec, std::size_t points, const Case& run_case)
{
  for (const int ranks : {1, 2, 3}) {
    const bool streamed = ranks == 2;
    mg::PartitionOptions o;
    if (streamed) o.device_memory = points * 64 / 4;
    const std::vector<std::string> errors = onThreadRanks (ranks, spec, o, run_case);
    for (int r = 0; r < ranks; ++r)
      EXPECT_EQ (errors[static_cast<std::size_t> (r)], "") << spec << ", rank " << r << " of " << ranks << (streamed ? ", streamed" : "");
  }
}

TEST_P (DistributedSearch, NormalsAndOrientationEqualOneProcesssOverTheWholeCloud)
{
  expectOnOneToThreeRanks (GetParam (), 6000, distributedNormalsMismatch);
}

TEST_P (DistributedSearch, IcpStepsEqualOneRanksBitForBitAndIcpEnginesPairs)
{
  expectOnOneToThreeRanks (GetParam (), 6000, distributedIcpMismatch);
}

TEST_P (DistributedSearch, SmoothingEqualsOneProcesssOverTheWholeCloud)
{
  expectOnOneToThreeRanks (GetParam (), 5000, distributedSmoothingMismatch);
}

TEST (DistributedSearchErrors, ABadCallOnOneRankThrowsOnEveryRank)
{
  auto comms = mg::threadCommunicators (2);
  std::vector<int> threw (10, 0);
  std::vector<std::thread> threads;
  for (int r = 0; r < 2; ++r)
    threads.emplace_back ([&, r] {
      mg::DistributedKdSearch<pcl::PointXYZ> ds (comms[static_cast<std::size_t> (r)], mg::DevicePool::create ("cpu"));
      std::vector<pcl::Indices> gi;
      std::vector<std::vector<float>> gd;
      XyzCloud::Ptr cloud = distributedTestCloud (500, 7 + r);
      try { // a null cloud on one rank
        ds.setInputCloud (r == 0 ? cloud : XyzCloud::Ptr ());
      } catch (const mg::InvalidArgument&) {
        threw[static_cast<std::size_t> (r)] = 1;
      }
      mg::DistributedKdSearch<pcl::PointXYZ> ds2 (comms[static_cast<std::size_t> (r)], mg::DevicePool::create ("cpu"));
      ds2.setInputCloud (cloud);
      try { // a query index outside its cloud on one rank
        ds2.nearestKSearch (*cloud, pcl::Indices{r == 1 ? 999999 : 0}, 4, gi, gd);
      } catch (const mg::InvalidArgument&) {
        threw[2 + static_cast<std::size_t> (r)] = 1;
      }
      mg::DistributedNormalEstimation<pcl::PointXYZ, pcl::Normal> ne (comms[static_cast<std::size_t> (r)], mg::DevicePool::create ("cpu"));
      pcl::PointCloud<pcl::Normal> normals;
      try { // no input on one rank
        if (r == 0) ne.setInputCloud (cloud);
        ne.compute (normals);
      } catch (const mg::InvalidArgument&) {
        threw[4 + static_cast<std::size_t> (r)] = 1;
      }
      ne.setInputCloud (cloud);
      try { // a radius alone (k 0) on one rank
        ne.setKSearch (r == 1 ? 0 : 8);
        ne.setRadiusSearch (0.5);
        ne.compute (normals);
      } catch (const mg::InvalidArgument&) {
        threw[6 + static_cast<std::size_t> (r)] = 1;
      }
      ne.setKSearch (8);
      ne.compute (normals); // and then a good call works on both
      if (normals.size () == cloud->size ()) threw[8 + static_cast<std::size_t> (r)] = 1;
    });
  for (auto& t : threads) t.join ();
  EXPECT_EQ (threw, std::vector<int> (10, 1));
}

INSTANTIATE_TEST_SUITE_P (Backends, DistributedSearch, testing::ValuesIn (backendSpecs ()), specName);
