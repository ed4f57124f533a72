/** \file error.h
 *  \brief Exceptions thrown by the engine. */
#pragma once

#include <exception>
#include <mutex>
#include <stdexcept>
#include <string>

namespace pcl {
namespace multigpu {

/** \brief A device (CUDA) call failed: carries the call, the place and the runtime's message. */
class DeviceError : public std::runtime_error
{
public:
  /** \brief Build from the failing call's text, its file and line, and the runtime's message. */
  DeviceError (const std::string& call, const char* file, int line, const std::string& message);

  /** \brief The call that failed, as written in the source. */
  const std::string& call () const { return call_; }

private:
  std::string call_;
};

/** \brief The engine was asked for something the input or configuration cannot give. */
class InvalidArgument : public std::invalid_argument
{
public:
  using std::invalid_argument::invalid_argument;
};

/** \brief The first exception of several threads (an OpenMP loop, helper threads), kept for the caller:
 *  capture() in a catch block (thread-safe), rethrow() once the threads are done. */
class FirstError
{
public:
  void
  capture () noexcept
  {
    std::lock_guard<std::mutex> guard (lock_);
    if (!error_) error_ = std::current_exception ();
  }
  bool
  any () noexcept
  {
    std::lock_guard<std::mutex> guard (lock_);
    return static_cast<bool> (error_);
  }
  void
  rethrow ()
  {
    if (error_) std::rethrow_exception (error_);
  }

private:
  std::mutex lock_;
  std::exception_ptr error_;
};

} // namespace multigpu
} // namespace pcl
