/** \file device_pool.h
 *  \brief DevicePool: logical devices, each with its own host thread and stream, and the process-wide
 *  default pool. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "pcl_multigpu/runtime/device.h"

namespace pcl {
namespace multigpu {

/** \brief A contiguous range [begin, end) of work items. */
struct Range
{
  std::size_t begin = 0;
  std::size_t end = 0;
  std::size_t size () const { return end - begin; }
};

/** \brief One or more logical devices. Several logical devices may share one physical GPU or the CPU,
 *  which is how one GPU (or CI's CPU) runs the multi-device code paths.
 *
 *  Each logical device owns a host thread (started at construction) and, on CUDA, a stream made on that
 *  thread; run() issues one task per logical device on its thread and waits for all of them. The pool is
 *  thread-safe: several user threads may call run() at once. A task that throws makes run() rethrow the
 *  first exception after all tasks have finished. */
class DevicePool
{
public:
  using Ptr = std::shared_ptr<DevicePool>;
  using ConstPtr = std::shared_ptr<const DevicePool>;

  /** \brief A pool of the given logical devices (at least one). CUDA ordinals must exist. */
  explicit DevicePool (const std::vector<Device>& logical_devices);
  ~DevicePool ();
  DevicePool (const DevicePool&) = delete;
  DevicePool& operator= (const DevicePool&) = delete;

  /** \brief Parse the PCL_MULTIGPU_DEVICES grammar: `cpu`, `cpu:N` (N logical CPU devices), `cuda` (every
   *  GPU), `cuda:0,1` (GPUs by ordinal), `cuda:0xN` (N logical devices on GPU 0); items of a list may be
   *  `IxN`. Throws InvalidArgument on a malformed spec, an unknown GPU, or CUDA in a CPU-only build. */
  static std::vector<Device> parse (const std::string& spec);
  /** \brief Make a pool from a spec (see parse()). */
  static Ptr create (const std::string& spec);

  /** \brief Number of logical devices. */
  std::size_t size () const { return devices_.size (); }
  /** \brief The physical device behind logical device i. */
  const Device& device (std::size_t i) const { return devices_.at (i); }
  /** \brief True when every logical device is a CUDA device. */
  bool allCuda () const;
  /** \brief E.g. "cuda:0x2 (NVIDIA H100 80GB HBM3)" or "cpu:3". */
  std::string describe () const;

  /** \brief Split [0, n) into size() contiguous ranges, in device order (the first ones get the remainder). */
  std::vector<Range> split (std::size_t n) const;

  /** \brief Run task(i) on logical device i's host thread for every i, in parallel; wait for all.
   *  Called from inside a task of this pool, the tasks run inline, one after another. */
  void run (const std::function<void (std::size_t)>& task) const;

  /** \brief The CUDA stream (cudaStream_t) of logical device i; nullptr on the CPU. Use it only from
   *  that device's thread, i.e. inside run(). */
  void* stream (std::size_t i) const;

  /** \brief Bytes of memory this logical device may use now: the physical device's free memory divided
   *  among the logical devices that share it. */
  std::size_t freeMemory (std::size_t i) const;

  /** \brief Host threads a CPU logical device uses for its parallel loops (the machine's threads divided
   *  among the pool's CPU logical devices, at least 1). */
  int cpuThreads (std::size_t i) const;

  /** \brief The library's memory on one logical device, in bytes: what DeviceBuffer allocated from that
   *  device's tasks (run()) and has not freed, and the most it held at once since the pool was made or
   *  since resetMemoryPeaks(). Device memory on CUDA, the CPU backend's buffers on the CPU; not the CUDA
   *  context, pinned staging or host vectors. Several logical devices on one GPU each count their own,
   *  which is how a peak per device is measured there. */
  struct MemoryUse
  {
    std::size_t current = 0;
    std::size_t peak = 0;
  };
  MemoryUse memoryUse (std::size_t i) const;
  /** \brief Every logical device's peak set to what it holds now. */
  void resetMemoryPeaks () const;

private:
  struct Worker;
  std::vector<Device> devices_;
  std::vector<std::unique_ptr<Worker>> workers_;
  int cpu_threads_ = 1;
  std::uint64_t id_ = 0; ///< this pool's key in the memory ledger (never reused)
};

/** \brief The process-wide default pool: from PCL_MULTIGPU_DEVICES, else every CUDA device, else the CPU
 *  (saying so once on stderr). Made on first use. */
DevicePool::Ptr defaultDevicePool ();

/** \brief Replace the process-wide default pool (nullptr: rebuild from the environment on next use). */
void setDefaultDevicePool (DevicePool::Ptr pool);

} // namespace multigpu
} // namespace pcl
