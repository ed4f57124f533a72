// The distributed normals' and orientation's shared case (test_distributed_search on in-process ranks,
// test_mpi_search on MPI ranks): each rank gives an uneven share of one seeded cloud (a shell, a dense blob,
// far outliers that are components of their own, duplicates, NaN points), and its normals, flips,
// components and the forest must equal those of one process over the whole cloud on the CPU backend
// (selfNormals, orientNormals and orientedNormals of one KnnIndex, themselves checked in test_normals and
// test_orientation), bit for bit.
#pragma once

#include <cmath>
#include <cstring>
#include <sstream>
#include <string>
#include <vector>

#include "distributed_search_cases.h"
#include "pcl/multigpu/distributed_normals.h"
#include "pcl/multigpu/normal_estimation.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/normals/normal_estimation.h"
#include "pcl_multigpu/normals/partitioned_normals.h"
#include "pcl_multigpu/orientation/normal_orientation.h"
#include "pcl_multigpu/orientation/partitioned_orientation.h"

namespace pcl_multigpu_test {

inline std::uint64_t
forestDigest (const std::vector<std::uint64_t>& keys)
{
  std::uint64_t s = 0;
  for (const std::uint64_t k : keys) {
    std::uint64_t x = k + 0x9e3779b97f4a7c15ull;
    x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ull;
    x = (x ^ (x >> 27)) * 0x94d049bb133111ebull;
    s += x ^ (x >> 31);
  }
  return s;
}

/** \brief Run the case on this rank; "" when everything equals the single process's, else the first
 *  mismatch. */
inline std::string
distributedNormalsMismatch (const pcl::multigpu::Communicator::Ptr& comm, const pcl::multigpu::DevicePool::Ptr& pool,
                            const pcl::multigpu::PartitionOptions& options)
{
  namespace mg = pcl::multigpu;
  const XyzCloud::Ptr all = distributedTestCloud (6000, 43);
  std::size_t b, e;
  unevenShare (all->size (), comm->rank (), comm->size (), b, e);
  const std::size_t n = e - b;
  std::vector<float> pts (3 * all->size ());
  for (std::size_t i = 0; i < all->size (); ++i) {
    pts[3 * i] = (*all)[i].x;
    pts[3 * i + 1] = (*all)[i].y;
    pts[3 * i + 2] = (*all)[i].z;
  }
  const float* mine = pts.data () + 3 * b;
  mg::KnnIndex ref (mg::DevicePool::create ("cpu"));
  ref.build (pts.data (), all->size (), 3 * sizeof (float), 16);
  mg::PartitionedKnnIndex index (pool, comm);
  index.setOptions (options);
  index.build (mine, n, 3 * sizeof (float), 16);

  std::ostringstream err;
  auto bits = [] (float f) {
    std::uint32_t u;
    std::memcpy (&u, &f, sizeof u);
    return u;
  };
  auto sameRows = [&] (const std::vector<float>& want, const std::vector<float>& got, const std::string& what) {
    if (got.size () != 4 * n) {
      err << what << ": " << got.size () / 4 << " rows, expected " << n;
      return false;
    }
    for (std::size_t i = 0; i < 4 * n; ++i)
      if (bits (got[i]) != bits (want[4 * b + i])) {
        err << what << ": point " << b + i / 4 << " value " << i % 4 << " is " << got[i] << ", expected " << want[4 * b + i];
        return false;
      }
    return true;
  };
  auto sameOrientation = [&] (const mg::OrientationResult& want, const mg::OrientationResult& got, const std::string& what) {
    if (got.rounds != want.rounds || got.tree_edges != want.tree_edges || got.components != want.components || got.valid != want.valid ||
        got.flipped_count != want.flipped_count) {
      err << what << ": rounds " << got.rounds << " edges " << got.tree_edges << " components " << got.components << " valid " << got.valid
          << " flipped " << got.flipped_count << ", expected " << want.rounds << " " << want.tree_edges << " " << want.components << " "
          << want.valid << " " << want.flipped_count;
      return false;
    }
    for (std::size_t i = 0; i < n; ++i)
      if (got.flipped[i] != want.flipped[b + i] || got.component[i] != want.component[b + i]) {
        err << what << ": point " << b + i << " flip " << int (got.flipped[i]) << " component " << got.component[i] << ", expected "
            << int (want.flipped[b + i]) << " " << want.component[b + i];
        return false;
      }
    std::uint64_t forest[2] = {got.forest.size (), forestDigest (got.forest)};
    comm->allreduceSum (forest, 2);
    if (forest[0] != want.forest.size () || forest[1] != forestDigest (want.forest)) {
      err << what << ": the forest's " << forest[0] << " edges differ from the single process's " << want.forest.size ();
      return false;
    }
    return true;
  };

  const float vp[3] = {0.5f, -20.f, 3.f};
  for (const int k : {3, 16}) {
    for (const float radius : {INFINITY, 0.4f}) {
      const std::string what = "normals k " + std::to_string (k) + " radius " + std::to_string (radius);
      std::vector<float> want, got;
      mg::selfNormals (ref, k, radius, vp, want);
      mg::partitionedSelfNormals (index, mine, 3 * sizeof (float), k, radius, vp, got);
      if (!sameRows (want, got, what)) return err.str ();
    }
  }
  for (const int variant : {0, 1, 2}) {
    mg::OrientationOptions o;
    o.per_point = true;
    o.k = variant == 2 ? 5 : 12;
    o.crease_aware = variant == 1;
    o.use_viewpoint = variant == 2;
    std::copy (vp, vp + 3, o.viewpoint);
    const std::string what = "orientation variant " + std::to_string (variant);
    std::vector<float> want, got;
    mg::selfNormals (ref, 10, INFINITY, vp, want);
    mg::partitionedSelfNormals (index, mine, 3 * sizeof (float), 10, INFINITY, vp, got);
    const mg::OrientationResult rw = mg::orientNormals (ref, pts.data (), want.data (), 4, o);
    const mg::OrientationResult rg = mg::partitionedOrientNormals (index, mine, 3 * sizeof (float), got.data (), 4, o);
    if (!sameRows (want, got, what) || !sameOrientation (rw, rg, what)) return err.str ();
    // Normals and orientation in one call: one search for both where it can (k >= o.k + 1, no radius).
    for (const int k : {20, 6}) {
      const std::string both = what + ", oriented normals k " + std::to_string (k);
      std::vector<float> w2, g2;
      const mg::OrientationResult r2 = mg::orientedNormals (ref, pts.data (), k, INFINITY, vp, w2, o);
      const mg::OrientationResult g2r = mg::partitionedOrientedNormals (index, mine, 3 * sizeof (float), k, INFINITY, vp, g2, o);
      if (!sameRows (w2, g2, both) || !sameOrientation (r2, g2r, both)) return err.str ();
    }
  }
  // The PCL classes: DistributedNormalEstimation on the shares against MultiGpuNormalEstimation on the
  // whole cloud, plain and oriented.
  XyzCloud::Ptr share (new XyzCloud);
  share->assign (all->begin () + static_cast<std::ptrdiff_t> (b), all->begin () + static_cast<std::ptrdiff_t> (e), 1);
  for (const bool orient : {false, true}) {
    pcl::multigpu::MultiGpuNormalEstimation<pcl::PointXYZ, pcl::PointNormal> single;
    single.setDevicePool (mg::DevicePool::create ("cpu"));
    single.setInputCloud (all);
    single.setKSearch (14);
    single.setViewPoint (vp[0], vp[1], vp[2]);
    mg::OrientationOptions o;
    o.k = 9;
    single.setConsistentOrientation (orient, o);
    pcl::PointCloud<pcl::PointNormal> want, got;
    single.compute (want);
    mg::DistributedNormalEstimation<pcl::PointXYZ, pcl::PointNormal> dist (comm, pool);
    dist.setPartitionOptions (options);
    dist.setInputCloud (share);
    dist.setKSearch (14);
    dist.setViewPoint (vp[0], vp[1], vp[2]);
    dist.setConsistentOrientation (orient, o);
    dist.compute (got);
    if (got.size () != n || dist.localOffset () != b) {
      err << "DistributedNormalEstimation: " << got.size () << " normals from offset " << dist.localOffset () << ", expected " << n << " from " << b;
      return err.str ();
    }
    for (std::size_t i = 0; i < n; ++i) {
      const pcl::PointNormal &w = want[b + i], &g = got[i];
      if (bits (w.normal_x) != bits (g.normal_x) || bits (w.normal_y) != bits (g.normal_y) || bits (w.normal_z) != bits (g.normal_z) ||
          bits (w.curvature) != bits (g.curvature)) {
        err << "DistributedNormalEstimation" << (orient ? ", oriented" : "") << ": point " << b + i << " (" << g.normal_x << " " << g.normal_y
            << " " << g.normal_z << " " << g.curvature << "), expected (" << w.normal_x << " " << w.normal_y << " " << w.normal_z << " "
            << w.curvature << ")";
        return err.str ();
      }
    }
    if (orient && (dist.getOrientationResult ().flipped_count != single.getOrientationResult ().flipped_count ||
                   dist.getOrientationResult ().components != single.getOrientationResult ().components)) {
      err << "DistributedNormalEstimation: the orientation's counts differ";
      return err.str ();
    }
  }
  return "";
}

} // namespace pcl_multigpu_test
