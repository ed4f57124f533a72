// The benchmarks' seeded synthetic inputs, shared by the programs that time them (bench/smoothing,
// bench/icp, bench/normals) and bench/scaling, which runs the same workloads over several device pools.
#pragma once

#include <pcl/common/transforms.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "bench_common.h"

namespace bench {

/** \brief n points on the unit sphere (area-uniform from hashed uniforms), radial noise: a sum of three
 *  uniforms (mean 0, variance 1: close enough to Gaussian for noise) times `noise`. bench/smoothing's.
 *  Points first .. first + n - 1 of the seeded sequence (a rank's share of one cloud). With sorted_of > 0
 *  the sequence of that many points is sorted by z (point s stratified in the s-th of sorted_of equal
 *  bands of z, so still area-uniform): contiguous shares are then spatial tiles, as in a scan file written
 *  tile by tile. */
inline std::vector<float>
noisySphere (std::size_t n, float noise, std::uint64_t seed, std::uint64_t first = 0, std::uint64_t sorted_of = 0)
{
  std::vector<float> v (3 * n);
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
    const std::uint64_t s = first + static_cast<std::uint64_t> (i);
    const std::size_t o = 3 * static_cast<std::size_t> (i);
    const float z = sorted_of ? static_cast<float> (-1.0 + 2.0 * (static_cast<double> (s) + hashUniform (seed, 4 * s, 0.f, 1.f)) /
                                                          static_cast<double> (sorted_of))
                              : hashUniform (seed, 4 * s, -1.f, 1.f);
    const float phi = hashUniform (seed, 4 * s + 1, 0.f, 6.2831853f);
    const float g = hashUniform (seed, 4 * s + 2, -1.f, 1.f) + hashUniform (seed, 4 * s + 3, -1.f, 1.f) + hashUniform (seed + 1, s, -1.f, 1.f);
    const float r = 1.f + noise * g;
    const float rho = std::sqrt (std::max (0.f, 1.f - z * z));
    v[o] = r * rho * std::cos (phi);
    v[o + 1] = r * rho * std::sin (phi);
    v[o + 2] = r * z;
  }
  return v;
}

/** \brief A sphere of radius 1 with bumps of amplitude 0.05 (r = 1 + 0.05 sin 6x sin 6y sin 6z), radial
 *  noise 0.1%; "outward" is n . p > 0. bench/normals'. */
inline std::vector<float>
bumpySphere (std::size_t n, std::uint64_t seed)
{
  std::vector<float> p (3 * n);
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
    // Uniform direction: z uniform in [-1, 1], angle uniform.
    const float z = hashUniform (seed, 3 * i, -1.f, 1.f), a = hashUniform (seed, 3 * i + 1, 0.f, 6.2831853f);
    const float s = std::sqrt (std::max (0.f, 1.f - z * z));
    const float d[3] = {s * std::cos (a), s * std::sin (a), z};
    const float r = 1.f + 0.05f * std::sin (6 * d[0]) * std::sin (6 * d[1]) * std::sin (6 * d[2]) + hashUniform (seed, 3 * i + 2, -0.001f, 0.001f);
    for (int k = 0; k < 3; ++k) p[3 * i + k] = r * d[k];
  }
  return p;
}

/** \brief bench/icp's relief surface z(x, y). */
inline float
relief (float x, float y)
{
  return 0.08f * std::sin (4.f * x) * std::cos (3.f * y) + 0.05f * std::sin (11.f * x + 2.f * y) + 0.03f * x * y;
}

/** \brief n points of the relief over x in [x0, x1], y in [-1, 1], seeded, noise 0.3 mm. */
inline pcl::PointCloud<pcl::PointXYZ>::Ptr
reliefView (std::size_t n, float x0, float x1, std::uint64_t seed)
{
  pcl::PointCloud<pcl::PointXYZ>::Ptr c (new pcl::PointCloud<pcl::PointXYZ>);
  c->resize (n);
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
    const std::uint64_t s = static_cast<std::uint64_t> (i);
    const float x = hashUniform (seed, 3 * s, x0, x1), y = hashUniform (seed, 3 * s + 1, -1.f, 1.f);
    const float noise = hashUniform (seed, 3 * s + 2, -0.0005f, 0.0005f);
    (*c)[static_cast<std::size_t> (i)] = pcl::PointXYZ (x, y, relief (x, y) + noise);
  }
  return c;
}

/** \brief The pose that moves bench/icp's source onto its target: 2 degrees about (0.2, 1, 0.4), a few mm. */
inline Eigen::Matrix4f
reliefPose ()
{
  Eigen::Matrix4f m = Eigen::Matrix4f::Identity ();
  m.topLeftCorner<3, 3> () = Eigen::AngleAxisf (2.f * 3.14159265f / 180.f, Eigen::Vector3f (0.2f, 1.f, 0.4f).normalized ()).toRotationMatrix ();
  m.block<3, 1> (0, 3) = Eigen::Vector3f (0.01f, -0.005f, 0.004f);
  return m;
}

/** \brief bench/icp's pair: the source a view over [-1, 0.3] moved by reliefPose()^-1, the target a view
 *  over [-0.3, 1]. */
inline void
reliefPair (std::size_t ns, std::size_t nt, pcl::PointCloud<pcl::PointXYZ>::Ptr& src, pcl::PointCloud<pcl::PointXYZ>::Ptr& tgt)
{
  pcl::PointCloud<pcl::PointXYZ>::Ptr a = reliefView (ns, -1.f, 0.3f, 1);
  tgt = reliefView (nt, -0.3f, 1.f, 2);
  src.reset (new pcl::PointCloud<pcl::PointXYZ>);
  pcl::transformPointCloud (*a, *src, Eigen::Matrix4f (reliefPose ().inverse ()));
}

} // namespace bench
