// Device specs, the pool's threads and ranges, buffers, errors, the self and thread communicators.
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <functional>
#include <cstring>
#include <random>
#include <set>
#include <thread>

#include "comm_cases.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/comm.h"
#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/exact_sum.h"
#include "pcl_multigpu/runtime/host_memory.h"
#include "pcl_multigpu/runtime/staging.h"
#include "test_common.h"

using namespace pcl::multigpu;

TEST (DeviceSpec, CpuGrammar)
{
  EXPECT_EQ (DevicePool::parse ("cpu").size (), 1u);
  EXPECT_EQ (DevicePool::parse ("cpu:3").size (), 3u);
  EXPECT_EQ (DevicePool::parse (" CPU:2 ").size (), 2u);
  for (const auto& d : DevicePool::parse ("cpu:4")) EXPECT_FALSE (d.isCuda ());
}

TEST (DeviceSpec, MalformedSpecsAreClearErrors)
{
  for (const char* bad : {"", "tpu", "cpu:", "cpu:0", "cpu:x", "cpu:-1", "cuda:", "cuda:a", "cuda:0x0"}) {
    try {
      DevicePool::parse (bad);
      ADD_FAILURE () << "accepted '" << bad << "'";
    } catch (const InvalidArgument& e) {
      EXPECT_NE (std::string (e.what ()).find ("pcl_multigpu"), std::string::npos);
    }
  }
}

TEST (DeviceSpec, CudaGrammarOrClearError)
{
  if (!builtWithCuda ()) {
    try {
      DevicePool::parse ("cuda:0");
      FAIL ();
    } catch (const InvalidArgument& e) {
      EXPECT_NE (std::string (e.what ()).find ("built without CUDA"), std::string::npos);
    }
    return;
  }
  const int n = cudaDeviceCount ();
  if (n == 0) {
    EXPECT_THROW (DevicePool::parse ("cuda"), InvalidArgument);
    EXPECT_THROW (DevicePool::parse ("cuda:0"), InvalidArgument);
    return;
  }
  EXPECT_EQ (DevicePool::parse ("cuda").size (), static_cast<std::size_t> (n));
  const auto x4 = DevicePool::parse ("cuda:0x4");
  ASSERT_EQ (x4.size (), 4u);
  for (const auto& d : x4) EXPECT_EQ (d.ordinal, 0);
  EXPECT_THROW (DevicePool::parse ("cuda:" + std::to_string (n)), InvalidArgument);
}

TEST (DevicePoolTest, SplitCoversTheRangeContiguously)
{
  DevicePool pool (DevicePool::parse ("cpu:3"));
  for (std::size_t n : {0u, 1u, 2u, 3u, 10u, 1000001u}) {
    const auto r = pool.split (n);
    ASSERT_EQ (r.size (), 3u);
    std::size_t at = 0, lo = n, hi = 0;
    for (const auto& x : r) {
      EXPECT_EQ (x.begin, at);
      at = x.end;
      lo = std::min (lo, x.size ());
      hi = std::max (hi, x.size ());
    }
    EXPECT_EQ (at, n);
    EXPECT_LE (hi - lo, 1u);
  }
}

TEST (DevicePoolTest, EachLogicalDeviceHasItsOwnThread)
{
  DevicePool pool (DevicePool::parse ("cpu:4"));
  std::mutex m;
  std::set<std::thread::id> ids;
  std::atomic<int> calls{0};
  pool.run ([&] (std::size_t) {
    std::lock_guard<std::mutex> lock (m);
    ids.insert (std::this_thread::get_id ());
    ++calls;
  });
  EXPECT_EQ (calls.load (), 4);
  EXPECT_EQ (ids.size (), 4u);
  EXPECT_EQ (ids.count (std::this_thread::get_id ()), 0u);
  // Re-entrant use from inside a task runs inline instead of deadlocking.
  std::atomic<int> inner{0};
  pool.run ([&] (std::size_t) { pool.run ([&] (std::size_t) { ++inner; }); });
  EXPECT_EQ (inner.load (), 16);
}

TEST (DevicePoolTest, TaskExceptionsReachTheCaller)
{
  DevicePool pool (DevicePool::parse ("cpu:3"));
  std::atomic<int> ran{0};
  EXPECT_THROW (pool.run ([&] (std::size_t i) {
    ++ran;
    if (i == 1) throw std::runtime_error ("boom");
  }),
                std::runtime_error);
  EXPECT_EQ (ran.load (), 3); // the others finished
  pool.run ([&] (std::size_t) { ++ran; }); // the pool still works
  EXPECT_EQ (ran.load (), 6);
}

