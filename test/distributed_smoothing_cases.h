// The smoothing over ranks' shared case (test_distributed_search on in-process ranks, test_mpi_search on
// MPI ranks): each rank gives an uneven share of one seeded cloud (a shell, a dense blob, far outliers,
// duplicates, NaN points; once moved far from the origin), and its smoothed points, rows, edge count and
// mean edge length must equal those of one TaubinSmoother over the whole cloud on one CPU device (itself
// checked in test_smoothing), bit for bit; and the ranks' grid (globalGridParams) must be one KnnIndex's.
// GabrielTaubinFilter with a communicator: each rank's share as the filter of the whole cloud smooths it.
#pragma once

#include <cmath>
#include <cstring>
#include <sstream>
#include <string>
#include <vector>

#include "distributed_search_cases.h"
#include "pcl/multigpu/gabriel_taubin_filter.h"
#include "pcl_multigpu/grid/partition.h"
#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/smoothing/partitioned_smoother.h"
#include "pcl_multigpu/smoothing/taubin_smoother.h"

namespace pcl_multigpu_test {

/** \brief Run the case on this rank; "" when everything equals the single process's, else the first
 *  mismatch. */
inline std::string
distributedSmoothingMismatch (const pcl::multigpu::Communicator::Ptr& comm, const pcl::multigpu::DevicePool::Ptr& pool,
                              const pcl::multigpu::PartitionOptions& options)
{
  namespace mg = pcl::multigpu;
  std::ostringstream err;
  auto bits = [] (float f) {
    std::uint32_t u;
    std::memcpy (&u, &f, sizeof u);
    return u;
  };
  for (const bool far : {false, true}) {
    const XyzCloud::Ptr all = distributedTestCloud (5000, 44);
    std::vector<float> pts (3 * all->size ());
    for (std::size_t i = 0; i < all->size (); ++i) {
      pts[3 * i] = (*all)[i].x + (far ? 3.0e4f : 0.f);
      pts[3 * i + 1] = (*all)[i].y - (far ? 1.5e4f : 0.f);
      pts[3 * i + 2] = (*all)[i].z + (far ? 7.0e3f : 0.f);
    }
    const std::size_t N = all->size ();
    std::size_t b, e;
    unevenShare (N, comm->rank (), comm->size (), b, e);
    const std::size_t n = e - b;
    const float* mine = pts.data () + 3 * b;
    const std::string where = far ? "far from the origin: " : "";

    // The grid the ranks compute is one KnnIndex's over the whole cloud.
    for (const int hint : {4, 11, 33}) {
      mg::KnnIndex ref (mg::DevicePool::create ("cpu"));
      ref.build (pts.data (), N, 3 * sizeof (float), hint);
      const mg::GridParams got = mg::globalGridParams (mine, n, 3 * sizeof (float), mg::defaultPointsPerCell (hint), *comm);
      const mg::GridParams& want = ref.gridParams ();
      if (bits (got.h) != bits (want.h) || got.dims[0] != want.dims[0] || got.dims[1] != want.dims[1] || got.dims[2] != want.dims[2] ||
          bits (got.lo[0]) != bits (want.lo[0]) || got.n_valid != want.n_valid) {
        err << where << "globalGridParams (hint " << hint << "): cell " << got.h << " dims " << got.dims[0] << "x" << got.dims[1] << "x"
            << got.dims[2] << ", KnnIndex's " << want.h << " " << want.dims[0] << "x" << want.dims[1] << "x" << want.dims[2];
        return err.str ();
      }
    }

    mg::PartitionedKnnIndex index (pool, comm);
    index.setOptions (options);
    index.build (mine, n, 3 * sizeof (float), 11);
    struct Run
    {
      int k;
      float alpha;
      double sigma;
      int iterations;
    };
    for (const Run run : {Run{10, 0.65f, 0.0, 4}, Run{6, 1.0f, INFINITY, 3}, Run{16, 0.3f, 0.05, 2}, Run{1, 0.65f, 0.0, 2}}) {
      std::ostringstream what;
      what << where << "k " << run.k << " alpha " << run.alpha << " sigma " << run.sigma;
      mg::TaubinSmoother single (mg::DevicePool::create ("cpu"));
      single.build (pts.data (), N, 3 * sizeof (float), run.k, run.alpha);
      mg::PartitionedSmoother dist (index);
      dist.build (mine, 3 * sizeof (float), run.k, run.alpha);
      if (dist.edges () != single.edges () || dist.meanEdgeLength () != single.meanEdgeLength ()) {
        err << what.str () << ": " << dist.edges () << " edges, mean " << dist.meanEdgeLength () << "; one process: " << single.edges () << ", "
            << single.meanEdgeLength ();
        return err.str ();
      }
      // The rows in the passes' order.
      std::vector<std::int64_t> so, go, gn;
      std::vector<std::int32_t> sn;
      single.graph (so, sn);
      dist.graph (go, gn);
      for (std::size_t q = 0; q < n; ++q) {
        const std::int64_t w0 = so[b + q], w1 = so[b + q + 1];
        bool same = w1 - w0 == go[q + 1] - go[q];
        for (std::int64_t j = 0; same && j < w1 - w0; ++j) same = sn[static_cast<std::size_t> (w0 + j)] == gn[static_cast<std::size_t> (go[q] + j)];
        if (!same) {
          err << what.str () << ": the row of point " << b + q << " differs from one process's (" << go[q + 1] - go[q] << " entries, expected "
              << w1 - w0 << ")";
          return err.str ();
        }
      }
      // Two calls of smooth(), as a user iterates; then reset() and again.
      for (int round = 0; round < 3; ++round) {
        if (round == 2) {
          single.reset ();
          dist.reset ();
        }
        single.smooth (run.iterations, 0.5f, -0.53f, run.sigma);
        dist.smooth (run.iterations, 0.5f, -0.53f, run.sigma);
        std::vector<float> want (pts), got (mine, mine + 3 * n);
        single.result (want.data (), 3 * sizeof (float));
        dist.result (got.data (), 3 * sizeof (float));
        for (std::size_t i = 0; i < 3 * n; ++i)
          if (bits (got[i]) != bits (want[3 * b + i])) {
            err << what.str () << ", round " << round << ": point " << b + i / 3 << " coordinate " << i % 3 << " is " << got[i] << ", expected "
                << want[3 * b + i];
            return err.str ();
          }
      }
    }
  }
  // The PCL filter with a communicator on the shares against the filter of the whole cloud, with indices.
  const XyzCloud::Ptr all = distributedTestCloud (4000, 45);
  std::size_t b, e;
  unevenShare (all->size (), comm->rank (), comm->size (), b, e);
  XyzCloud::Ptr share (new XyzCloud);
  share->assign (all->begin () + static_cast<std::ptrdiff_t> (b), all->begin () + static_cast<std::ptrdiff_t> (e), 1);
  pcl::multigpu::GabrielTaubinFilter<pcl::PointXYZ> single, dist;
  single.setDevicePool (mg::DevicePool::create ("cpu"));
  dist.setDevicePool (pool);
  dist.setCommunicator (comm);
  dist.setPartitionOptions (options);
  for (auto* f : {&single, &dist}) {
    f->setKSearch (12);
    f->setIterations (3);
  }
  single.setInputCloud (all);
  dist.setInputCloud (share);
  XyzCloud want, got;
  single.filter (want);
  dist.filter (got);
  if (got.size () != share->size () || dist.getEdges () != single.getEdges () || dist.getSigmaUsed () != single.getSigmaUsed ()) {
    err << "GabrielTaubinFilter across ranks: " << got.size () << " points, " << dist.getEdges () << " edges, sigma " << dist.getSigmaUsed ()
        << "; one process: " << share->size () << ", " << single.getEdges () << ", " << single.getSigmaUsed ();
    return err.str ();
  }
  for (std::size_t i = 0; i < got.size (); ++i) {
    const pcl::PointXYZ &w = want[b + i], &g = got[i];
    if (bits (w.x) != bits (g.x) || bits (w.y) != bits (g.y) || bits (w.z) != bits (g.z)) {
      err << "GabrielTaubinFilter across ranks: point " << b + i << " (" << g.x << " " << g.y << " " << g.z << "), expected (" << w.x << " " << w.y
          << " " << w.z << ")";
      return err.str ();
    }
  }
  // With indices: each rank's indexed points (every third of its share) are its share of the cloud, the
  // others pass through; against one process's filter of those points alone.
  pcl::IndicesPtr idx (new pcl::Indices);
  for (std::size_t i = 0; i < share->size (); i += 3) idx->push_back (static_cast<int> (i));
  XyzCloud::Ptr picked_all (new XyzCloud); // every rank's picked points, rank after rank
  std::size_t before = 0;                   // this rank's first in picked_all
  for (int r = 0; r < comm->size (); ++r) {
    std::size_t rb, re;
    unevenShare (all->size (), r, comm->size (), rb, re);
    if (r == comm->rank ()) before = picked_all->size ();
    for (std::size_t i = rb; i < re; i += 3) picked_all->push_back ((*all)[i]);
  }
  single.setInputCloud (picked_all);
  dist.setIndices (idx);
  XyzCloud want_i, got_i;
  single.filter (want_i);
  dist.filter (got_i);
  for (std::size_t i = 0; i < got_i.size (); ++i) {
    const pcl::PointXYZ& g = got_i[i];
    const pcl::PointXYZ& w = i % 3 == 0 ? want_i[before + i / 3] : (*share)[i];
    if (bits (w.x) != bits (g.x) || bits (w.y) != bits (g.y) || bits (w.z) != bits (g.z)) {
      err << "GabrielTaubinFilter across ranks with indices: share point " << i << " (" << g.x << " " << g.y << " " << g.z << "), expected ("
          << w.x << " " << w.y << " " << w.z << ")";
      return err.str ();
    }
  }
  return "";
}

} // namespace pcl_multigpu_test
