// bench/pcl_consumers: stock PCL consumers, unchanged, with pcl::search::KdTree and with MultiGpuKdSearch,
// in the same process, on the same points, all threads; prints the ratios.
//
//   pcl_consumers [--devices SPEC] [--sizes 1000000,4000000] [--k 40] [--repeat R] [--data DIR]
//
// NormalEstimationOMP (k neighbours) on a seeded synthetic scan (bench_common.h's hash: a wavy sheet with
// 0.2% noise) of each size; EuclideanClusterExtraction on ../shared/data/pcl/table_scene_mug_stereo_textured.pcd
// when the data set is present.
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <pcl/features/normal_3d_omp.h>
#include <pcl/filters/filter.h>
#include <pcl/io/pcd_io.h>
#include <pcl/search/kdtree.h>
#include <pcl/segmentation/extract_clusters.h>
#include <sstream>

#include "bench_common.h"
#include "pcl/multigpu/kd_search.h"

using Cloud = pcl::PointCloud<pcl::PointXYZ>;
namespace mg = pcl::multigpu;

namespace {

Cloud::Ptr
sheet (std::size_t n, std::uint64_t seed)
{
  Cloud::Ptr c (new Cloud);
  c->resize (n);
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
    const float x = bench::hashUniform (seed, 4 * i, -1.f, 1.f), y = bench::hashUniform (seed, 4 * i + 1, -1.f, 1.f);
    const float z = 0.15f * std::sin (3.f * x) * std::cos (4.f * y) + bench::hashUniform (seed, 4 * i + 2, -0.002f, 0.002f);
    (*c)[static_cast<std::size_t> (i)] = pcl::PointXYZ (x, y, z);
  }
  return c;
}

/** \brief End-to-end NormalEstimationOMP time, split into the index build (setInputCloud), the first
 *  search call (for MultiGpuKdSearch: the whole cloud's batched query) and the rest of compute(). */
struct Phases
{
  double build = 0, first = 0, loop = 0;
  mg::KnnTimings engine; ///< MultiGpuKdSearch's batched first call, as the engine timed it
  double total () const { return build + first + loop; }
};

Phases
normals (const Cloud::Ptr& cloud, const pcl::search::Search<pcl::PointXYZ>::Ptr& tree, int k)
{
  pcl::NormalEstimationOMP<pcl::PointXYZ, pcl::Normal> ne (omp_get_max_threads ());
  pcl::PointCloud<pcl::Normal> out;
  Phases p;
  double t = omp_get_wtime ();
  tree->setInputCloud (cloud); // what compute() would do first (Feature::initCompute)
  p.build = 1e3 * (omp_get_wtime () - t);
  t = omp_get_wtime ();
  pcl::Indices nn;
  std::vector<float> d2;
  tree->nearestKSearch (*cloud, 0, k, nn, d2);
  p.first = 1e3 * (omp_get_wtime () - t);
  if (auto* m = dynamic_cast<mg::MultiGpuKdSearch<pcl::PointXYZ>*> (tree.get ())) p.engine = m->engineTimings ();
  t = omp_get_wtime ();
  ne.setInputCloud (cloud);
  ne.setSearchMethod (tree); // same cloud: initCompute does not index it again
  ne.setKSearch (k);
  ne.compute (out);
  p.loop = 1e3 * (omp_get_wtime () - t);
  return p;
}

double
clusters (const Cloud::Ptr& cloud, const pcl::search::Search<pcl::PointXYZ>::Ptr& tree, std::size_t& n_clusters)
{
  std::vector<pcl::PointIndices> out;
  const double t0 = omp_get_wtime ();
  pcl::EuclideanClusterExtraction<pcl::PointXYZ> ec;
  ec.setClusterTolerance (0.01);
  ec.setMinClusterSize (50);
  ec.setInputCloud (cloud);
  ec.setSearchMethod (tree);
  ec.extract (out);
  n_clusters = out.size ();
  return 1e3 * (omp_get_wtime () - t0);
}

} // namespace