TEST (DevicePoolTest, ConcurrentCallersAreSafe)
{
  DevicePool pool (DevicePool::parse ("cpu:2"));
  std::atomic<int> total{0};
  std::vector<std::thread> users;
  for (int t = 0; t < 4; ++t)
    users.emplace_back ([&] {
      for (int r = 0; r < 50; ++r) pool.run ([&] (std::size_t) { ++total; });
    });
  for (auto& u : users) u.join ();
  EXPECT_EQ (total.load (), 4 * 50 * 2);
}

TEST (DevicePoolTest, FreeMemoryAndDescribe)
{
  DevicePool pool (DevicePool::parse ("cpu:2"));
  EXPECT_GT (pool.freeMemory (0), 0u);
  EXPECT_EQ (pool.describe (), "cpux2");
  EXPECT_GE (pool.cpuThreads (0), 1);
}

TEST (DevicePoolTest, DefaultPoolFollowsTheEnvironment)
{
  setDefaultDevicePool (nullptr);
  setenv ("PCL_MULTIGPU_DEVICES", "cpu:2", 1);
  EXPECT_EQ (defaultDevicePool ()->size (), 2u);
  setDefaultDevicePool (nullptr);
  setenv ("PCL_MULTIGPU_DEVICES", "nonsense", 1);
  EXPECT_THROW (defaultDevicePool (), InvalidArgument);
  unsetenv ("PCL_MULTIGPU_DEVICES");
  setDefaultDevicePool (nullptr);
  const auto pool = defaultDevicePool ();
  EXPECT_GE (pool->size (), 1u);
  if (cudaDeviceCount () == 0) EXPECT_FALSE (pool->device (0).isCuda ());
  setDefaultDevicePool (nullptr);
}


TEST (HostMemory, BackgroundPrefaultKeepsWhatIsWrittenBesideIt)
{
  // The prefault maps pages without writing them: values written before it and while it runs survive.
  HostVector<std::int64_t> v;
  pcl::multigpu::detail::growForWrite (v, std::size_t (24) << 20); // 192 MB, unwritten
  for (std::size_t i = 0; i < v.size (); i += 4096) v[i] = static_cast<std::int64_t> (i) * 3;
  {
    pcl::multigpu::detail::BackgroundPrefault prefault;
    prefault.add (v.data (), v.size () * sizeof (std::int64_t), 3);
    for (std::size_t i = 1; i < v.size (); i += 7) v[i] = -static_cast<std::int64_t> (i);
  }
  std::size_t wrong = 0;
  for (std::size_t i = 0; i < v.size (); ++i) {
    if (i % 7 == 1) wrong += v[i] != -static_cast<std::int64_t> (i) ? 1 : 0; // written last
    else if (i % 4096 == 0) wrong += v[i] != static_cast<std::int64_t> (i) * 3 ? 1 : 0;
  }
  EXPECT_EQ (wrong, 0u);
}

