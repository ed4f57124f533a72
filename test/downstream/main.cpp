// Uses the installed engine through the PCL adapter target: kNN of a small PCL cloud.
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <cstdio>

#include "pcl_multigpu/knn/knn_index.h"

int
main ()
{
  pcl::PointCloud<pcl::PointXYZ> cloud;
  for (int i = 0; i < 1000; ++i) cloud.push_back (pcl::PointXYZ (static_cast<float> (i), 0.f, 0.f)); // exact distances
  pcl::multigpu::KnnIndex index (pcl::multigpu::DevicePool::create ("cpu"));
  index.build (reinterpret_cast<const float*> (cloud.data ()), cloud.size (), sizeof (pcl::PointXYZ));
  pcl::multigpu::KnnResult r;
  index.selfKnn (3, r);
  // Point 500's neighbours: itself, then 499 and 501 (equal distances, smaller index first).
  const bool ok = r.row (500)[0] == 500 && r.row (500)[1] == 499 && r.row (500)[2] == 501;
  std::printf ("downstream: %s\n", ok ? "ok" : "WRONG");
  return ok ? 0 : 1;
}
