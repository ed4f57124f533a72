#include "pcl_multigpu/runtime/comm_mpi.h"

#include <algorithm>
#include <climits>
#include <cstring>
#include <limits>
#include <string>

#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/host_memory.h"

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

  // Point to point, straight from the caller's vectors into the received ones: no staging buffer (on a
  // VM whose page faults cost ~10 us, two fresh staging copies of a 200 MB exchange took 1.5 s where MPI
  // moved it in 0.17 s). Pieces of at most max_bytes_ (MPI's counts are int), one tag: MPI keeps the order
  // of the messages between two ranks, so the pieces arrive in order.
  constexpr int kTag = 29;
  const std::size_t me = static_cast<std::size_t> (rank_);
  // Into recv's own vectors when it is not send: a repeated exchange writes pages it already has (a fresh
  // page costs more than its copy).
  std::vector<std::vector<char>> out;
  if (&recv != &send) out.swap (recv);
  out.resize (R);
  for (std::size_t s = 0; s < R; ++s) {
    out[s].clear ();
    detail::growForWrite (out[s], recv_bytes[s]);
  }
  std::vector<MPI_Request> requests;
  for (std::size_t s = 0; s < R; ++s) {
    if (s == me) continue;
    for (std::uint64_t at = 0; at < recv_bytes[s]; at += max_bytes_) {
      requests.emplace_back ();
      PCL_MULTIGPU_MPI_CHECK (MPI_Irecv (out[s].data () + at, static_cast<int> (std::min<std::uint64_t> (max_bytes_, recv_bytes[s] - at)), MPI_BYTE,
                                         static_cast<int> (s), kTag, comm_, &requests.back ()));
    }
  }
  for (std::size_t r = 0; r < R; ++r) {
    if (r == me) continue;
    for (std::uint64_t at = 0; at < send_bytes[r]; at += max_bytes_) {
      requests.emplace_back ();
      PCL_MULTIGPU_MPI_CHECK (MPI_Isend (send[r].data () + at, static_cast<int> (std::min<std::uint64_t> (max_bytes_, send_bytes[r] - at)),
                                         MPI_BYTE, static_cast<int> (r), kTag, comm_, &requests.back ()));
    }
  }
  if (recv_bytes[me]) std::memcpy (out[me].data (), send[me].data (), recv_bytes[me]);
  PCL_MULTIGPU_MPI_CHECK (MPI_Waitall (static_cast<int> (requests.size ()), requests.data (), MPI_STATUSES_IGNORE));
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
