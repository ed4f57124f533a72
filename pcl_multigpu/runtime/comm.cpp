#include "pcl_multigpu/runtime/comm.h"

#include <algorithm>
#include <condition_variable>
#include <cstring>
#include <mutex>
#include <string>

#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace {

/** One rank alone: every collective is the identity (a copy where input and output differ). */
class SelfCommunicator : public Communicator
{
public:
  int rank () const override { return 0; }
  int size () const override { return 1; }
  void allreduceSum (std::uint64_t*, std::size_t) override {}
  void allreduceMin (double*, std::size_t) override {}
  void allreduceMax (double*, std::size_t) override {}
  void
  allgather (const void* mine, std::size_t bytes, void* all) override
  {
    if (bytes && mine != all) std::memmove (all, mine, bytes);
  }
  void
  alltoallv (const std::vector<std::vector<char>>& send, std::vector<std::vector<char>>& recv) override
  {
    if (send.size () != 1)
      throw InvalidArgument ("pcl_multigpu: alltoallv: send has " + std::to_string (send.size ()) +
                             " messages for 1 rank");
    std::vector<char> mine = send[0]; // send and recv may be the same vector
    recv.resize (1);
    recv[0] = std::move (mine);
  }
  void barrier () override {}
};

/** What one rank brings to a collective, seen by the others until the closing barrier. */
struct Contribution
{
  int op = 0;
  std::size_t n = 0; ///< elements or bytes, the same on every rank
  const void* in = nullptr;
  bool busy = false; ///< this rank is inside a collective (a second thread of one rank is misuse)
};

/** The state that the R ranks of one thread group share. Each collective is two generation-counted
 *  barriers: after the first every contribution is posted and each rank computes its own result from
 *  them (in rank order, so that every rank gets the same bits); after the second no rank reads another's
 *  input any more, so the ranks may write their outputs (which may alias their inputs) and return. */
class ThreadGroup
{
public:
  explicit ThreadGroup (int ranks) : slots_ (static_cast<std::size_t> (ranks)) {}

  int size () const { return static_cast<int> (slots_.size ()); }

  /** Post this rank's contribution, wait for all; `compute(slots)` runs when the contributions agree on
   *  op and n; then wait again. Throws InvalidArgument on every rank when they do not agree. */
  template <typename Compute>
  void
  collective (int rank, int op, std::size_t n, const void* in, const char* name, Compute compute)
  {
    std::unique_lock<std::mutex> lock (mutex_);
    Contribution& mine = slots_[static_cast<std::size_t> (rank)];
    if (mine.busy)
      throw InvalidArgument (std::string ("pcl_multigpu: ") + name + ": rank " + std::to_string (rank) +
                             " entered a collective from two threads at once");
    mine.busy = true;
    mine.op = op;
    mine.n = n;
    mine.in = in;
    arrive (lock);
    bool agree = op != 0; // op 0: this rank's call was malformed
    for (const Contribution& c : slots_) agree = agree && c.op == op && c.n == n;
    if (agree) {
      lock.unlock (); // the contributions are read-only until the second barrier
      try {
        compute (slots_);
      } catch (...) {
        lock.lock ();
        mine.busy = false;
        arrive (lock);
        throw;
      }
      lock.lock ();
    }
    mine.busy = false;
    arrive (lock);
    if (!agree)
      throw InvalidArgument (std::string ("pcl_multigpu: ") + name +
                             ": the ranks' calls do not match (different collectives, different sizes, or "
                             "an alltoallv whose send.size() is not size())");
  }

private:
  void
  arrive (std::unique_lock<std::mutex>& lock)
  {
    const std::uint64_t generation = generation_;
    if (++arrived_ == size ()) {
      arrived_ = 0;
      ++generation_;
      wake_.notify_all ();
    } else {
      wake_.wait (lock, [&] { return generation_ != generation; });
    }
  }

  std::mutex mutex_;
  std::condition_variable wake_;
  std::uint64_t generation_ = 0;
  int arrived_ = 0;
  std::vector<Contribution> slots_;
};

