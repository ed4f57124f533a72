/** \file trace.h
 *  \brief Phase timings on stderr for profiling runs: set PCL_MULTIGPU_TRACE=1 (read once). Off, trace()
 *  costs one branch; the callers synchronise their streams for a trace only when it is on. */
#pragma once

#include <cstdarg>
#include <cstdio>
#include "pcl_multigpu/runtime/env.h"

namespace pcl {
namespace multigpu {
namespace detail {

inline bool
traceOn ()
{
  static const bool on = envTrace ();
  return on;
}

/** \brief printf-style line to stderr, prefixed "[pcl_multigpu] ", when traceOn(). */
inline void
trace (const char* fmt, ...)
{
  if (!traceOn ()) return;
  std::va_list args;
  va_start (args, fmt);
  std::fputs ("[pcl_multigpu] ", stderr);
  std::vfprintf (stderr, fmt, args);
  std::fputc ('\n', stderr);
  va_end (args);
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
