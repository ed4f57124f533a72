// A CPU-only build has no CUDA shortest-path backend.
#include "pcl_multigpu/geodesic/sssp_backend.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {

std::unique_ptr<SsspDevice>
makeCudaSsspDevice (const DevicePool&, std::size_t, const GeodesicGraph&, const float*, double)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
