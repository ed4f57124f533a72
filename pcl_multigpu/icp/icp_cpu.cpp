// The CPU backend of the ICP sums: OpenMP over blocks, each block summed point by point in order.
#include <algorithm>
#include <vector>

#include "pcl_multigpu/icp/icp_backend.h"

namespace pcl {
namespace multigpu {
namespace detail {

namespace {

void
sumRange (const IcpArgs& a, const Range& r, bool reverse, int sums, int threads, double* out)
{
  const std::size_t units = icpUnits (r.size ());
  const std::size_t blocks = (r.size () + kIcpBlock - 1) / kIcpBlock;
  std::vector<double> per_block (blocks * static_cast<std::size_t> (sums), 0.0);
#pragma omp parallel for schedule(dynamic, 4) num_threads(threads)
  for (std::int64_t b = 0; b < static_cast<std::int64_t> (blocks); ++b) {
    double* acc = per_block.data () + static_cast<std::size_t> (b) * sums;
    double v[kIcpPlaneSums];
    const std::size_t p0 = r.begin + static_cast<std::size_t> (b) * kIcpBlock, p1 = std::min (r.end, p0 + kIcpBlock);
    for (std::size_t p = p0; p < p1; ++p) {
      IcpPair pair;
      if (!(reverse ? icpReverse (a, p, pair) : icpForward (a, p, pair))) continue;
      icpTerms (pair, a.plane, v);
      for (int c = 0; c < sums; ++c) acc[c] += v[c];
    }
  }
  for (std::size_t u = 0; u < units; ++u)
    for (std::size_t b = u * kIcpUnit; b < std::min (blocks, (u + 1) * kIcpUnit); ++b)
      for (int c = 0; c < sums; ++c) out[u * sums + c] += per_block[b * sums + c];
}

} // namespace

void
icpSumsCpu (const DevicePool& pool, std::size_t d, const IcpArgs& a, const Range& fwd, const Range& rev, std::vector<double>& out)
{
  const int sums = a.plane ? kIcpPlaneSums : kIcpPointSums;
  const std::size_t uf = icpUnits (fwd.size ()), ur = icpUnits (rev.size ());
  out.assign ((uf + ur) * static_cast<std::size_t> (sums), 0.0);
  const int threads = pool.cpuThreads (d);
  if (fwd.size ()) sumRange (a, fwd, false, sums, threads, out.data ());
  if (rev.size ()) sumRange (a, rev, true, sums, threads, out.data () + uf * sums);
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
