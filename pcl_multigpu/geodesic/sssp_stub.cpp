// A CPU-only build has no CUDA shortest-path backend.
#include "pcl_multigpu/geodesic/sssp_backend.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {

std::shared_ptr<SsspGraph>
makeCudaSsspGraph (const DevicePool&, std::size_t, const GeodesicGraph&, const float*, const SsspOptions&)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

std::unique_ptr<SsspDevice>
makeCudaSsspLane (const std::shared_ptr<SsspGraph>&)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

std::unique_ptr<SsspBatch>
makeCudaSsspBatch (const std::shared_ptr<SsspGraph>&, int, const SsspOptions&)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

std::size_t
cudaSsspFreeMemory (const SsspGraph&)
{
  return 0;
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
