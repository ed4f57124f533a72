// What the partitioned kNN's tests share (test_partition on threads, test_mpi_knn on MPI ranks): the
// unpartitioned index's rows as the reference, the row comparison, and a scan-like test cloud.
#pragma once

#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <random>
#include <string>

#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/knn/partitioned_knn.h"
#include "test_common.h"

namespace pcl_multigpu_test {

inline std::uint32_t
bits (float f)
{
  std::uint32_t u;
  std::memcpy (&u, &f, sizeof u);
  return u;
}

/** \brief The unpartitioned index's rows on the CPU (itself checked against brute force in test_knn). */
inline pcl::multigpu::KnnResult
reference (const Cloud& ref, const Cloud* q, int k, float radius = INFINITY)
{
  pcl::multigpu::KnnIndex index (pcl::multigpu::DevicePool::create ("cpu"));
  index.build (ref.data (), size (ref), 3 * sizeof (float), k);
  pcl::multigpu::KnnResult r;
  if (q) index.knn (q->data (), size (*q), 3 * sizeof (float), k, r, radius);
  else index.selfKnn (k, r, radius);
  return r;
}

/** \brief Rows [row0, row0 + got.n_queries) of the reference equal got's: indices, distance bits, counts. */
inline void
expectSameRows (const pcl::multigpu::KnnResult& want, const pcl::multigpu::PartitionedKnnResult& got, std::size_t row0, const std::string& what)
{
  ASSERT_EQ (got.k, want.k) << what;
  std::size_t bad = 0;
  for (std::size_t i = 0; i < got.n_queries && bad < 5; ++i) {
    const std::size_t w = row0 + i;
    bool ok = got.counts[i] == want.counts[w];
    for (int j = 0; ok && j < got.k; ++j)
      ok = got.row (i)[j] == want.row (w)[j] && bits (got.distRow (i)[j]) == bits (want.distRow (w)[j]);
    if (!ok) {
      ++bad;
      ADD_FAILURE () << what << ": row " << w << " count " << got.counts[i] << " expected " << want.counts[w] << "; first "
                     << (got.k ? got.row (i)[0] : -2) << " expected " << (want.k ? want.row (w)[0] : -2) << "; last "
                     << (got.k ? got.row (i)[got.k - 1] : -2) << " expected " << (want.k ? want.row (w)[want.k - 1] : -2);
    }
  }
}

/** \brief The unpartitioned index's sorted radius rows on the CPU (checked against brute force in test_knn). */
inline pcl::multigpu::RadiusResult
referenceRadius (const Cloud& ref, const Cloud& q, float radius, int max_nn = 0)
{
  pcl::multigpu::KnnIndex index (pcl::multigpu::DevicePool::create ("cpu"));
  index.build (ref.data (), size (ref), 3 * sizeof (float), 16);
  pcl::multigpu::RadiusResult r;
  index.radiusSearch (q.data (), size (q), 3 * sizeof (float), radius, r, max_nn, true);
  return r;
}

/** \brief Rows [row0, row0 + got.n_queries) of the reference's radius rows equal got's, entry for entry. */
inline void
expectSameRadiusRows (const pcl::multigpu::RadiusResult& want, const pcl::multigpu::PartitionedRadiusResult& got, std::size_t row0,
                      const std::string& what)
{
  ASSERT_EQ (got.offsets.size (), got.n_queries + 1) << what;
  std::size_t bad = 0;
  for (std::size_t i = 0; i < got.n_queries && bad < 5; ++i) {
    const std::size_t w = row0 + i;
    const std::int64_t c = got.offsets[i + 1] - got.offsets[i], wc = want.offsets[w + 1] - want.offsets[w];
    bool ok = c == wc;
    for (std::int64_t j = 0; ok && j < c; ++j) {
      const std::size_t a = static_cast<std::size_t> (got.offsets[i] + j), b = static_cast<std::size_t> (want.offsets[w] + j);
      ok = got.indices[a] == want.indices[b] && bits (got.sqr_distances[a]) == bits (want.sqr_distances[b]);
    }
    if (!ok) {
      ++bad;
      ADD_FAILURE () << what << ": radius row " << w << " has " << c << " entries, expected " << wc;
    }
  }
}

/** \brief A scan-like cloud: a sphere's shell (a surface), a dense blob, a sparse scatter of outliers far
 *  out, duplicated points and a few NaN points. */
inline Cloud
mixedCloud (std::size_t n, std::mt19937& rng)
{
  Cloud c;
  std::normal_distribution<float> g (0.f, 1.f);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  for (std::size_t i = 0; i < n; ++i) {
    float p[3];
    const std::size_t kind = i % 20;
    if (kind < 12) { // the shell
      float s = 0.f;
      for (float& v : p) {
        v = g (rng);
        s += v * v;
      }
      s = std::sqrt (s);
      for (float& v : p) v = 2.f * v / s;
    } else if (kind < 17) { // the blob
      for (float& v : p) v = 0.5f + 0.05f * g (rng);
    } else if (kind == 17) { // outliers, far and sparse
      for (float& v : p) v = 8.f * u (rng);
    } else if (kind == 18 && i >= 40) { // a copy of an earlier point
      std::memcpy (p, &c[3 * (i / 2)], sizeof p);
    } else {
      for (float& v : p) v = u (rng);
    }
    c.insert (c.end (), p, p + 3);
  }
  for (std::size_t i = 7; i < n; i += 997) c[3 * i + 1] = NAN;
  return c;
}


} // namespace pcl_multigpu_test