TEST (DevicePoolTest, MemoryUseCountsEachLogicalDevicesBuffers)
{
  DevicePool pool (DevicePool::parse ("cpu:3"));
  std::vector<DeviceBuffer<char>> held (3);
  // Device d holds (d + 1) MB; device 1 also takes and frees 5 MB more (its peak), and device 2 allocates
  // for all three from inside its task: run() called there runs them inline, each counted as its own.
  pool.run ([&] (std::size_t d) {
    held[d].reserve (pool.device (d), (d + 1) << 20);
    if (d == 1) DeviceBuffer<char> tmp (pool.device (d), 5 << 20);
  });
  for (std::size_t d = 0; d < 3; ++d) {
    EXPECT_EQ (pool.memoryUse (d).current, (d + 1) << 20) << d;
    EXPECT_EQ (pool.memoryUse (d).peak, d == 1 ? std::size_t (7) << 20 : (d + 1) << 20) << d;
  }
  std::vector<DeviceBuffer<char>> nested (3);
  pool.run ([&] (std::size_t d) {
    if (d == 2) pool.run ([&] (std::size_t e) { nested[e].reserve (pool.device (e), 1 << 20); });
  });
  for (std::size_t d = 0; d < 3; ++d) EXPECT_EQ (pool.memoryUse (d).current, (d + 2) << 20) << d;
  // Buffers freed on another thread still leave their device's count; the caller's own are not counted.
  held.clear ();
  DeviceBuffer<char> mine (Device{}, 1 << 20);
  for (std::size_t d = 0; d < 3; ++d) EXPECT_EQ (pool.memoryUse (d).current, std::size_t (1) << 20) << d;
  pool.resetMemoryPeaks ();
  for (std::size_t d = 0; d < 3; ++d) EXPECT_EQ (pool.memoryUse (d).peak, std::size_t (1) << 20) << d;
  // Another pool's devices count from zero.
  DevicePool other (DevicePool::parse ("cpu:3"));
  EXPECT_EQ (other.memoryUse (0).peak, 0u);
  EXPECT_THROW (other.memoryUse (3), InvalidArgument);
}
TEST (Buffers, MoveOnlyAndBoundToTheirDevice)
{
  const Device cpu{Backend::Cpu, 0};
  DeviceBuffer<int> a (cpu, 1000);
  ASSERT_NE (a.data (), nullptr);
  a.data ()[999] = 42;
  DeviceBuffer<int> b (std::move (a));
  EXPECT_EQ (a.data (), nullptr);
  EXPECT_EQ (b.size (), 1000u);
  EXPECT_EQ (b.data ()[999], 42);
  b.reserve (10); // smaller: keeps the memory
  EXPECT_EQ (b.size (), 10u);
  EXPECT_EQ (b.data ()[999], 42);
  static_assert (!std::is_copy_constructible<DeviceBuffer<int>>::value, "move-only");
  PinnedBuffer<float> p (16, false);
  EXPECT_NE (p.data (), nullptr);
}

TEST (Buffers, CudaAllocationFailureIsADeviceError)
{
  if (cudaDeviceCount () == 0) GTEST_SKIP () << "no CUDA device visible";
  const Device gpu{Backend::Cuda, 0};
  try {
    DeviceBuffer<char> huge (gpu, std::size_t (1) << 50); // a petabyte
    FAIL () << "allocated a petabyte";
  } catch (const DeviceError& e) {
    EXPECT_NE (std::string (e.what ()).find ("cudaMalloc"), std::string::npos) << e.what ();
  }
}

TEST (Staging, PageableAndPinnedCopiesRoundTripAtEverySize)
{
  // copyStaged() (staging.h) moves large pageable copies through two pinned chunks, the host copy of one
  // overlapped with the DMA of the other: every byte must land, at sizes around the chunk edges and the
  // staging threshold, up and down, from pageable, pinned and device memory, and on two threads at once.
  if (cudaDeviceCount () == 0) GTEST_SKIP () << "no CUDA device visible";
  const DevicePool::Ptr pool = DevicePool::create ("cuda:0");
  const std::size_t C = detail::kStagingChunkBytes, M = detail::kStagedMinBytes;
  const std::size_t sizes[] = {1, 4096, M - 1, M, M + 3, C - 1, C, C + 1, 2 * C, 3 * C + 12345, 9 * C + 5};
  pool->run ([&] (std::size_t) {
    void* stream = pool->stream (0);
    for (std::size_t n : sizes) {
      std::vector<unsigned char> src (n), back (n, 0);
      for (std::size_t i = 0; i < n; ++i) src[i] = static_cast<unsigned char> ((i * 2654435761u) >> 13);
      DeviceBuffer<unsigned char> d (pool->device (0), n), d2 (pool->device (0), n);
      detail::copyStaged (d.data (), src.data (), n, stream);
      detail::copyStaged (d2.data (), d.data (), n, stream); // device to device
      detail::copyStaged (back.data (), d2.data (), n, stream);
      EXPECT_TRUE (back == src) << n << " bytes, pageable";
      PinnedBuffer<unsigned char> pinned (n, true);
      detail::copyStaged (pinned.data (), d.data (), n, stream);
      EXPECT_EQ (std::memcmp (pinned.data (), src.data (), n), 0) << n << " bytes, into pinned memory";
      std::fill (back.begin (), back.end (), 0);
      detail::copyStaged (d2.data (), pinned.data (), n, stream);
      detail::copyStaged (back.data (), d2.data (), n, stream);
      EXPECT_TRUE (back == src) << n << " bytes, from pinned memory";
    }
  });
  // Inside a parallel region: in turns, the host copies as tasks of the team.
  pool->run ([&] (std::size_t) {
    const std::size_t n = 5 * C + 77;
    std::vector<unsigned char> src (n), back (n, 0);
    for (std::size_t i = 0; i < n; ++i) src[i] = static_cast<unsigned char> (i * 31 + 7);
    DeviceBuffer<unsigned char> d (pool->device (0), n);
#pragma omp parallel num_threads(2)
#pragma omp single
    {
      detail::copyStaged (d.data (), src.data (), n, pool->stream (0));
      detail::copyStaged (back.data (), d.data (), n, pool->stream (0));
    }
    EXPECT_TRUE (back == src) << "inside a parallel region";
  });
  // Two threads at once (each its own stream and staging set).
  const DevicePool::Ptr two = DevicePool::create ("cuda:0x2");
  std::atomic<int> bad{0};
  two->run ([&] (std::size_t i) {
    const std::size_t n = 2 * C + 17 * (i + 1);
    std::vector<std::uint32_t> src (n / 4), back (n / 4, 0);
    for (std::size_t j = 0; j < src.size (); ++j) src[j] = static_cast<std::uint32_t> (j * 7 + i);
    DeviceBuffer<std::uint32_t> d (two->device (i), src.size ());
    for (int r = 0; r < 3; ++r) {
      detail::copyStaged (d.data (), src.data (), src.size () * 4, two->stream (i));
      detail::copyStaged (back.data (), d.data (), src.size () * 4, two->stream (i));
      bad += back != src;
    }
  });
  EXPECT_EQ (bad.load (), 0);
}

