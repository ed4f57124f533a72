#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/runtime/env.h"

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdlib>
#include <deque>
#include <exception>
#include <iostream>
#include <map>
#include <mutex>
#include <sstream>
#include <thread>
#include <unordered_map>

#include "pcl_multigpu/config.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/cuda_api.h"
#include "pcl_multigpu/runtime/error.h"

#ifdef _OPENMP
#include <omp.h>
#endif

namespace pcl {
namespace multigpu {

// ---------------------------------------------------------------------------------------------------
// Device

bool builtWithCuda () { return PCL_MULTIGPU_WITH_CUDA != 0; }

int cudaDeviceCount () { return cuda::deviceCount (); }

std::string
Device::str () const
{
  return isCuda () ? "cuda:" + std::to_string (ordinal) : std::string ("cpu");
}

std::string
deviceName (const Device& device)
{
  if (device.isCuda ()) return cuda::deviceName (device.ordinal);
  return "CPU (" + std::to_string (std::max (1u, std::thread::hardware_concurrency ())) + " threads)";
}

// ---------------------------------------------------------------------------------------------------
// Memory

namespace {

/** \brief Which logical device the calling thread works for: (pool id, index); pool 0 is none. Set by
 *  the workers, and by run() around the tasks it runs inline. */
struct Slot
{
  std::uint64_t pool = 0;
  std::size_t index = 0;
  bool operator< (const Slot& o) const { return pool != o.pool ? pool < o.pool : index < o.index; }
};
thread_local Slot tls_slot;

/** \brief DeviceBuffer's allocations by logical device (DevicePool::memoryUse): each allocation's slot
 *  and size, each slot's bytes now and at most. Allocations are rare and large (a cudaMalloc costs far
 *  more than the lock). */
struct MemoryLedger
{
  struct Entry
  {
    Slot slot;
    std::size_t bytes;
  };
  std::mutex mutex;
  std::unordered_map<const void*, Entry> live;
  std::map<Slot, DevicePool::MemoryUse> use;

  void
  add (const void* p, std::size_t bytes)
  {
    if (!tls_slot.pool) return;
    std::lock_guard<std::mutex> lock (mutex);
    live[p] = Entry{tls_slot, bytes};
    DevicePool::MemoryUse& u = use[tls_slot];
    u.current += bytes;
    u.peak = std::max (u.peak, u.current);
  }
  void
  remove (const void* p) noexcept
  {
    std::lock_guard<std::mutex> lock (mutex);
    const auto it = live.find (p);
    if (it == live.end ()) return;
    use[it->second.slot].current -= it->second.bytes;
    live.erase (it);
  }
};

MemoryLedger&
ledger ()
{
  static MemoryLedger* l = new MemoryLedger (); // never destroyed: buffers may be freed at exit
  return *l;
}

std::atomic<std::uint64_t> next_pool_id{1};

} // namespace

namespace detail {

void*
allocate (const Device& device, std::size_t bytes)
{
  if (bytes == 0) return nullptr;
  void* p = nullptr;
  if (device.isCuda ()) {
    p = cuda::deviceMalloc (device.ordinal, bytes); // the caller's current device left as it was
  } else {
    p = std::aligned_alloc (64, (bytes + 63) / 64 * 64);
    if (!p) throw std::bad_alloc ();
  }
  try {
    ledger ().add (p, bytes);
  } catch (...) {
    deallocate (device, p);
    throw;
  }
  return p;
}

void
deallocate (const Device& device, void* ptr) noexcept
{
  if (!ptr) return;
  ledger ().remove (ptr);
  if (device.isCuda ()) {
    cuda::deviceFree (device.ordinal, ptr); // the caller's current device left as it was
  } else {
    std::free (ptr);
  }
}

void*
allocatePinned (std::size_t bytes, bool use_cuda)
{
  if (bytes == 0) return nullptr;
  if (use_cuda) return cuda::hostMalloc (bytes);
  void* p = std::aligned_alloc (64, (bytes + 63) / 64 * 64);
  if (!p) throw std::bad_alloc ();
  return p;
}

void
deallocatePinned (void* ptr, bool use_cuda) noexcept
{
  if (use_cuda) cuda::hostFree (ptr);
  else std::free (ptr);
}

} // namespace detail

// ---------------------------------------------------------------------------------------------------
// Worker: one host thread per logical device, a FIFO of tasks.

namespace {
thread_local const DevicePool* tls_current_pool = nullptr;
} // namespace

struct DevicePool::Worker
{
  Device device;
  void* stream = nullptr;
  std::thread thread;
  std::mutex mutex;
  std::condition_variable cv;
  std::deque<std::function<void ()>> tasks;
  bool stop = false;
  std::exception_ptr init_error;

