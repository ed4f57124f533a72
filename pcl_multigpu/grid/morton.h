/** \file morton.h
 *  \brief 64-bit Morton keys of grid cells (21 bits per axis). In Morton order every cell of a coarser
 *  level (edge 2^L fine cells, aligned) is one contiguous range of keys, so all levels share one sort. */
#pragma once

#include <cstdint>

#include "pcl_multigpu/runtime/hd.h"

namespace pcl {
namespace multigpu {

/** \brief Largest number of bits per axis of a Morton key. */
constexpr int kMortonBits = 21;

/** \brief Spread the low 21 bits of v so that bit i lands at bit 3i. */
PCL_MULTIGPU_HD std::uint64_t
mortonSpread (std::uint32_t v)
{
  std::uint64_t x = v & 0x1fffffu;
  x = (x | (x << 32)) & 0x1f00000000ffffull;
  x = (x | (x << 16)) & 0x1f0000ff0000ffull;
  x = (x | (x << 8)) & 0x100f00f00f00f00full;
  x = (x | (x << 4)) & 0x10c30c30c30c30c3ull;
  x = (x | (x << 2)) & 0x1249249249249249ull;
  return x;
}

/** \brief Morton key of cell (x, y, z): x in the lowest bit of each triple. */
PCL_MULTIGPU_HD std::uint64_t
mortonEncode (std::uint32_t x, std::uint32_t y, std::uint32_t z)
{
  return mortonSpread (x) | (mortonSpread (y) << 1) | (mortonSpread (z) << 2);
}

} // namespace multigpu
} // namespace pcl
