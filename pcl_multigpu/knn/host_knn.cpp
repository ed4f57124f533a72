#include "pcl_multigpu/knn/host_knn.h"

#include <algorithm>

#include "pcl_multigpu/knn/knn_kernel.h"

namespace pcl {
namespace multigpu {

int
hostKnn (const HostGrid& grid, float x, float y, float z, int k, float cap2, std::uint64_t* scratch, std::int32_t* idx, float* d2)
{
  const int kk = std::min<int> (k, static_cast<int> (grid.validSize ()));
  KnnList list{scratch, kk, 0};
  knnSearch (grid.view (), x, y, z, cap2, list);
  list.write (idx, d2);
  return list.count;
}

std::size_t
hostRadius (const HostGrid& grid, float x, float y, float z, float r, std::vector<std::int32_t>& idx, std::vector<float>& d2)
{
  const GridView g = grid.view ();
  const std::size_t n = radiusCount (g, x, y, z, r);
  const std::size_t at = idx.size ();
  idx.resize (at + n);
  d2.resize (at + n);
  radiusFill (g, x, y, z, r, idx.data () + at, d2.data () + at);
  return n;
}

} // namespace multigpu
} // namespace pcl
