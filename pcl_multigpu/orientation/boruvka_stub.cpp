// A CPU-only build has no CUDA Borůvka.
#include "pcl_multigpu/orientation/boruvka_backend.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {

void
boruvkaCuda (const DevicePool&, const OrientGraph&, const DeviceKnnResult&, const float*, BoruvkaOutput&, DeviceNormals*, const KnnIndex*,
             const BoruvkaRoundDone&)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
