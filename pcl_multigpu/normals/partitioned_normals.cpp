#include "pcl_multigpu/normals/partitioned_normals.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>

#include "pcl_multigpu/normals/normal_kernel.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/ghost_exchange.h"

namespace pcl {
namespace multigpu {

namespace detail {

HostVector<float>
packedPoints (const float* xyz, std::size_t n, std::size_t stride_bytes)
{
  HostVector<float> p (3 * n);
  const char* base = reinterpret_cast<const char*> (xyz);
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i)
    std::memcpy (&p[3 * static_cast<std::size_t> (i)], base + static_cast<std::size_t> (i) * stride_bytes, 3 * sizeof (float));
  return p;
}

} // namespace detail

void
partitionedNormalsFromRows (PartitionedKnnIndex& index, const float* xyz, std::size_t stride_bytes, const PartitionedKnnResult& rows, int k,
                            const float viewpoint[3], std::vector<float>& out)
{
  Communicator& comm = *index.communicator ();
  const std::size_t n = index.localSize ();
  const bool bad = rows.n_queries != n || k < 1 || (n > 0 && (!xyz || stride_bytes < 3 * sizeof (float)));
  if (comm.anyRank (bad))
    throw InvalidArgument ("pcl_multigpu: partitionedSelfNormals: a rank's rows, points or k do not match its share of the index");
  const HostVector<float> local = detail::packedPoints (xyz, n, stride_bytes);
  GhostExchange ghosts (comm, n, rows.indices.data (), rows.indices.size ());
  HostVector<float> remote (3 * ghosts.ghostCount ());
  ghosts.exchange (local.data (), 3 * sizeof (float), remote.data ());
  const float origin[3] = {0.f, 0.f, 0.f};
  const float* vp = viewpoint ? viewpoint : origin;
  const std::int64_t lo = static_cast<std::int64_t> (index.localOffset ()), hi = lo + static_cast<std::int64_t> (n);
  const int width = std::min (k, rows.k);
  detail::growForWrite (out, 4 * n); // every row written below
#pragma omp parallel for schedule(dynamic, 4096)
  for (std::int64_t qi = 0; qi < static_cast<std::int64_t> (n); ++qi) {
    const std::size_t q = static_cast<std::size_t> (qi);
    const float* qp = &local[3 * q];
    CovarianceSums s;
    const std::int64_t* row = rows.row (q);
    const int count = std::min (rows.counts[q], width);
    for (int j = 0; j < count; ++j) {
      const std::int64_t g = row[j];
      const float* p = g >= lo && g < hi ? &local[3 * static_cast<std::size_t> (g - lo)]
                                         : &remote[3 * static_cast<std::size_t> (ghosts.node (g) - static_cast<std::int64_t> (n))];
      s.add (static_cast<double> (p[0]) - qp[0], static_cast<double> (p[1]) - qp[1], static_cast<double> (p[2]) - qp[2]);
    }
    normalFromSums (s, qp, vp, &out[4 * q]);
  }
}

void
partitionedSelfNormals (PartitionedKnnIndex& index, const float* xyz, std::size_t stride_bytes, int k, float radius, const float viewpoint[3],
                        std::vector<float>& out)
{
  Communicator& comm = *index.communicator ();
  if (comm.anyRank (k < 1))
    throw InvalidArgument ("pcl_multigpu: partitionedSelfNormals needs k >= 1 (every point within a radius alone is accumulated in the "
                           "grid's order, which partitions do not keep)");
  PartitionedKnnResult rows;
  index.selfKnn (k, rows, radius);
  partitionedNormalsFromRows (index, xyz, stride_bytes, rows, k, viewpoint, out);
}

} // namespace multigpu
} // namespace pcl
