// A CPU-only build has no CUDA grid.
#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {

std::unique_ptr<DeviceGrid>
makeCudaGrid (const DevicePool&, std::size_t)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
