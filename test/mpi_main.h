// The main of the MPI gtest programs (test_mpi, test_mpi_knn; run under mpiexec by the ctest tests
// <name>_np1..4, label mpi): every rank runs every test; rank 0 prints gtest's progress, the other ranks
// only their failed assertions, with their rank; the exit code is non-zero on every rank when a test
// failed on any.
#pragma once

#include <gtest/gtest.h>
#include <mpi.h>

#include <cstdio>

#include "pcl_multigpu/runtime/comm_mpi.h"

namespace pcl_multigpu_test {

/** A rank other than 0 prints its failed assertions, with its rank, and nothing else. */
class FailurePrinter : public testing::EmptyTestEventListener
{
public:
  explicit FailurePrinter (int rank) : rank_ (rank) {}
  void
  OnTestPartResult (const testing::TestPartResult& result) override
  {
    if (!result.failed ()) return;
    std::fprintf (stderr, "[rank %d] %s:%d: failure\n%s\n", rank_, result.file_name () ? result.file_name () : "?",
                  result.line_number (), result.summary ());
  }

private:
  int rank_;
};

/** \brief Run the program's tests on every rank; the failure flag combined over the ranks. */
inline int
runMpiTests (int argc, char** argv, const char* program)
{
  pcl::multigpu::MpiSession session (&argc, &argv);
  testing::InitGoogleTest (&argc, argv);
  int rank = 0;
  MPI_Comm_rank (MPI_COMM_WORLD, &rank);
  if (rank != 0) {
    testing::TestEventListeners& listeners = testing::UnitTest::GetInstance ()->listeners ();
    delete listeners.Release (listeners.default_result_printer ());
    listeners.Append (new FailurePrinter (rank));
  }
  int failed = RUN_ALL_TESTS () != 0 ? 1 : 0;
  MPI_Allreduce (MPI_IN_PLACE, &failed, 1, MPI_INT, MPI_MAX, MPI_COMM_WORLD);
  if (rank == 0 && failed) std::fprintf (stderr, "%s: a test failed on at least one rank\n", program);
  return failed;
}

} // namespace pcl_multigpu_test