  void
  loop (const DevicePool* pool, Slot slot, std::mutex* ready_mutex, std::condition_variable* ready_cv, int* ready)
  {
    tls_current_pool = pool;
    tls_slot = slot;
    try {
      if (device.isCuda ()) {
        cuda::setDevice (device.ordinal);
        stream = cuda::createStream ();
      }
    } catch (...) {
      init_error = std::current_exception ();
    }
    {
      // Notified under the lock: the constructor's ready_cv lives on its stack, and the constructor may
      // return (destroying it) as soon as it sees the count; a notify after the unlock could touch a dead
      // condition variable, or the one a later call built in its place (a lost wake-up, a hang).
      std::lock_guard<std::mutex> lock (*ready_mutex);
      ++*ready;
      ready_cv->notify_all ();
    }
    for (;;) {
      std::function<void ()> task;
      {
        std::unique_lock<std::mutex> lock (mutex);
        cv.wait (lock, [&] { return stop || !tasks.empty (); });
        if (stop && tasks.empty ()) break;
        task = std::move (tasks.front ());
        tasks.pop_front ();
      }
      task ();
    }
    if (stream) {
      try {
        cuda::streamSynchronize (stream);
      } catch (...) {
      }
      cuda::destroyStream (stream);
    }
  }
};

DevicePool::DevicePool (const std::vector<Device>& logical_devices) : devices_ (logical_devices), id_ (next_pool_id++)
{
  if (devices_.empty ()) throw InvalidArgument ("pcl_multigpu: a DevicePool needs at least one device");
  const int n_cuda = cuda::deviceCount ();
  std::size_t n_cpu = 0;
  for (const auto& d : devices_) {
    if (d.isCuda ()) {
      if (!builtWithCuda ())
        throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): cannot use " + d.str ());
      if (d.ordinal < 0 || d.ordinal >= n_cuda)
        throw InvalidArgument ("pcl_multigpu: no CUDA device " + d.str () + " (" + std::to_string (n_cuda) + " visible)");
    } else {
      ++n_cpu;
    }
  }
  int hw = static_cast<int> (std::max (1u, std::thread::hardware_concurrency ()));
#ifdef _OPENMP
  hw = std::max (1, omp_get_max_threads ());
#endif
  cpu_threads_ = n_cpu ? std::max (1, hw / static_cast<int> (n_cpu)) : hw;

