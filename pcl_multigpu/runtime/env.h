/** \file env.h
 *  \brief The engine's two environment variables, read here and nowhere else: PCL_MULTIGPU_DEVICES (the
 *  default pool's devices, defaultDevicePool()) and PCL_MULTIGPU_TRACE (phase timings on stderr,
 *  trace.h). Every other setting is an option of the class that uses it. */
#pragma once

#include <cstdlib>
#include <string>

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief PCL_MULTIGPU_DEVICES, empty when it is not set. */
inline std::string
envDevices ()
{
  const char* v = std::getenv ("PCL_MULTIGPU_DEVICES");
  return v ? std::string (v) : std::string ();
}

/** \brief Whether PCL_MULTIGPU_TRACE is set to something other than empty or "0". */
inline bool
envTrace ()
{
  const char* v = std::getenv ("PCL_MULTIGPU_TRACE");
  return v && *v && *v != '0';
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
