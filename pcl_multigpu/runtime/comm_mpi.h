/** \file comm_mpi.h
 *  \brief The Communicator of an MPI communicator (one rank per process), and MpiSession for programs.
 *
 *  Built only with PCL_MULTIGPU_WITH_MPI (config.h), and the one header of the engine that includes
 *  <mpi.h>: the rest of the engine, comm.h included, stays MPI-free. The collectives go through host
 *  memory (MPI_Allreduce, MPI_Allgather; alltoallv: MPI_Alltoall of the 64-bit sizes, then the bytes
 *  point to point, MPI_Isend / MPI_Irecv straight between the caller's vectors, as the pairwise exchange
 *  inside a large MPI_Alltoallv, without its staging copies), split into pieces so that no count passes
 *  MPI's int. MPI calls are made from
 *  the calling thread: with MPI_THREAD_FUNNELED that is the thread that initialised MPI. A failing MPI call
 *  throws DeviceError (the call and MPI's message); the calls of every rank that do not match (an alltoallv
 *  whose send.size() is not size() on some rank) throw InvalidArgument on every rank. */
#pragma once

#include <mpi.h>

#include <cstddef>
#include <cstdint>
#include <vector>

#include "pcl_multigpu/config.h"
#include "pcl_multigpu/runtime/comm.h"

#if !PCL_MULTIGPU_WITH_MPI
#error "pcl_multigpu was built without MPI (PCL_MULTIGPU_WITH_MPI is 0): comm_mpi.h is not available"
#endif

namespace pcl {
namespace multigpu {

/** \brief The collectives of an MPI communicator. Works on its own duplicate of the communicator (so that
 *  its messages never meet the caller's), which it frees at its end unless MPI is finalised by then. */
class MpiCommunicator : public Communicator
{
public:
  /** \brief Duplicate `comm` (collective over its ranks). MPI must be initialised. */
  explicit MpiCommunicator (MPI_Comm comm = MPI_COMM_WORLD);
  ~MpiCommunicator () override;
  MpiCommunicator (const MpiCommunicator&) = delete;
  MpiCommunicator& operator= (const MpiCommunicator&) = delete;

  int rank () const override { return rank_; }
  int size () const override { return size_; }
  void allreduceSum (std::uint64_t* data, std::size_t n) override;
  void allreduceMin (double* data, std::size_t n) override;
  void allreduceMax (double* data, std::size_t n) override;
  void allgather (const void* mine, std::size_t bytes, void* all) override;
  void alltoallv (const std::vector<std::vector<char>>& send, std::vector<std::vector<char>>& recv) override;
  void barrier () override;

  /** \brief The most bytes one MPI call or message moves from or to this rank (default and ceiling INT_MAX).
   *  For the tests, which set a few bytes so that small messages go in many pieces; the smallest value of the ranks
   *  is used, so ranks that set different values still agree. */
  void setMaxBytesPerRound (std::size_t bytes);
  /** \brief See setMaxBytesPerRound(). */
  std::size_t getMaxBytesPerRound () const { return max_bytes_; }

  /** \brief The duplicated communicator that the collectives use. */
  MPI_Comm comm () const { return comm_; }

private:
  void reduce (void* data, std::size_t n, std::size_t element, MPI_Datatype type, MPI_Op op, const char* call);

  MPI_Comm comm_ = MPI_COMM_NULL;
  int rank_ = 0;
  int size_ = 1;
  std::size_t max_bytes_;
};

/** \brief mpiCommunicator(comm): an MpiCommunicator of `comm` (collective over its ranks). */
Communicator::Ptr mpiCommunicator (MPI_Comm comm = MPI_COMM_WORLD);

/** \brief MPI for the life of a program's scope: MPI_Init_thread at its start unless MPI is already
 *  initialised, MPI_Finalize at its end if it did initialise. Throws DeviceError when MPI cannot give
 *  `required` (MPI_THREAD_FUNNELED by default: the engine's threads never call MPI themselves). */
class MpiSession
{
public:
  /** \brief Initialise with argc and argv (may be null) at the thread level `required` or better. */
  explicit MpiSession (int* argc = nullptr, char*** argv = nullptr, int required = MPI_THREAD_FUNNELED);
  ~MpiSession ();
  MpiSession (const MpiSession&) = delete;
  MpiSession& operator= (const MpiSession&) = delete;

  /** \brief The thread level that MPI provides. */
  int provided () const { return provided_; }
  /** \brief True when this session initialised MPI (and so finalises it). */
  bool owns () const { return owns_; }

private:
  int provided_ = MPI_THREAD_SINGLE;
  bool owns_ = false;
};

} // namespace multigpu
} // namespace pcl
