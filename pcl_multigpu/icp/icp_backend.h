/** \file icp_backend.h
 *  \brief Internal: one ICP iteration's sums on one logical device. */
#pragma once

#include <cstddef>
#include <vector>

#include "pcl_multigpu/icp/icp_kernel.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief Sums of the forward correspondences of the source points at sorted positions [fwd.begin,
 *  fwd.end) and (bidirectional) the reverse ones of the target points [rev.begin, rev.end); both ranges
 *  start on a unit boundary (kIcpBlock * kIcpUnit points). out receives, per unit of fwd then per unit of
 *  rev, `sums` doubles (kIcpPointSums or kIcpPlaneSums), each unit summed in a fixed order. Runs on logical
 *  device d's thread. */
void icpSumsCpu (const DevicePool& pool, std::size_t d, const IcpArgs& a, const Range& fwd, const Range& rev, std::vector<double>& out);
/** \brief The same on CUDA (InvalidArgument in a CPU-only build); scratch is this device's, kept between
 *  iterations (grown when needed, never freed in the loop). */
void icpSumsCuda (const DevicePool& pool, std::size_t d, const IcpArgs& a, const Range& fwd, const Range& rev, std::vector<double>& out,
                  DeviceBuffer<double>& scratch);

/** \brief Units of kIcpBlock * kIcpUnit points covering n points. */
inline std::size_t
icpUnits (std::size_t n)
{
  const std::size_t u = kIcpBlock * kIcpUnit;
  return (n + u - 1) / u;
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
