/** \file device.h
 *  \brief Device: a backend (CPU or CUDA) and an ordinal, a plain value. */
#pragma once

#include <string>

namespace pcl {
namespace multigpu {

/** \brief The kinds of device the engine runs on. */
enum class Backend { Cpu, Cuda };

/** \brief A physical device: the CPU, or one CUDA GPU by ordinal. A value; compare and copy freely. */
struct Device
{
  Backend backend = Backend::Cpu;
  int ordinal = 0;

  /** \brief True for a CUDA device. */
  bool isCuda () const { return backend == Backend::Cuda; }
  /** \brief "cpu" or "cuda:N". */
  std::string str () const;

  bool operator== (const Device& o) const { return backend == o.backend && (backend == Backend::Cpu || ordinal == o.ordinal); }
  bool operator!= (const Device& o) const { return !(*this == o); }
};

/** \brief Whether this build of the engine has the CUDA backend. */
bool builtWithCuda ();

/** \brief Number of CUDA devices visible (0 without a driver, a GPU, or the CUDA backend). */
int cudaDeviceCount ();

/** \brief Human-readable name of a device ("NVIDIA H100 80GB HBM3", or "CPU (16 threads)"). */
std::string deviceName (const Device& device);

} // namespace multigpu
} // namespace pcl
