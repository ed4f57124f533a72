// DistributedKdSearch on MPI ranks (ctest test_mpi_search_np1..4, label mpi): each rank's rows equal
// MultiGpuKdSearch's on the whole cloud, resident and streamed (distributed_search_cases.h); the normals
// and their orientation over partitions equal one process's (distributed_normals_cases.h); the partitioned
// ICP gives one rank's pose bits (distributed_icp_cases.h); the smoothing over ranks equals one
// TaubinSmoother's (distributed_smoothing_cases.h). Each rank
// uses the default pool (PCL_MULTIGPU_DEVICES, else its GPUs, else the CPU).
#include <gtest/gtest.h>

#include "distributed_icp_cases.h"
#include "distributed_normals_cases.h"
#include "distributed_search_cases.h"
#include "distributed_smoothing_cases.h"
#include "mpi_main.h"

using namespace pcl_multigpu_test;
namespace mg = pcl::multigpu;

TEST (MpiDistributedSearch, EachRankGetsTheWholeCloudsRowsOfItsShare)
{
  const mg::Communicator::Ptr comm = mg::mpiCommunicator ();
  for (const bool streamed : {false, true}) {
    mg::PartitionOptions o;
    if (streamed) o.device_memory = 12000 * 64 / 4;
    EXPECT_EQ (distributedSearchMismatch (comm, nullptr, o), "") << "rank " << comm->rank () << " of " << comm->size ()
                                                                 << (streamed ? ", streamed" : "");
  }
}

TEST (MpiDistributedSearch, NormalsAndOrientationEqualOneProcesssOverTheWholeCloud)
{
  const mg::Communicator::Ptr comm = mg::mpiCommunicator ();
  for (const bool streamed : {false, true}) {
    mg::PartitionOptions o;
    if (streamed) o.device_memory = 6000 * 64 / 4;
    EXPECT_EQ (distributedNormalsMismatch (comm, nullptr, o), "") << "rank " << comm->rank () << " of " << comm->size ()
                                                                  << (streamed ? ", streamed" : "");
  }
}

TEST (MpiDistributedSearch, IcpStepsEqualOneRanksBitForBitAndIcpEnginesPairs)
{
  const mg::Communicator::Ptr comm = mg::mpiCommunicator ();
  EXPECT_EQ (distributedIcpMismatch (comm, nullptr, mg::PartitionOptions ()), "") << "rank " << comm->rank () << " of " << comm->size ();
}

TEST (MpiDistributedSearch, SmoothingEqualsOneProcesssOverTheWholeCloud)
{
  const mg::Communicator::Ptr comm = mg::mpiCommunicator ();
  EXPECT_EQ (distributedSmoothingMismatch (comm, nullptr, mg::PartitionOptions ()), "") << "rank " << comm->rank () << " of " << comm->size ();
}

int
main (int argc, char** argv)
{
  return runMpiTests (argc, argv, "test_mpi_search");
}