int
main (int argc, char** argv)
{
  const std::string spec = bench::arg (argc, argv, "--devices", "");
  mg::DevicePool::Ptr pool = spec.empty () ? mg::defaultDevicePool () : mg::DevicePool::create (spec);
  const int k = std::stoi (bench::arg (argc, argv, "--k", "40"));
  const int repeat = std::stoi (bench::arg (argc, argv, "--repeat", "3"));
  const std::string data = bench::arg (argc, argv, "--data", "../shared/data");
  std::vector<std::size_t> sizes;
  std::stringstream ss (bench::arg (argc, argv, "--sizes", "1000000,4000000"));
  for (std::string s; std::getline (ss, s, ',');) sizes.push_back (std::stoull (s));
  std::printf ("pcl_multigpu bench/pcl_consumers: devices %s, %d host threads, k=%d, median of %d after a warm-up\n",
               pool->describe ().c_str (), omp_get_max_threads (), k, repeat);
  auto make_mg = [&] {
    auto s = std::make_shared<mg::MultiGpuKdSearch<pcl::PointXYZ>> ();
    s->setDevicePool (pool);
    return s;
  };
  auto make_flann = [] { return std::make_shared<pcl::search::KdTree<pcl::PointXYZ>> (); };

  std::printf ("\n%-34s %12s %12s %9s\n", "workload", "kdtree_ms", "multigpu_ms", "speedup");
  for (std::size_t n : sizes) {
    const Cloud::Ptr cloud = sheet (n, 2024);
    std::vector<Phases> a, b;
    for (int r = 0; r <= repeat; ++r) {
      const Phases tf = normals (cloud, make_flann (), k), tm = normals (cloud, make_mg (), k);
      if (r) {
        a.push_back (tf);
        b.push_back (tm);
      }
    }
    // The run whose total is the median, with its phases.
    auto med = [] (std::vector<Phases> v) {
      std::sort (v.begin (), v.end (), [] (const Phases& x, const Phases& y) { return x.total () < y.total (); });
      return v[v.size () / 2];
    };
    const Phases ma = med (a), mb = med (b);
    std::printf ("NormalEstimationOMP %5.1fM k=%-3d     %12.1f %12.1f %8.2fx\n", n / 1e6, k, ma.total (), mb.total (),
                 ma.total () / mb.total ());
    std::printf ("  phases ms (index build / first call / rest of compute): kdtree %.1f / %.1f / %.1f, multigpu %.1f / %.1f / %.1f\n",
                 ma.build, ma.first, ma.loop, mb.build, mb.first, mb.loop);
    std::printf ("  multigpu first call in the engine: upload %.1f, search %.1f, download %.1f ms\n", mb.engine.upload_ms,
                 mb.engine.search_ms, mb.engine.download_ms);
    std::fflush (stdout);
  }
  const std::string scan = data + "/pcl/table_scene_mug_stereo_textured.pcd";
  Cloud::Ptr raw (new Cloud), cloud (new Cloud);
  if (std::ifstream (scan).good () && pcl::io::loadPCDFile (scan, *raw) == 0) {
    pcl::Indices keep;
    pcl::removeNaNFromPointCloud (*raw, *cloud, keep);
    std::vector<double> a, b;
    std::size_t na = 0, nb = 0;
    for (int r = 0; r <= repeat; ++r) {
      const double tf = clusters (cloud, make_flann (), na), tm = clusters (cloud, make_mg (), nb);
      if (r) {
        a.push_back (tf);
        b.push_back (tm);
      }
    }
    const double ma = bench::median (a), mb = bench::median (b);
    std::printf ("EuclideanClusters table_scene %zuk   %12.1f %12.1f %8.2fx   (%zu / %zu clusters)\n", cloud->size () / 1000, ma, mb,
                 ma / mb, na, nb);
  } else {
    std::printf ("EuclideanClusters: %s not found, skipped\n", scan.c_str ());
  }
  return 0;
}
