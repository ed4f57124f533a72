// The distributed search's shared case (test_distributed_search on in-process ranks, test_mpi_search on MPI
// ranks): each rank gives an uneven share of one seeded cloud and asks an uneven share of the queries, and
// its rows must equal MultiGpuKdSearch's on the whole cloud (itself checked against pcl::search::KdTree in
// test_kd_search), bit for bit: self kNN, kNN of a subset of another cloud, radius search, max_nn.
#pragma once

#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <cmath>
#include <cstring>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "pcl/multigpu/distributed_search.h"
#include "pcl/multigpu/kd_search.h"

namespace pcl_multigpu_test {

using XyzCloud = pcl::PointCloud<pcl::PointXYZ>;

/** \brief A seeded scan-like cloud: a shell, a dense blob, outliers far out, duplicates, NaN points. */
inline XyzCloud::Ptr
distributedTestCloud (std::size_t n, unsigned seed)
{
  std::mt19937 rng (seed);
  std::normal_distribution<float> g (0.f, 1.f);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  XyzCloud::Ptr c (new XyzCloud);
  c->resize (n);
  for (std::size_t i = 0; i < n; ++i) {
    pcl::PointXYZ& p = (*c)[i];
    if (i % 10 < 6) {
      float v[3] = {g (rng), g (rng), g (rng)};
      const float s = std::sqrt (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
      p.x = 3.f * v[0] / s;
      p.y = 3.f * v[1] / s;
      p.z = 3.f * v[2] / s;
    } else if (i % 10 < 9) {
      p.x = 1.f + 0.1f * g (rng);
      p.y = 0.1f * g (rng);
      p.z = -0.5f + 0.1f * g (rng);
    } else if (i >= 50 && i % 20 == 19) {
      p = (*c)[i / 3]; // a duplicate
    } else {
      p.x = 10.f * u (rng);
      p.y = 10.f * u (rng);
      p.z = 10.f * u (rng);
    }
  }
  for (std::size_t i = 3; i < n; i += 501) (*c)[i].z = NAN;
  return c;
}

/** \brief Rank r's share [begin, end) of n: uneven (weight r + 1), the last rank's to the end. */
inline void
unevenShare (std::size_t n, int rank, int ranks, std::size_t& begin, std::size_t& end)
{
  const std::size_t total = static_cast<std::size_t> (ranks) * (ranks + 1) / 2;
  auto cut = [&] (int r) { return n * (static_cast<std::size_t> (r) * (r + 1) / 2) / total; };
  begin = cut (rank);
  end = rank + 1 == ranks ? n : cut (rank + 1);
}

/** \brief Run the case on this rank; "" when every row equals the reference's, else the first mismatch. */
inline std::string
distributedSearchMismatch (const pcl::multigpu::Communicator::Ptr& comm, const pcl::multigpu::DevicePool::Ptr& pool,
                           const pcl::multigpu::PartitionOptions& options)
{
  const XyzCloud::Ptr all = distributedTestCloud (12000, 41);
  const XyzCloud::Ptr other = distributedTestCloud (3000, 42);
  std::size_t b, e, qb, qe;
  unevenShare (all->size (), comm->rank (), comm->size (), b, e);
  unevenShare (other->size (), comm->size () - 1 - comm->rank (), comm->size (), qb, qe);
  XyzCloud::Ptr share (new XyzCloud);
  share->assign (all->begin () + static_cast<std::ptrdiff_t> (b), all->begin () + static_cast<std::ptrdiff_t> (e), 1);
  pcl::Indices q_idx; // this rank's queries: its share of `other`, every other one
  for (std::size_t i = qb; i < qe; i += 2) q_idx.push_back (static_cast<pcl::index_t> (i));

  pcl::multigpu::MultiGpuKdSearch<pcl::PointXYZ> ref;
  ref.setDevicePool (pcl::multigpu::DevicePool::create ("cpu"));
  ref.setInputCloud (all);
  pcl::multigpu::DistributedKdSearch<pcl::PointXYZ> ds (comm, pool);
  ds.setPartitionOptions (options);
  ds.setInputCloud (share, 12);
  std::ostringstream err;
  if (ds.localOffset () != static_cast<pcl::index_t> (b) || ds.globalSize () != all->size ()) {
    err << "offset " << ds.localOffset () << " size " << ds.globalSize () << ", expected " << b << " and " << all->size ();
    return err.str ();
  }
  auto bitsOf = [] (float f) {
    std::uint32_t u;
    std::memcpy (&u, &f, sizeof u);
    return u;
  };
  auto compareRows = [&] (const std::vector<pcl::Indices>& gi, const std::vector<std::vector<float>>& gd, const pcl::multigpu::RadiusResult& want,
                          const char* what) {
    if (gi.size () + 1 != want.offsets.size ()) {
      err << what << ": " << gi.size () << " rows, expected " << want.offsets.size () - 1;
      return false;
    }
    for (std::size_t q = 0; q < gi.size (); ++q) {
      const std::size_t o = static_cast<std::size_t> (want.offsets[q]), c = static_cast<std::size_t> (want.offsets[q + 1]) - o;
      bool ok = gi[q].size () == c && gd[q].size () == c;
      for (std::size_t j = 0; ok && j < c; ++j) ok = gi[q][j] == want.indices[o + j] && bitsOf (gd[q][j]) == bitsOf (want.sqr_distances[o + j]);
      if (!ok) {
        err << what << ": row " << q << " has " << gi[q].size () << " entries, expected " << c;
        return false;
      }
    }
    return true;
  };
  auto knnAsCsr = [] (const pcl::multigpu::KnnResult& r) {
    pcl::multigpu::RadiusResult c;
    c.offsets.assign (r.n_queries + 1, 0);
    for (std::size_t q = 0; q < r.n_queries; ++q) {
      c.offsets[q + 1] = c.offsets[q] + r.counts[q];
      c.indices.insert (c.indices.end (), r.row (q), r.row (q) + r.counts[q]);
      c.sqr_distances.insert (c.sqr_distances.end (), r.distRow (q), r.distRow (q) + r.counts[q]);
    }
    return c;
  };
  std::vector<pcl::Indices> gi;
  std::vector<std::vector<float>> gd;
  pcl::Indices mine;
  for (std::size_t i = b; i < e; ++i) mine.push_back (static_cast<pcl::index_t> (i));
  for (const int k : {1, 12, 30}) {
    pcl::multigpu::KnnResult want;
    ref.nearestKSearchFlat (*all, mine, k, want);
    ds.nearestKSearch (*share, pcl::Indices (), k, gi, gd);
    if (!compareRows (gi, gd, knnAsCsr (want), ("self kNN, k " + std::to_string (k)).c_str ())) return err.str ();
    ref.nearestKSearchFlat (*other, q_idx, k, want);
    ds.nearestKSearch (*other, q_idx, k, gi, gd);
    if (!compareRows (gi, gd, knnAsCsr (want), ("kNN of a subset, k " + std::to_string (k)).c_str ())) return err.str ();
  }
  for (const double radius : {0.05, 0.6}) {
    pcl::multigpu::RadiusResult want;
    ref.radiusSearchFlat (*other, q_idx, radius, want);
    ds.radiusSearch (*other, q_idx, radius, gi, gd);
    if (!compareRows (gi, gd, want, ("radius " + std::to_string (radius)).c_str ())) return err.str ();
    ref.radiusSearchFlat (*other, q_idx, radius, want, 5);
    ds.radiusSearch (*other, q_idx, radius, gi, gd, 5);
    if (!compareRows (gi, gd, want, ("radius " + std::to_string (radius) + ", max_nn 5").c_str ())) return err.str ();
  }
  return "";
}

} // namespace pcl_multigpu_test
