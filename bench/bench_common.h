// Helpers of the benchmark programs: a hash RNG (the same points on every machine), medians, args.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

namespace bench {

/** \brief splitmix64: the n-th value of a seeded stream, so any point can be generated independently. */
inline std::uint64_t
hash64 (std::uint64_t x)
{
  x += 0x9e3779b97f4a7c15ull;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ull;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebull;
  return x ^ (x >> 31);
}

/** \brief Uniform float in [lo, hi) from (seed, index), 24 bits of randomness. */
inline float
hashUniform (std::uint64_t seed, std::uint64_t i, float lo, float hi)
{
  const float u = static_cast<float> (hash64 (seed * 0x100000001b3ull + i) >> 40) * (1.0f / 16777216.0f);
  return lo + (hi - lo) * u;
}

/** \brief n points uniform in [lo, hi]^3, packed xyz, generated in parallel. */
inline std::vector<float>
uniformCube (std::size_t n, float lo, float hi, std::uint64_t seed)
{
  std::vector<float> v (3 * n);
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (3 * n); ++i)
    v[static_cast<std::size_t> (i)] = hashUniform (seed, static_cast<std::uint64_t> (i), lo, hi);
  return v;
}

inline double
median (std::vector<double> v)
{
  if (v.empty ()) return 0.0;
  std::sort (v.begin (), v.end ());
  return v.size () % 2 ? v[v.size () / 2] : 0.5 * (v[v.size () / 2 - 1] + v[v.size () / 2]);
}

/** \brief --name value lookup with a default. */
inline std::string
arg (int argc, char** argv, const char* name, const std::string& fallback)
{
  for (int i = 1; i + 1 < argc; ++i)
    if (std::strcmp (argv[i], name) == 0) return argv[i + 1];
  return fallback;
}

inline bool
flag (int argc, char** argv, const char* name)
{
  for (int i = 1; i < argc; ++i)
    if (std::strcmp (argv[i], name) == 0) return true;
  return false;
}

} // namespace bench
