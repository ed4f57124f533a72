// A CPU-only build has no CUDA ICP backend.
#include "pcl_multigpu/icp/icp_backend.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {

void
icpSumsCuda (const DevicePool&, std::size_t, const IcpArgs&, const Range&, const Range&, std::vector<double>&, DeviceBuffer<double>&)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
