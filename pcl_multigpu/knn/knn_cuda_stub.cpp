// A CPU-only build has no CUDA replica.
#include "pcl_multigpu/knn/grid_replica.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {

std::unique_ptr<GridReplica>
makeCudaReplica (const DevicePool&, std::size_t)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
