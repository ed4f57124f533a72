/** \file error.h
 *  \brief Exceptions thrown by the engine. */
#pragma once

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

} // namespace multigpu
} // namespace pcl
