#include "pcl_multigpu/runtime/comm_mpi.h"

#include <algorithm>
#include <climits>
#include <cstring>
#include <limits>
#include <string>

#include "pcl_multigpu/runtime/error.h"

#define PCL_MULTIGPU_MPI_CHECK(call) ::pcl::multigpu::checkMpi ((call), #call, __FILE__, __LINE__)

namespace pcl {
namespace multigpu {
namespace {

void
checkMpi (int code, const char* call, const char* file, int line)
{
  if (code == MPI_SUCCESS) return;
  char text[MPI_MAX_ERROR_STRING];
  int length = 0;
  std::string message = "MPI error " + std::to_string (code);
  if (MPI_Error_string (code, text, &length) == MPI_SUCCESS) message += ": " + std::string (text, length);
  throw DeviceError (call, file, line, message);
}

constexpr std::size_t kIntMax = static_cast<std::size_t> (INT_MAX);
/** What a rank whose send.size() is not size() sends as its sizes: every rank receives it and throws. */
constexpr std::uint64_t kMalformed = std::numeric_limits<std::uint64_t>::max ();

bool
overlaps (const void* a, std::size_t a_bytes, const void* b, std::size_t b_bytes)
{
  const char *pa = static_cast<const char*> (a), *pb = static_cast<const char*> (b);
  return a_bytes && b_bytes && pa < pb + b_bytes && pb < pa + a_bytes;
}

} // namespace

MpiCommunicator::MpiCommunicator (MPI_Comm comm) : max_bytes_ (kIntMax)
{
  int initialised = 0, finalised = 0;
  PCL_MULTIGPU_MPI_CHECK (MPI_Initialized (&initialised));
  PCL_MULTIGPU_MPI_CHECK (MPI_Finalized (&finalised));
  if (!initialised || finalised)
    throw InvalidArgument ("pcl_multigpu: mpiCommunicator: MPI is not initialised (see MpiSession) or already "
                           "finalised");
  PCL_MULTIGPU_MPI_CHECK (MPI_Comm_dup (comm, &comm_));
  // Failures come back as return codes (thrown as DeviceError) instead of aborting the job.
  PCL_MULTIGPU_MPI_CHECK (MPI_Comm_set_errhandler (comm_, MPI_ERRORS_RETURN));
  PCL_MULTIGPU_MPI_CHECK (MPI_Comm_rank (comm_, &rank_));
  PCL_MULTIGPU_MPI_CHECK (MPI_Comm_size (comm_, &size_));
}

MpiCommunicator::~MpiCommunicator ()
{
  int finalised = 1;
  MPI_Finalized (&finalised);
  if (!finalised && comm_ != MPI_COMM_NULL) MPI_Comm_free (&comm_);
}

void
MpiCommunicator::setMaxBytesPerRound (std::size_t bytes)
{
  // Collective, so that the ranks cut their rounds alike.
  std::uint64_t v = std::min<std::uint64_t> (std::max<std::size_t> (bytes, 1), kIntMax);
  PCL_MULTIGPU_MPI_CHECK (MPI_Allreduce (MPI_IN_PLACE, &v, 1, MPI_UINT64_T, MPI_MIN, comm_));
  max_bytes_ = static_cast<std::size_t> (v);
}

void
MpiCommunicator::reduce (void* data, std::size_t n, std::size_t element, MPI_Datatype type, MPI_Op op,
                         const char* call)
{
  const std::size_t round = std::max<std::size_t> (1, max_bytes_ / element);
  char* p = static_cast<char*> (data);
  for (std::size_t done = 0; done < n; done += round) {
    const int count = static_cast<int> (std::min (round, n - done));
    const int code = MPI_Allreduce (MPI_IN_PLACE, p + done * element, count, type, op, comm_);
    checkMpi (code, call, __FILE__, __LINE__);
  }
}

void
MpiCommunicator::allreduceSum (std::uint64_t* data, std::size_t n)
{
  reduce (data, n, sizeof *data, MPI_UINT64_T, MPI_SUM, "MPI_Allreduce (MPI_UINT64_T, MPI_SUM)");
}

void
MpiCommunicator::allreduceMin (double* data, std::size_t n)
{
  reduce (data, n, sizeof *data, MPI_DOUBLE, MPI_MIN, "MPI_Allreduce (MPI_DOUBLE, MPI_MIN)");
}

void
MpiCommunicator::allreduceMax (double* data, std::size_t n)
{
  reduce (data, n, sizeof *data, MPI_DOUBLE, MPI_MAX, "MPI_Allreduce (MPI_DOUBLE, MPI_MAX)");
}

void
MpiCommunicator::allgather (const void* mine, std::size_t bytes, void* all)
{
  const std::size_t R = static_cast<std::size_t> (size_);
  std::vector<char> copy;
  if (overlaps (mine, bytes, all, bytes * R)) { // MPI forbids aliased buffers
    copy.assign (static_cast<const char*> (mine), static_cast<const char*> (mine) + bytes);
    mine = copy.data ();
  }
  const char* in = static_cast<const char*> (mine);
  char* out = static_cast<char*> (all);
  if (bytes * R <= max_bytes_) { // one call, straight into `all`
    if (bytes)
      PCL_MULTIGPU_MPI_CHECK (MPI_Allgather (in, static_cast<int> (bytes), MPI_BYTE, out,
                                             static_cast<int> (bytes), MPI_BYTE, comm_));
    return;
  }
  // Rounds of `piece` bytes a rank, gathered into `staged` and put in place.
  const std::size_t piece = std::max<std::size_t> (1, max_bytes_ / R);
  std::vector<char> staged (piece * R);
  for (std::size_t at = 0; at < bytes; at += piece) {
    const std::size_t len = std::min (piece, bytes - at);
    PCL_MULTIGPU_MPI_CHECK (MPI_Allgather (in + at, static_cast<int> (len), MPI_BYTE, staged.data (),
                                           static_cast<int> (len), MPI_BYTE, comm_));
    for (std::size_t r = 0; r < R; ++r) std::memcpy (out + r * bytes + at, staged.data () + r * len, len);
  }
}

void
MpiCommunicator::alltoallv (const std::vector<std::vector<char>>& send, std::vector<std::vector<char>>& recv)
{
  const std::size_t R = static_cast<std::size_t> (size_);
  const bool ok = send.size () == R;
  std::vector<std::uint64_t> send_bytes (R, kMalformed), recv_bytes (R);
  if (ok)
    for (std::size_t r = 0; r < R; ++r) send_bytes[r] = send[r].size ();
  PCL_MULTIGPU_MPI_CHECK (
      MPI_Alltoall (send_bytes.data (), 1, MPI_UINT64_T, recv_bytes.data (), 1, MPI_UINT64_T, comm_));
  for (std::size_t s = 0; s < R; ++s)
    if (recv_bytes[s] == kMalformed)
      throw InvalidArgument ("pcl_multigpu: alltoallv: rank " + std::to_string (s) + " passed " +
                             (s == static_cast<std::size_t> (rank_) ? std::to_string (send.size ()) : "not") +
                             " messages for " + std::to_string (R) + " ranks");

  // Plan, alike on every rank: one round when every rank's sends and receives fit max_bytes_ in all;
  // otherwise rounds of at most max_bytes_ / R bytes a pair, as many as the largest message needs.
  std::uint64_t sent = 0, received = 0, largest = 0;
  for (std::size_t r = 0; r < R; ++r) {
    sent += send_bytes[r];
    received += recv_bytes[r];
    largest = std::max ({largest, send_bytes[r], recv_bytes[r]});
  }
  std::uint64_t plan[2] = {largest, sent > max_bytes_ || received > max_bytes_ ? 1u : 0u};
  PCL_MULTIGPU_MPI_CHECK (MPI_Allreduce (MPI_IN_PLACE, plan, 2, MPI_UINT64_T, MPI_MAX, comm_));
  const std::uint64_t piece = plan[1] ? std::max<std::uint64_t> (1, max_bytes_ / R) : max_bytes_;

  std::vector<std::vector<char>> out (R);
  for (std::size_t s = 0; s < R; ++s) out[s].resize (recv_bytes[s]);
  std::vector<int> send_counts (R), send_displs (R), recv_counts (R), recv_displs (R);
  std::vector<char> send_buf, recv_buf;
  for (std::uint64_t at = 0; at < plan[0]; at += piece) {
    std::size_t send_total = 0, recv_total = 0;
    for (std::size_t r = 0; r < R; ++r) {
      send_displs[r] = static_cast<int> (send_total);
      send_counts[r] = static_cast<int> (std::min (piece, send_bytes[r] - std::min (at, send_bytes[r])));
      send_total += send_counts[r];
      recv_displs[r] = static_cast<int> (recv_total);
      recv_counts[r] = static_cast<int> (std::min (piece, recv_bytes[r] - std::min (at, recv_bytes[r])));
      recv_total += recv_counts[r];
    }
    send_buf.resize (std::max<std::size_t> (send_total, 1));
    recv_buf.resize (std::max<std::size_t> (recv_total, 1));
    for (std::size_t r = 0; r < R; ++r)
      if (send_counts[r]) std::memcpy (send_buf.data () + send_displs[r], send[r].data () + at, send_counts[r]);
    PCL_MULTIGPU_MPI_CHECK (MPI_Alltoallv (send_buf.data (), send_counts.data (), send_displs.data (), MPI_BYTE,
                                           recv_buf.data (), recv_counts.data (), recv_displs.data (), MPI_BYTE,
                                           comm_));
    for (std::size_t s = 0; s < R; ++s)
      if (recv_counts[s]) std::memcpy (out[s].data () + at, recv_buf.data () + recv_displs[s], recv_counts[s]);
  }
  recv = std::move (out); // only now: recv may be send
}

void
MpiCommunicator::barrier ()
{
  PCL_MULTIGPU_MPI_CHECK (MPI_Barrier (comm_));
}

Communicator::Ptr
mpiCommunicator (MPI_Comm comm)
{
  return std::make_shared<MpiCommunicator> (comm);
}

MpiSession::MpiSession (int* argc, char*** argv, int required)
{
  int initialised = 0;
  PCL_MULTIGPU_MPI_CHECK (MPI_Initialized (&initialised));
  if (initialised) {
    PCL_MULTIGPU_MPI_CHECK (MPI_Query_thread (&provided_));
  } else {
    PCL_MULTIGPU_MPI_CHECK (MPI_Init_thread (argc, argv, required, &provided_));
    owns_ = true;
  }
  if (provided_ < required) {
    if (owns_) MPI_Finalize ();
    throw DeviceError ("MPI_Init_thread", __FILE__, __LINE__,
                       "MPI provides thread level " + std::to_string (provided_) + ", below the " +
                           std::to_string (required) + " required");
  }
}

MpiSession::~MpiSession ()
{
  int finalised = 1;
  MPI_Finalized (&finalised);
  if (owns_ && !finalised) MPI_Finalize ();
}

} // namespace multigpu
} // namespace pcl