enum Op { kSum = 1, kMin, kMax, kGather, kAlltoallv, kBarrier };

/** Rank r of a ThreadGroup. */
class ThreadCommunicator : public Communicator
{
public:
  ThreadCommunicator (std::shared_ptr<ThreadGroup> group, int rank) : group_ (std::move (group)), rank_ (rank) {}

  int rank () const override { return rank_; }
  int size () const override { return group_->size (); }

  void
  allreduceSum (std::uint64_t* data, std::size_t n) override
  {
    reduce (data, n, kSum, "allreduceSum", [] (std::uint64_t a, std::uint64_t b) { return a + b; });
  }
  void
  allreduceMin (double* data, std::size_t n) override
  {
    reduce (data, n, kMin, "allreduceMin", [] (double a, double b) { return b < a ? b : a; });
  }
  void
  allreduceMax (double* data, std::size_t n) override
  {
    reduce (data, n, kMax, "allreduceMax", [] (double a, double b) { return b > a ? b : a; });
  }

  void
  allgather (const void* mine, std::size_t bytes, void* all) override
  {
    std::vector<char> out (bytes * slots ());
    group_->collective (rank_, kGather, bytes, mine, "allgather", [&] (const std::vector<Contribution>& c) {
      for (std::size_t r = 0; r < c.size (); ++r)
        if (bytes) std::memcpy (out.data () + r * bytes, c[r].in, bytes);
    });
    if (!out.empty ()) std::memcpy (all, out.data (), out.size ());
  }

  void
  alltoallv (const std::vector<std::vector<char>>& send, std::vector<std::vector<char>>& recv) override
  {
    // A wrong send.size() still joins the collective (as op 0, which no rank agrees with), so that every
    // rank throws instead of the others waiting for this one.
    const bool ok = send.size () == slots ();
    std::vector<std::vector<char>> out; // recv's vectors reused when it is not send (their pages kept)
    if (&recv != &send) out.swap (recv);
    out.resize (slots ());
    group_->collective (rank_, ok ? kAlltoallv : 0, 0, &send, "alltoallv", [&] (const std::vector<Contribution>& c) {
      for (std::size_t s = 0; s < c.size (); ++s)
        out[s] = (*static_cast<const std::vector<std::vector<char>>*> (c[s].in))[static_cast<std::size_t> (rank_)];
    });
    recv = std::move (out);
  }

  void
  barrier () override
  {
    group_->collective (rank_, kBarrier, 0, nullptr, "barrier", [] (const std::vector<Contribution>&) {});
  }

private:
  std::size_t slots () const { return static_cast<std::size_t> (group_->size ()); }

  /** Element-wise reduction in rank order 0, 1, ..., R-1, so that every rank gets the same bits. */
  template <typename T, typename Combine>
  void
  reduce (T* data, std::size_t n, int op, const char* name, Combine combine)
  {
    std::vector<T> out (n);
    group_->collective (rank_, op, n, data, name, [&] (const std::vector<Contribution>& c) {
      for (std::size_t r = 0; r < c.size (); ++r) {
        const T* in = static_cast<const T*> (c[r].in);
        for (std::size_t i = 0; i < n; ++i) out[i] = r == 0 ? in[i] : combine (out[i], in[i]);
      }
    });
    std::copy (out.begin (), out.end (), data);
  }

  std::shared_ptr<ThreadGroup> group_;
  int rank_;
};

} // namespace

Communicator::Ptr
selfCommunicator ()
{
  return std::make_shared<SelfCommunicator> ();
}

std::vector<Communicator::Ptr>
threadCommunicators (int ranks)
{
  if (ranks < 1)
    throw InvalidArgument ("pcl_multigpu: threadCommunicators: " + std::to_string (ranks) +
                           " ranks (at least 1)");
  auto group = std::make_shared<ThreadGroup> (ranks);
  std::vector<Communicator::Ptr> comms;
  for (int r = 0; r < ranks; ++r) comms.push_back (std::make_shared<ThreadCommunicator> (group, r));
  return comms;
}

} // namespace multigpu
} // namespace pcl
