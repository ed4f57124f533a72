// A CPU-only build has no CUDA grid (makeCudaGrid throws), so these are never reached; they only link.
#include "pcl_multigpu/knn/knn_backend.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace detail {
namespace {
[[noreturn]] void
noCuda ()
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}
} // namespace

std::size_t knnBytesPerQueryCuda (const DeviceGrid&, std::size_t, int) { noCuda (); }
void knnRowsCuda (DeviceGrid&, const QueryBatch&, int, float, KnnKernel, std::int32_t*, float*, std::int32_t*) { noCuda (); }
void radiusCountsCuda (DeviceGrid&, const QueryBatch&, float, std::uint32_t*) { noCuda (); }
void radiusRowsCuda (DeviceGrid&, const QueryBatch&, float, const std::int64_t*, std::int32_t*, float*) { noCuda (); }
void relabelRowsCuda (DeviceGrid&, std::int32_t*, std::size_t, const std::int32_t*) { noCuda (); }

} // namespace detail
} // namespace multigpu
} // namespace pcl
