/** \file env.h
 *  \brief The environment switches of profiling runs and tests (PCL_MULTIGPU_TRACE, the A/B and sweep
 *  knobs of the kernels), read where they are used; the callers cache them where they are read often. */
#pragma once

#include <cstdlib>

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief Whether the variable is set to something other than empty or "0". */
inline bool
envFlag (const char* name)
{
  const char* v = std::getenv (name);
  return v && *v && *v != '0';
}

/** \brief The variable's value as a number, `fallback` when it is not set (or empty). */
inline double
envNumber (const char* name, double fallback)
{
  const char* v = std::getenv (name);
  return v && *v ? std::atof (v) : fallback;
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