namespace {

/** Runs `body(comm)` on R threads, one rank of threadCommunicators(R) each; rethrows a thread's exception. */
void
onThreadRanks (int R, const std::function<void (Communicator&)>& body)
{
  const std::vector<Communicator::Ptr> comms = threadCommunicators (R);
  FirstError error;
  std::vector<std::thread> threads;
  for (int r = 0; r < R; ++r)
    threads.emplace_back ([&, r] {
      try {
        body (*comms[static_cast<std::size_t> (r)]);
      } catch (...) {
        error.capture ();
      }
    });
  for (std::thread& t : threads) t.join ();
  error.rethrow ();
}

const int kThreadRanks[] = {1, 2, 3, 5};

} // namespace

TEST (ExactFloatSum, RoundsTheExactSumOnceWhateverTheOrder)
{
  using pcl::multigpu::ExactFloatSum;
  auto sumOf = [] (const std::vector<float>& v) {
    ExactFloatSum s;
    for (const float x : v) s.add (x);
    return s.value ();
  };
  EXPECT_EQ (ExactFloatSum ().value (), 0.0);
  // Ties to even, and a far smaller term that breaks the tie.
  EXPECT_EQ (sumOf ({1.f, std::ldexp (1.f, -53)}), 1.0);
  EXPECT_EQ (sumOf ({1.f, std::ldexp (1.f, -53), std::ldexp (1.f, -100)}), 1.0 + std::ldexp (1.0, -52));
  EXPECT_EQ (sumOf ({1.f + std::ldexp (1.f, -23), std::ldexp (1.f, -53)}), 1.0 + std::ldexp (1.0, -23)); // to even: down
  EXPECT_EQ (sumOf ({1.f, std::ldexp (1.f, -52), std::ldexp (1.f, -53)}), 1.0 + std::ldexp (1.0, -51));        // to even: up
  // Subnormals, the largest floats, and what is ignored (negative, NaN, infinite).
  EXPECT_EQ (sumOf ({std::ldexp (1.f, -149), std::ldexp (1.f, -149), std::ldexp (3.f, -149)}), std::ldexp (5.0, -149));
  EXPECT_EQ (sumOf ({3.0e38f, 3.0e38f, -1.f, NAN, INFINITY}), 2.0 * static_cast<double> (3.0e38f));
  // Integers: exact in a double summed in order, the reference.
  std::mt19937 rng (5);
  std::vector<float> ints (100000);
  double ref = 0.0;
  for (float& x : ints) ref += (x = static_cast<float> (rng () % (1u << 20)));
  EXPECT_EQ (sumOf (ints), ref);
  // Any order, any split, merged: the same bits (and near a plain double sum).
  std::vector<float> v (20000);
  for (float& x : v) x = std::ldexp (static_cast<float> (rng () % (1u << 24)), static_cast<int> (rng () % 40) - 44);
  const double want = sumOf (v);
  double forward = 0.0;
  for (const float x : v) forward += x;
  EXPECT_NEAR (want, forward, 1e-12 * want);
  for (int trial = 0; trial < 5; ++trial) {
    std::shuffle (v.begin (), v.end (), rng);
    ExactFloatSum a, b;
    const std::size_t cut = rng () % v.size ();
    for (std::size_t i = 0; i < v.size (); ++i) (i < cut ? a : b).add (v[i]);
    b.merge (a);
    EXPECT_EQ (b.value (), want) << "trial " << trial;
  }
}

