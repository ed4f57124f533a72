// Shared helpers of the engine tests: seeded generators, brute force, backend parameters.
#pragma once

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <fstream>
#include <limits>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl_multigpu_test {

using Cloud = std::vector<float>; // packed xyz

inline std::size_t size (const Cloud& c) { return c.size () / 3; }

/** \brief The backends a suite runs over; CUDA ones are skipped (with the reason) when absent. */
inline std::vector<std::string>
backendSpecs ()
{
  return {"cpu", "cpu:3", "cuda:0", "cuda:0x2", "cuda"};
}

/** \brief Make the pool, or skip the test saying why it cannot run here. */
inline pcl::multigpu::DevicePool::Ptr
makePoolOrSkip (const std::string& spec, std::string& skip_reason)
{
  if (spec.rfind ("cuda", 0) == 0) {
    if (!pcl::multigpu::builtWithCuda ()) {
      skip_reason = "built without CUDA";
      return nullptr;
    }
    if (pcl::multigpu::cudaDeviceCount () == 0) {
      skip_reason = "no CUDA device visible";
      return nullptr;
    }
  }
  return pcl::multigpu::DevicePool::create (spec);
}

/** \brief A suite run once per backend spec; skips (saying why) where the backend is absent. */
class BackendTest : public testing::TestWithParam<std::string>
{
protected:
  void
  SetUp () override
  {
    std::string why;
    pool_ = makePoolOrSkip (GetParam (), why);
    if (!pool_) GTEST_SKIP () << GetParam () << ": " << why;
  }
  pcl::multigpu::DevicePool::Ptr pool_;
  std::mt19937 rng_{std::random_device{}()};
};

/** \brief Path of a file of the shared data set (../shared/data beside the project root), found from
 *  the project root or the build tree; empty when the data set is absent. */
inline std::string
dataPath (const std::string& rel)
{
  for (const std::string up : {"", "../", "../../", "../../../"}) {
    const std::string p = up + "../shared/data/" + rel;
    if (std::ifstream (p).good ()) return p;
  }
  return "";
}

/** \brief The message a test skips with when the shared data set is absent. */
inline std::string
noData (const std::string& rel)
{
  return "../shared/data/" + rel + " not found (the shared data set is absent)";
}

inline std::string
specName (const testing::TestParamInfo<std::string>& info)
{
  std::string s = info.param;
  for (char& c : s)
    if (!std::isalnum (static_cast<unsigned char> (c))) c = '_';
  return s;
}

enum class Shape { Uniform, Clustered, Duplicates, Planar, Anisotropic };

inline const char*
shapeName (Shape s)
{
  switch (s) {
  case Shape::Uniform: return "uniform";
  case Shape::Clustered: return "clustered";
  case Shape::Duplicates: return "duplicates";
  case Shape::Planar: return "planar";
  case Shape::Anisotropic: return "anisotropic";
  }
  return "?";
}

inline Cloud
makeCloud (Shape shape, std::size_t n, std::mt19937& rng, float offset = 0.f)
{
  Cloud c (3 * n);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  std::normal_distribution<float> g (0.f, 0.05f);
  std::vector<std::array<float, 3>> centres (8);
  for (auto& ce : centres) ce = {u (rng), u (rng), u (rng)};
  for (std::size_t i = 0; i < n; ++i) {
    float x, y, z;
    switch (shape) {
    case Shape::Uniform: x = u (rng); y = u (rng); z = u (rng); break;
    case Shape::Clustered: {
      const auto& ce = centres[rng () % centres.size ()];
      x = ce[0] + g (rng);
      y = ce[1] + g (rng);
      z = ce[2] + g (rng);
      break;
    }
    case Shape::Duplicates: {
      // Few distinct sites, each repeated many times.
      const std::uint32_t site = rng () % 37;
      x = std::sin (1.3f * site);
      y = std::cos (0.7f * site);
      z = 0.1f * static_cast<float> (site % 5);
      break;
    }
    case Shape::Planar: x = u (rng); y = u (rng); z = 0.25f; break;
    case Shape::Anisotropic: x = 100.f * u (rng); y = 0.5f * u (rng); z = 0.01f * u (rng); break;
    }
    c[3 * i] = x + offset;
    c[3 * i + 1] = y + offset;
    c[3 * i + 2] = z;
  }
  return c;
}

/** \brief Queries inside the reference box, around it (about 5% of them outside), or far outside. */
enum class QuerySet { Inside, Around, Far };

inline Cloud
makeQueries (const Cloud& ref, QuerySet set, std::size_t n, std::mt19937& rng)
{
  float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (std::size_t i = 0; i < size (ref); ++i)
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min (lo[a], ref[3 * i + a]);
      hi[a] = std::max (hi[a], ref[3 * i + a]);
    }
  Cloud q (3 * n);
  std::uniform_real_distribution<float> u (0.f, 1.f);
  for (std::size_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) {
      const float len = std::max (hi[a] - lo[a], 1e-3f);
      float t = u (rng);
      if (set == QuerySet::Around) t = -0.017f + 1.034f * t; // (1.034^3 - 1) / 1.034^3 ~ 5% outside
      if (set == QuerySet::Far) t = (i % 2 ? 4.f : -3.f) + t;
      q[3 * i + a] = lo[a] + t * len;
    }
  return q;
}

/** \brief Brute-force kNN: the k smallest (d2, index) pairs with d2 < cap2, finite points only. */
inline std::vector<std::pair<float, std::int32_t>>
bruteKnn (const Cloud& ref, const float* q, int k, float cap2 = std::numeric_limits<float>::infinity ())
{
  std::vector<std::pair<float, std::int32_t>> all;
  if (!(std::isfinite (q[0]) && std::isfinite (q[1]) && std::isfinite (q[2]))) return all;
  for (std::size_t i = 0; i < size (ref); ++i) {
    const float* p = &ref[3 * i];
    if (!(std::isfinite (p[0]) && std::isfinite (p[1]) && std::isfinite (p[2]))) continue;
    const float dx = q[0] - p[0], dy = q[1] - p[1], dz = q[2] - p[2];
    const float d = dx * dx + dy * dy + dz * dz;
    if (d < cap2) all.emplace_back (d, static_cast<std::int32_t> (i));
  }
  const std::size_t kk = std::min<std::size_t> (static_cast<std::size_t> (k), all.size ());
  std::partial_sort (all.begin (), all.begin () + static_cast<std::ptrdiff_t> (kk), all.end ());
  all.resize (kk);
  return all;
}

} // namespace pcl_multigpu_test
