#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {

DeviceError::DeviceError (const std::string& call, const char* file, int line, const std::string& message)
: std::runtime_error ("pcl_multigpu: device call failed: " + call + " at " + file + ":" + std::to_string (line) +
                      ": " + message)
, call_ (call)
{}

} // namespace multigpu
} // namespace pcl
