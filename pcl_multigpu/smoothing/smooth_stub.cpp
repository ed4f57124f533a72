// A CPU-only build has no CUDA smoothing backend.
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/smoothing/gabriel_rows.h"
#include "pcl_multigpu/smoothing/smooth_backend.h"

namespace pcl {
namespace multigpu {
namespace detail {

std::unique_ptr<SmoothDevice>
makeCudaSmoothDevice (const DevicePool&, std::size_t, SmoothRowLayout, SmoothArithmetic)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

ExactFloatSum
gabrielRowsCuda (DeviceGrid&, std::size_t, std::size_t, int, float, std::size_t, GabrielKernel, DeviceBuffer<std::int64_t>&,
                 DeviceBuffer<std::int32_t>&)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

void
exportPointsCuda (DeviceGrid&, const float*, std::size_t, std::size_t, const std::uint32_t*, std::size_t, SmoothPoint*)
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}

bool
smoothPeerCopy (const DevicePool& pool, std::size_t a, std::size_t b)
{
  return !pool.device (a).isCuda () && !pool.device (b).isCuda ();
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