  std::mutex ready_mutex;
  std::condition_variable ready_cv;
  int ready = 0;
  for (const auto& d : devices_) {
    auto w = std::make_unique<Worker> ();
    w->device = d;
    Worker* raw = w.get ();
    const Slot slot{id_, workers_.size ()};
    w->thread = std::thread ([raw, this, slot, &ready_mutex, &ready_cv, &ready] { raw->loop (this, slot, &ready_mutex, &ready_cv, &ready); });
    workers_.push_back (std::move (w));
  }
  {
    std::unique_lock<std::mutex> lock (ready_mutex);
    ready_cv.wait (lock, [&] { return ready == static_cast<int> (workers_.size ()); });
  }
  for (auto& w : workers_) {
    if (w->init_error) {
      std::exception_ptr e = w->init_error;
      for (auto& x : workers_) {
        {
          std::lock_guard<std::mutex> lock (x->mutex);
          x->stop = true;
        }
        x->cv.notify_all ();
        x->thread.join ();
      }
      workers_.clear ();
      std::rethrow_exception (e);
    }
  }
}

DevicePool::~DevicePool ()
{
  for (auto& w : workers_) {
    {
      std::lock_guard<std::mutex> lock (w->mutex);
      w->stop = true;
    }
    w->cv.notify_all ();
  }
  for (auto& w : workers_)
    if (w->thread.joinable ()) w->thread.join ();
}

bool
DevicePool::allCuda () const
{
  return std::all_of (devices_.begin (), devices_.end (), [] (const Device& d) { return d.isCuda (); });
}

std::string
DevicePool::describe () const
{
  // Group consecutive equal devices as "cuda:0x2".
  std::ostringstream os;
  for (std::size_t i = 0; i < devices_.size ();) {
    std::size_t j = i;
    while (j < devices_.size () && devices_[j] == devices_[i]) ++j;
    if (i) os << ",";
    os << devices_[i].str ();
    if (j - i > 1) os << "x" << (j - i);
    i = j;
  }
  if (allCuda ()) os << " (" << cuda::deviceName (devices_[0].ordinal) << ")";
  return os.str ();
}

std::vector<Range>
DevicePool::split (std::size_t n) const
{
  const std::size_t parts = devices_.size ();
  std::vector<Range> out (parts);
  const std::size_t base = n / parts, extra = n % parts;
  std::size_t b = 0;
  for (std::size_t i = 0; i < parts; ++i) {
    const std::size_t len = base + (i < extra ? 1 : 0);
    out[i] = {b, b + len};
    b += len;
  }
  return out;
}

void
DevicePool::run (const std::function<void (std::size_t)>& task) const
{
  const std::size_t n = workers_.size ();
  if (tls_current_pool == this) {
    // Re-entrant call from one of our own workers: queueing would deadlock, so run inline (each task's
    // allocations counted as its own device's).
    const Slot mine = tls_slot;
    struct Restore
    {
      Slot s;
      ~Restore () { tls_slot = s; }
    } restore{mine};
    for (std::size_t i = 0; i < n; ++i) {
      tls_slot = Slot{id_, i};
      task (i);
    }
    return;
  }
  std::mutex done_mutex;
  std::condition_variable done_cv;
  std::size_t done = 0;
  std::vector<std::exception_ptr> errors (n);
  for (std::size_t i = 0; i < n; ++i) {
    Worker& w = *workers_[i];
    {
      std::lock_guard<std::mutex> lock (w.mutex);
      w.tasks.emplace_back ([&, i] {
        try {
          task (i);
        } catch (...) {
          errors[i] = std::current_exception ();
        }
        {
          // Under the lock, as in the constructor: done_cv is run()'s local and dies once it returns.
          std::lock_guard<std::mutex> l (done_mutex);
          ++done;
          done_cv.notify_all ();
        }
      });
    }
    w.cv.notify_one ();
  }
  {
    std::unique_lock<std::mutex> lock (done_mutex);
    done_cv.wait (lock, [&] { return done == n; });
  }
  for (auto& e : errors)
    if (e) std::rethrow_exception (e);
}

void* DevicePool::stream (std::size_t i) const { return workers_.at (i)->stream; }

DevicePool::MemoryUse
DevicePool::memoryUse (std::size_t i) const
{
  if (i >= devices_.size ()) throw InvalidArgument ("pcl_multigpu: memoryUse() of a logical device the pool does not have");
  MemoryLedger& l = ledger ();
  std::lock_guard<std::mutex> lock (l.mutex);
  const auto it = l.use.find (Slot{id_, i});
  return it == l.use.end () ? MemoryUse{} : it->second;
}

void
DevicePool::resetMemoryPeaks () const
{
  MemoryLedger& l = ledger ();
  std::lock_guard<std::mutex> lock (l.mutex);
  for (std::size_t i = 0; i < devices_.size (); ++i) {
    const auto it = l.use.find (Slot{id_, i});
    if (it != l.use.end ()) it->second.peak = it->second.current;
  }
}

std::size_t
DevicePool::freeMemory (std::size_t i) const
{
  const Device& d = devices_.at (i);
  const std::size_t sharing =
      static_cast<std::size_t> (std::count (devices_.begin (), devices_.end (), d));
  std::size_t free_bytes = 0;
  if (d.isCuda ()) {
    std::size_t total = 0;
    cuda::setDevice (d.ordinal);
    cuda::memGetInfo (free_bytes, total);
  } else {
    const long pages = sysconf (_SC_AVPHYS_PAGES), page = sysconf (_SC_PAGESIZE);
    free_bytes = (pages > 0 && page > 0) ? static_cast<std::size_t> (pages) * static_cast<std::size_t> (page) : (std::size_t (1) << 32);
  }
  return free_bytes / std::max<std::size_t> (1, sharing);
}

int DevicePool::cpuThreads (std::size_t) const { return cpu_threads_; }

// ---------------------------------------------------------------------------------------------------
// Parsing

namespace {

[[noreturn]] void
badSpec (const std::string& spec, const std::string& why)
{
  throw InvalidArgument ("pcl_multigpu: bad device spec '" + spec + "': " + why +
                         " (expected cpu, cpu:N, cuda, cuda:0,1 or cuda:0xN)");
}

int
parseCount (const std::string& spec, const std::string& s)
{
  if (s.empty () || s.size () > 4 || !std::all_of (s.begin (), s.end (), ::isdigit)) badSpec (spec, "'" + s + "' is not a number");
  const int v = std::stoi (s);
  if (v < 0 || v > 1024) badSpec (spec, "'" + s + "' is out of range");
  return v;
}

} // namespace

std::vector<Device>
DevicePool::parse (const std::string& raw)
{
  std::string spec;
  for (char c : raw)
    if (!std::isspace (static_cast<unsigned char> (c))) spec += static_cast<char> (std::tolower (static_cast<unsigned char> (c)));
  std::vector<Device> out;
  const auto colon = spec.find (':');
  const std::string head = spec.substr (0, colon);
  const std::string tail = colon == std::string::npos ? "" : spec.substr (colon + 1);
  if (colon != std::string::npos && tail.empty ()) badSpec (raw, "nothing after ':'");
  if (head == "cpu") {
    const int n = tail.empty () ? 1 : parseCount (raw, tail);
    if (n < 1) badSpec (raw, "cpu:N needs N >= 1");
    out.assign (static_cast<std::size_t> (n), Device{Backend::Cpu, 0});
    return out;
  }
  if (head != "cuda" && head != "gpu") badSpec (raw, "unknown backend '" + head + "'");
  if (!builtWithCuda ())
    throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): cannot use '" + raw + "'");
  const int n_cuda = cuda::deviceCount ();
  if (tail.empty ()) {
    if (n_cuda == 0) throw InvalidArgument ("pcl_multigpu: '" + raw + "' asks for CUDA devices, but none is visible");
    for (int i = 0; i < n_cuda; ++i) out.push_back (Device{Backend::Cuda, i});
    return out;
  }
  std::stringstream ss (tail);
  std::string item;
  while (std::getline (ss, item, ',')) {
    const auto x = item.find ('x');
    const int ord = parseCount (raw, item.substr (0, x));
    const int times = x == std::string::npos ? 1 : parseCount (raw, item.substr (x + 1));
    if (times < 1) badSpec (raw, "a multiplicity must be >= 1");
    if (ord >= n_cuda)
      throw InvalidArgument ("pcl_multigpu: no CUDA device " + std::to_string (ord) + " (" + std::to_string (n_cuda) + " visible) in '" + raw + "'");
    for (int t = 0; t < times; ++t) out.push_back (Device{Backend::Cuda, ord});
  }
  if (out.empty ()) badSpec (raw, "no device listed");
  return out;
}

