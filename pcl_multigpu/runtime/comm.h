/** \file comm.h
 *  \brief Communicator: the few collectives that a partitioned index needs between the processes (or the
 *  in-process ranks) that share one job.
 *
 *  One interface, three implementations:
 *  - selfCommunicator(): one rank, every collective a copy (a partitioned index inside one process: out of
 *    core on one device, or over the devices of one pool);
 *  - threadCommunicators(R): R ranks inside one process, one thread each (the tests run the multi-rank
 *    code paths with it where there is no mpirun);
 *  - mpiCommunicator(MPI_Comm) (comm_mpi.h, when built with PCL_MULTIGPU_WITH_MPI): one rank per process,
 *    the collectives MPI's, staged through host memory.
 *
 *  Every call is collective: all ranks of the communicator make it, in the same order, with the same n.
 *  Results are the same on every rank and do not depend on timing (reductions of integers, minima and
 *  maxima only: no floating-point sum whose order could change). A rank that throws between collectives
 *  leaves the others waiting: code that can fail on one rank only (bad input) agrees first with
 *  anyRank(), so that every rank throws. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <vector>

namespace pcl {
namespace multigpu {

/** \brief The collectives of a group of ranks. */
class Communicator
{
public:
  using Ptr = std::shared_ptr<Communicator>;
  virtual ~Communicator () = default;

  /** \brief This rank, in [0, size()). */
  virtual int rank () const = 0;
  /** \brief Ranks in the group. */
  virtual int size () const = 0;

  /** \brief Element-wise sum over the ranks of data[0, n), in place on every rank. */
  virtual void allreduceSum (std::uint64_t* data, std::size_t n) = 0;
  /** \brief Element-wise minimum over the ranks, in place on every rank. */
  virtual void allreduceMin (double* data, std::size_t n) = 0;
  /** \brief Element-wise maximum over the ranks, in place on every rank. */
  virtual void allreduceMax (double* data, std::size_t n) = 0;
  /** \brief Gather `bytes` bytes from every rank: all gets size() * bytes, rank r's at r * bytes. */
  virtual void allgather (const void* mine, std::size_t bytes, void* all) = 0;
  /** \brief Personalised all-to-all: send[r] goes to rank r (send.size() == size()); recv[s] is what rank s
   *  sent to this rank. Any sizes (64-bit; MPI's int counts are split into rounds underneath). */
  virtual void alltoallv (const std::vector<std::vector<char>>& send, std::vector<std::vector<char>>& recv) = 0;
  /** \brief Wait for every rank. */
  virtual void barrier () = 0;

  /** \brief True on every rank when `mine` is true on any rank (one collective). */
  bool
  anyRank (bool mine)
  {
    std::uint64_t v = mine ? 1 : 0;
    allreduceSum (&v, 1);
    return v != 0;
  }
  /** \brief Exclusive prefix sum of one value over the ranks (rank 0 gets 0), and the total. */
  std::uint64_t
  exclusiveScan (std::uint64_t mine, std::uint64_t* total = nullptr)
  {
    std::vector<std::uint64_t> all (static_cast<std::size_t> (size ()));
    allgather (&mine, sizeof mine, all.data ());
    std::uint64_t before = 0, sum = 0;
    for (int r = 0; r < size (); ++r) {
      if (r == rank ()) before = sum;
      sum += all[static_cast<std::size_t> (r)];
    }
    if (total) *total = sum;
    return before;
  }
};

/** \brief The communicator of one rank (this process alone). */
Communicator::Ptr selfCommunicator ();

/** \brief R communicators of one group inside this process, for R threads (rank r uses element r). Each
 *  collective blocks until the R threads have all made it. For tests, and for running the multi-rank
 *  code paths without MPI. */
std::vector<Communicator::Ptr> threadCommunicators (int ranks);

} // namespace multigpu
} // namespace pcl
