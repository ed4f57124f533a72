/** \file synthetic_scan.h
 *  \brief The examples' built-in input: a seeded noisy surface, generated in code (no data file). */
#pragma once

#include <cmath>
#include <random>

#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

namespace pcl_multigpu_examples {

/** \brief The scan's true surface: z = scanHeight(x, y). */
inline double
scanHeight (double x, double y, double* dx = nullptr, double* dy = nullptr)
{
  const double e = 0.3 * std::exp (-10.0 * (x * x + y * y));
  if (dx) *dx = 0.45 * std::cos (3.0 * x) * std::cos (4.0 * y) - 20.0 * x * e;
  if (dy) *dy = -0.6 * std::sin (3.0 * x) * std::sin (4.0 * y) - 20.0 * y * e;
  return 0.15 * std::sin (3.0 * x) * std::cos (4.0 * y) + e;
}

/** \brief Distance of q to the true surface (closest point of the height field by Gauss-Newton). */
inline double
scanDistance (const float* q)
{
  double u = q[0], v = q[1];
  for (int it = 0; it < 30; ++it) {
    double hu, hv;
    const double h = scanHeight (u, v, &hu, &hv);
    const double r0 = u - q[0], r1 = v - q[1], r2 = h - q[2];
    const double gu = r0 + r2 * hu, gv = r1 + r2 * hv;
    const double a = 1 + hu * hu, b = hu * hv, c = 1 + hv * hv, det = a * c - b * b;
    const double du = (c * gu - b * gv) / det, dv = (a * gv - b * gu) / det;
    u -= du;
    v -= dv;
    if (std::abs (du) + std::abs (dv) < 1e-12) break;
  }
  const double h = scanHeight (u, v);
  return std::sqrt ((q[0] - u) * (q[0] - u) + (q[1] - v) * (q[1] - v) + (q[2] - h) * (q[2] - h));
}

/** \brief n points of a wavy sheet with a bump over [-1,1] x [-0.6,0.6], unevenly shaped, Gaussian noise of
 *  the given standard deviation on each coordinate (default 0.2% of the size). */
inline pcl::PointCloud<pcl::PointXYZ>::Ptr
syntheticScan (std::size_t n, unsigned seed, float noise_sigma = 0.002f)
{
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  cloud->resize (n);
  std::mt19937 rng (seed);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  std::normal_distribution<float> noise (0.f, noise_sigma);
  for (auto& p : *cloud) {
    const float x = u (rng), y = 0.6f * u (rng);
    const float z = static_cast<float> (scanHeight (x, y));
    p = pcl::PointXYZ (x + noise (rng), y + noise (rng), z + noise (rng));
  }
  return cloud;
}

} // namespace pcl_multigpu_examples