DevicePool::Ptr DevicePool::create (const std::string& spec) { return std::make_shared<DevicePool> (parse (spec)); }

// ---------------------------------------------------------------------------------------------------
// Default pool

namespace {
std::mutex g_default_mutex;
DevicePool::Ptr g_default;
} // namespace

DevicePool::Ptr
defaultDevicePool ()
{
  std::lock_guard<std::mutex> lock (g_default_mutex);
  if (g_default) return g_default;
  const std::string env = detail::envDevices ();
  if (!env.empty ()) {
    g_default = DevicePool::create (env);
  } else if (cuda::deviceCount () > 0) {
    g_default = DevicePool::create ("cuda");
  } else {
    static std::once_flag said;
    std::call_once (said, [] {
      std::cerr << "pcl_multigpu: "
                << (builtWithCuda () ? "no CUDA device is visible" : "built without CUDA")
                << "; running on the CPU backend (set PCL_MULTIGPU_DEVICES to choose)\n";
    });
    g_default = DevicePool::create ("cpu");
  }
  return g_default;
}

void
setDefaultDevicePool (DevicePool::Ptr pool)
{
  std::lock_guard<std::mutex> lock (g_default_mutex);
  g_default = std::move (pool);
}

} // namespace multigpu
} // namespace pcl