TEST (SelfCommunicator, EveryCollective)
{
  const Communicator::Ptr self = selfCommunicator ();
  EXPECT_EQ (self->rank (), 0);
  EXPECT_EQ (self->size (), 1);
  comm_cases::everything (*self);
}

TEST (ThreadCommunicators, RanksAndSizes)
{
  EXPECT_THROW (threadCommunicators (0), InvalidArgument);
  EXPECT_THROW (threadCommunicators (-2), InvalidArgument);
  const std::vector<Communicator::Ptr> comms = threadCommunicators (3);
  ASSERT_EQ (comms.size (), 3u);
  for (int r = 0; r < 3; ++r) {
    EXPECT_EQ (comms[r]->rank (), r);
    EXPECT_EQ (comms[r]->size (), 3);
  }
}

TEST (ThreadCommunicators, Allreduce)
{
  for (int R : kThreadRanks) onThreadRanks (R, comm_cases::allreduce);
}

TEST (ThreadCommunicators, Allgather)
{
  for (int R : kThreadRanks) onThreadRanks (R, comm_cases::allgather);
}

TEST (ThreadCommunicators, AlltoallvEmptyUnevenLarge)
{
  for (int R : kThreadRanks) onThreadRanks (R, comm_cases::alltoallv);
}

TEST (ThreadCommunicators, AlltoallvMisuseThrowsOnEveryRank)
{
  for (int R : kThreadRanks) onThreadRanks (R, comm_cases::alltoallvMisuse);
}

TEST (ThreadCommunicators, ExclusiveScanAndAnyRank)
{
  for (int R : kThreadRanks) onThreadRanks (R, comm_cases::scanAndAny);
}

TEST (ThreadCommunicators, GhostExchange)
{
  for (int R : kThreadRanks) onThreadRanks (R, comm_cases::ghostExchange);
}

TEST (ThreadCommunicators, MismatchedCollectivesThrowOnEveryRank)
{
  // Rank 0 reduces 3 values where the others reduce 4, then rank 0 calls barrier() where the others gather:
  // each time every rank throws, and the group is still usable after.
  for (int R : {2, 3, 5})
    onThreadRanks (R, [] (Communicator& c) {
      std::uint64_t v[4] = {1, 2, 3, 4};
      EXPECT_THROW (c.allreduceSum (v, c.rank () == 0 ? 3 : 4), InvalidArgument);
      int x = c.rank ();
      std::vector<int> all (static_cast<std::size_t> (c.size ()));
      if (c.rank () == 0)
        EXPECT_THROW (c.barrier (), InvalidArgument);
      else
        EXPECT_THROW (c.allgather (&x, sizeof x, all.data ()), InvalidArgument);
      c.allgather (&x, sizeof x, all.data ());
      for (int r = 0; r < c.size (); ++r) EXPECT_EQ (all[static_cast<std::size_t> (r)], r);
    });
}

TEST (ThreadCommunicators, EveryCallBlocksUntilAllRanksMadeIt)
{
  // Rank r sleeps r * 20 ms before each barrier and reduction: no rank leaves a call before the last has
  // entered it, over many generations of the barrier.
  for (int R : {2, 3, 5}) {
    std::atomic<int> entered{0};
    std::atomic<int> early{0};
    onThreadRanks (R, [&] (Communicator& c) {
      for (int round = 1; round <= 4; ++round) {
        std::this_thread::sleep_for (std::chrono::milliseconds (20 * c.rank ()));
        ++entered;
        if (round % 2) {
          c.barrier ();
        } else {
          std::uint64_t one = 1;
          c.allreduceSum (&one, 1);
          EXPECT_EQ (one, static_cast<std::uint64_t> (c.size ()));
        }
        if (entered.load () < round * c.size ()) ++early;
        c.barrier (); // nobody enters the next round before all have checked this one
      }
    });
    EXPECT_EQ (early.load (), 0) << R << " ranks";
  }
}

TEST (ThreadCommunicators, EveryCollectiveInOneRun)
{
  for (int R : kThreadRanks) onThreadRanks (R, comm_cases::everything);
}
