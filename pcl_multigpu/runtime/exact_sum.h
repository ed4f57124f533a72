/** \file exact_sum.h
 *  \brief ExactFloatSum: the exact sum of non-negative finite floats, in any order and over any split
 *  (devices, ranks), rounded once to the nearest double.
 *
 *  A float is m x 2^(e - 150) with its biased exponent e (1..254; m = 2^23 + fraction) or, subnormal,
 *  fraction x 2^-149 (e = 0). The sum keeps one 64-bit integer per exponent: bin[e] += m. A bin takes 2^40
 *  floats before it could overflow (each m < 2^24), so the counts are exact and integer addition makes them
 *  independent of the order of the terms; two sums merge by adding their bins, and ranks reduce them with
 *  an integer all-reduce. value() adds the bins into one 384-bit integer in units of 2^-149 and rounds it to
 *  the nearest double (ties to even): the correctly rounded sum, the same bits however the terms were
 *  split. Used where a result must not depend on how many devices or ranks computed it: the smoothing's
 *  mean edge length (its sigma). */
#pragma once

#include <array>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>

namespace pcl {
namespace multigpu {

class ExactFloatSum
{
public:
  static constexpr std::size_t kBins = 255;

  /** \brief Add a float >= 0 (finite; a NaN, a negative value or an infinity is ignored: the callers add
   *  lengths). */
  void
  add (float v)
  {
    std::uint32_t u;
    std::memcpy (&u, &v, sizeof u);
    if (u >> 31) return; // negative (or -0, which adds nothing)
    const std::uint32_t e = u >> 23, frac = u & 0x7fffffu;
    if (e == 255) return; // inf, NaN
    bins_[e] += e ? (frac | 0x800000u) : frac;
  }

  /** \brief Add another sum's terms. */
  void
  merge (const ExactFloatSum& other)
  {
    for (std::size_t e = 0; e < kBins; ++e) bins_[e] += other.bins_[e];
  }

  /** \brief The bins (kBins integers), for an all-reduce by sum over ranks. */
  std::uint64_t* bins () { return bins_.data (); }
  const std::uint64_t* bins () const { return bins_.data (); }

  /** \brief The sum, rounded to the nearest double (ties to even). */
  double
  value () const
  {
    // acc = sum of bin[e] << max(e - 1, 0), units of 2^-149: shifts up to 253 plus 64 bits of a bin fit
    // in 6 limbs (384 bits).
    std::uint64_t acc[kLimbs] = {0, 0, 0, 0, 0, 0};
    for (std::size_t e = 0; e < kBins; ++e) {
      if (!bins_[e]) continue;
      const unsigned shift = e ? static_cast<unsigned> (e - 1) : 0u;
      const unsigned limb = shift / 64, bit = shift % 64;
      addAt (acc, limb, bins_[e] << bit);
      if (bit) addAt (acc, limb + 1, bins_[e] >> (64 - bit));
    }
    int top = -1; // the highest set bit
    for (int l = kLimbs - 1; l >= 0 && top < 0; --l)
      if (acc[l]) top = 64 * l + 63 - __builtin_clzll (acc[l]);
    if (top < 0) return 0.0;
    if (top < 53) return std::ldexp (static_cast<double> (acc[0]), -149); // exact in a double
    // 53 bits from top down, then round to nearest even on the rest.
    const int low = top - 52; // the lowest kept bit
    std::uint64_t mant = bitsFrom (acc, low, 53);
    const bool half = bit (acc, low - 1);
    bool sticky = false; // any bit below low - 1
    const int below = low - 1, full = below / 64;
    for (int l = 0; l < full; ++l) sticky = sticky || acc[l] != 0;
    if (below % 64) sticky = sticky || (acc[full] & ((std::uint64_t (1) << (below % 64)) - 1)) != 0;
    if (half && (sticky || (mant & 1u))) ++mant; // may carry to 2^53: still exact in a double
    return std::ldexp (static_cast<double> (mant), low - 149);
  }

private:
  static constexpr int kLimbs = 6;

  static void
  addAt (std::uint64_t* acc, unsigned limb, std::uint64_t v)
  {
    for (unsigned l = limb; l < static_cast<unsigned> (kLimbs) && v; ++l) {
      const std::uint64_t before = acc[l];
      acc[l] += v;
      v = acc[l] < before ? 1u : 0u;
    }
  }
  static bool
  bit (const std::uint64_t* acc, int b)
  {
    return b >= 0 && ((acc[b / 64] >> (b % 64)) & 1u);
  }
  /** \brief count bits of acc from bit `from` up (count <= 64). */
  static std::uint64_t
  bitsFrom (const std::uint64_t* acc, int from, int count)
  {
    std::uint64_t v = 0;
    for (int i = count - 1; i >= 0; --i) v = (v << 1) | (bit (acc, from + i) ? 1u : 0u);
    return v;
  }

  std::array<std::uint64_t, kBins> bins_{};
};

} // namespace multigpu
} // namespace pcl
