// Device specs, the pool's threads and ranges, buffers, errors.
#include <gtest/gtest.h>

#include <atomic>
#include <set>
#include <thread>

#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/runtime/error.h"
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
