// The MPI communicator across processes (run under mpiexec by the ctest tests test_mpi_np1..4, label mpi):
// comm_cases.h's cases, which test_runtime runs on threads, and the same cases split into rounds of a few
// bytes. mpi_main.h runs them on every rank.
#include <gtest/gtest.h>

#include <algorithm>
#include <cstdio>

#include "comm_cases.h"
#include "mpi_main.h"
#include "pcl_multigpu/runtime/comm_mpi.h"

using namespace pcl::multigpu;


TEST (MpiCommunicator, RankAndSize)
{
  int rank = -1, size = 0;
  MPI_Comm_rank (MPI_COMM_WORLD, &rank);
  MPI_Comm_size (MPI_COMM_WORLD, &size);
  const Communicator::Ptr c = mpiCommunicator ();
  EXPECT_EQ (c->rank (), rank);
  EXPECT_EQ (c->size (), size);
  // Its own communicator: a message of the caller's on MPI_COMM_WORLD never meets its collectives.
  int result = MPI_UNEQUAL;
  MPI_Comm_compare (MPI_COMM_WORLD, static_cast<MpiCommunicator&> (*c).comm (), &result);
  EXPECT_EQ (result, MPI_CONGRUENT);
}

TEST (MpiCommunicator, Allreduce) { comm_cases::allreduce (*mpiCommunicator ()); }

TEST (MpiCommunicator, Allgather) { comm_cases::allgather (*mpiCommunicator ()); }

TEST (MpiCommunicator, AlltoallvEmptyUnevenLarge) { comm_cases::alltoallv (*mpiCommunicator ()); }

TEST (MpiCommunicator, AlltoallvMisuseThrowsOnEveryRank) { comm_cases::alltoallvMisuse (*mpiCommunicator ()); }

TEST (MpiCommunicator, ExclusiveScanAndAnyRank) { comm_cases::scanAndAny (*mpiCommunicator ()); }

TEST (MpiCommunicator, GhostExchange) { comm_cases::ghostExchange (*mpiCommunicator ()); }

TEST (MpiCommunicator, SplitIntoRounds)
{
  // The rounds that keep MPI's int counts and displacements under INT_MAX, exercised on small messages:
  // every case again at a few bytes a round (7: down to one byte a pair and round on 4 ranks), then at a
  // round that fits some messages and not others.
  for (std::size_t bytes : {std::size_t (7), std::size_t (64), std::size_t (1) << 20}) {
    MpiCommunicator c;
    c.setMaxBytesPerRound (bytes);
    EXPECT_EQ (c.getMaxBytesPerRound (), bytes);
    if (bytes < 100) {
      // The large messages would take hundreds of thousands of rounds: the uneven ones and the reductions.
      comm_cases::scanAndAny (c);
      std::vector<std::vector<char>> send (static_cast<std::size_t> (c.size ())), recv;
      for (int to = 0; to < c.size (); ++to) {
        send[to].resize (comm_cases::messageBytes (comm_cases::Sizes::Uneven, c.rank (), to, c.size ()) + 3 * to);
        for (std::size_t i = 0; i < send[to].size (); ++i) send[to][i] = comm_cases::byteOf (c.rank (), to, i);
      }
      c.alltoallv (send, recv);
      std::size_t wrong = 0;
      for (int from = 0; from < c.size () && recv.size () == send.size (); ++from) {
        const std::size_t n = comm_cases::messageBytes (comm_cases::Sizes::Uneven, from, c.rank (), c.size ()) +
                              3 * c.rank ();
        wrong += recv[from].size () != n;
        for (std::size_t i = 0; i < std::min (n, recv[from].size ()); ++i)
          wrong += recv[from][i] != comm_cases::byteOf (from, c.rank (), i);
      }
      EXPECT_EQ (recv.size (), send.size ());
      EXPECT_EQ (wrong, 0u) << bytes << " bytes a round, rank " << c.rank ();
      std::vector<std::uint64_t> v (100, std::uint64_t (c.rank ()) + 1);
      c.allreduceSum (v.data (), v.size ());
      EXPECT_EQ (v[99], std::uint64_t (c.size ()) * (c.size () + 1) / 2);
      std::vector<char> mine (29, static_cast<char> (c.rank ())), all (29 * c.size ());
      c.allgather (mine.data (), mine.size (), all.data ());
      for (int r = 0; r < c.size (); ++r) EXPECT_EQ (all[29 * r + 28], static_cast<char> (r));
    } else {
      comm_cases::everything (c);
    }
  }
}

TEST (MpiCommunicator, RanksThatSetDifferentRoundsAgree)
{
  MpiCommunicator c;
  c.setMaxBytesPerRound (1000 + 10 * c.rank ()); // collective: the smallest is used
  EXPECT_EQ (c.getMaxBytesPerRound (), 1000u);
  c.setMaxBytesPerRound (0);
  EXPECT_EQ (c.getMaxBytesPerRound (), 1u);
}

TEST (MpiCommunicator, MpiSessionInsideASessionOwnsNothing)
{
  MpiSession inner; // MPI is already initialised by main's session
  EXPECT_FALSE (inner.owns ());
  EXPECT_GE (inner.provided (), MPI_THREAD_FUNNELED);
}

int
main (int argc, char** argv)
{
  return pcl_multigpu_test::runMpiTests (argc, argv, "test_mpi");
}
