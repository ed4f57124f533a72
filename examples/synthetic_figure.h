/** \file synthetic_figure.h
 *  \brief A built-in articulated figure for the segmentation demo and tests: a torso (ellipsoid), a head
 *  (sphere), two arms and two legs (capsules), their union's surface sampled about uniformly by area
 *  (seeded), each sample labelled by the primitive it lies on: 0 torso, 1 head, 2-3 arms, 4-5 legs. */
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <random>
#include <vector>

#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

namespace pcl_multigpu_examples {

struct FigurePart
{
  int kind;      ///< 0 ellipsoid, 1 capsule
  float c[3];    ///< ellipsoid centre, or capsule start
  float r[3];    ///< ellipsoid radii, or capsule end
  float radius;  ///< capsule radius
};

inline std::vector<FigurePart>
figureParts ()
{
  return {
      {0, {0.f, 0.f, 0.f}, {0.5f, 0.3f, 0.8f}, 0.f},            // torso
      {0, {0.f, 0.f, 1.12f}, {0.3f, 0.3f, 0.3f}, 0.f},          // head
      {1, {0.35f, 0.f, 0.45f}, {1.5f, 0.f, 0.05f}, 0.12f},      // arms
      {1, {-0.35f, 0.f, 0.45f}, {-1.5f, 0.f, 0.05f}, 0.12f},
      {1, {0.22f, 0.f, -0.55f}, {0.32f, 0.f, -1.9f}, 0.14f},    // legs
      {1, {-0.22f, 0.f, -0.55f}, {-0.32f, 0.f, -1.9f}, 0.14f},
  };
}

/** \brief Whether p lies strictly inside part f. */
inline bool
insideFigurePart (const FigurePart& f, const float p[3])
{
  if (f.kind == 0) {
    float s = 0.f;
    for (int a = 0; a < 3; ++a) s += (p[a] - f.c[a]) * (p[a] - f.c[a]) / (f.r[a] * f.r[a]);
    return s < 0.999f;
  }
  float d[3], w[3], dd = 0.f, t = 0.f;
  for (int a = 0; a < 3; ++a) {
    d[a] = f.r[a] - f.c[a];
    w[a] = p[a] - f.c[a];
    dd += d[a] * d[a];
    t += w[a] * d[a];
  }
  t = std::max (0.f, std::min (1.f, t / dd));
  float e = 0.f;
  for (int a = 0; a < 3; ++a) e += (w[a] - t * d[a]) * (w[a] - t * d[a]);
  return e < f.radius * f.radius * 0.998f;
}

/** \brief About n points on the figure's surface (seeded); labels[i]: the primitive of point i. */
inline pcl::PointCloud<pcl::PointXYZ>::Ptr
syntheticFigure (std::size_t n, std::uint32_t seed, std::vector<std::int32_t>& labels)
{
  const std::vector<FigurePart> parts = figureParts ();
  // Areas: a capsule's exactly, an ellipsoid's by Knud Thomsen's formula (within about 1%).
  std::vector<double> area (parts.size ());
  double total = 0.0;
  for (std::size_t i = 0; i < parts.size (); ++i) {
    const FigurePart& f = parts[i];
    if (f.kind == 0) {
      const double p = 1.6075, a = f.r[0], b = f.r[1], c = f.r[2];
      area[i] = 4 * M_PI * std::pow ((std::pow (a * b, p) + std::pow (a * c, p) + std::pow (b * c, p)) / 3.0, 1.0 / p);
    } else {
      const double L = std::sqrt ((f.r[0] - f.c[0]) * (f.r[0] - f.c[0]) + (f.r[1] - f.c[1]) * (f.r[1] - f.c[1]) + (f.r[2] - f.c[2]) * (f.r[2] - f.c[2]));
      area[i] = 2 * M_PI * f.radius * L + 4 * M_PI * f.radius * f.radius;
    }
    total += area[i];
  }
  std::mt19937 rng (seed);
  std::normal_distribution<float> g (0.f, 1.f);
  std::uniform_real_distribution<float> u (0.f, 1.f);
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  labels.clear ();
  auto unit = [&] (float v[3]) {
    float l = 0.f;
    do {
      for (int a = 0; a < 3; ++a) v[a] = g (rng);
      l = std::sqrt (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    } while (l < 1e-6f);
    for (int a = 0; a < 3; ++a) v[a] /= l;
  };
  for (std::size_t i = 0; i < parts.size (); ++i) {
    const FigurePart& f = parts[i];
    const std::size_t want = static_cast<std::size_t> (std::llround (static_cast<double> (n) * area[i] / total));
    for (std::size_t s = 0; s < want; ++s) {
      float p[3], v[3];
      unit (v);
      if (f.kind == 0) {
        // Area-uniform on the ellipsoid: a sphere direction scaled, kept with probability proportional to
        // the area element there.
        const float a = f.r[0], b = f.r[1], c = f.r[2];
        const float el = std::sqrt (b * c * v[0] * b * c * v[0] + a * c * v[1] * a * c * v[1] + a * b * v[2] * a * b * v[2]);
        const float mx = std::max ({b * c, a * c, a * b});
        if (u (rng) * mx > el) {
          --s;
          continue;
        }
        for (int k = 0; k < 3; ++k) p[k] = f.c[k] + f.r[k] * v[k];
      } else {
        float d[3], L = 0.f;
        for (int k = 0; k < 3; ++k) {
          d[k] = f.r[k] - f.c[k];
          L += d[k] * d[k];
        }
        L = std::sqrt (L);
        for (float& x : d) x /= L;
        const float cyl = 2.f * L / (2.f * L + 4.f * f.radius); // cylinder's share of the area
        if (u (rng) < cyl) {
          const float dv = v[0] * d[0] + v[1] * d[1] + v[2] * d[2];
          float w[3], wl = 0.f;
          for (int k = 0; k < 3; ++k) {
            w[k] = v[k] - dv * d[k];
            wl += w[k] * w[k];
          }
          wl = std::sqrt (wl);
          if (wl < 1e-4f) {
            --s;
            continue;
          }
          const float t = u (rng) * L;
          for (int k = 0; k < 3; ++k) p[k] = f.c[k] + t * d[k] + f.radius * w[k] / wl;
        } else { // a cap: the outward half of the sphere at either end
          const bool far_end = u (rng) < 0.5f;
          const float dv = v[0] * d[0] + v[1] * d[1] + v[2] * d[2];
          const float sgn = (far_end ? dv : -dv) < 0.f ? -1.f : 1.f;
          for (int k = 0; k < 3; ++k) p[k] = (far_end ? f.r[k] : f.c[k]) + sgn * f.radius * v[k];
        }
      }
      bool buried = false;
      for (std::size_t j = 0; j < parts.size () && !buried; ++j)
        if (j != i && insideFigurePart (parts[j], p)) buried = true;
      if (buried) continue;
      cloud->push_back (pcl::PointXYZ (p[0], p[1], p[2]));
      labels.push_back (static_cast<std::int32_t> (i));
    }
  }
  return cloud;
}

} // namespace pcl_multigpu_examples
