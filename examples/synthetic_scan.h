/** \file synthetic_scan.h
 *  \brief The examples' built-in input: a seeded noisy surface, generated in code (no data file). */
#pragma once

#include <cmath>
#include <random>

#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

namespace pcl_multigpu_examples {

/** \brief n points of a wavy sheet with a bump over [-1,1] x [-0.6,0.6], unevenly shaped, 0.2% noise. */
inline pcl::PointCloud<pcl::PointXYZ>::Ptr
syntheticScan (std::size_t n, unsigned seed)
{
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  cloud->resize (n);
  std::mt19937 rng (seed);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  std::normal_distribution<float> noise (0.f, 0.002f);
  for (auto& p : *cloud) {
    const float x = u (rng), y = 0.6f * u (rng);
    const float z = 0.15f * std::sin (3.f * x) * std::cos (4.f * y) + 0.3f * std::exp (-10.f * (x * x + y * y));
    p = pcl::PointXYZ (x + noise (rng), y + noise (rng), z + noise (rng));
  }
  return cloud;
}

} // namespace pcl_multigpu_examples
