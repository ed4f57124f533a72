// A CPU-only build has no CUDA grid (makeCudaGrid throws), so this is never reached; it only links.
#include "pcl_multigpu/normals/normals_backend.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {

void
normalRowsCuda (DeviceGrid&, const QueryBatch&, int, float, const float*, float*)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
