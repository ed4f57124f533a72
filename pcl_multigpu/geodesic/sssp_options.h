/** \file sssp_options.h
 *  \brief The settings of the CUDA shortest-path searches (GeodesicSearch::setOptions); the CPU backend
 *  has none. The defaults were chosen by measurement (bench/geodesic: see bench/RESULTS.md, geodesic). */
#pragma once

#include <cstddef>

namespace pcl {
namespace multigpu {

struct SsspOptions
{
  /** \brief Bucket width of the grid-wide near-far searches (distances(), path() on a lane), in mean
   *  edge lengths (> 0). */
  double bucket_edges = 16.0;
  /** \brief Bucket width of the batch engine's searches (paths(), distancesBetween()), in mean edge
   *  lengths; 0: 0.5 with the Euclidean A* term, 0.25 with landmarks. */
  double batch_bucket_edges = 0.0;
  /** \brief The batch engine's concurrent searches (a block each) at most; 0: as many as fit the device
   *  and its memory. Fewer blocks than searches make each block take several in turn. */
  int max_batch_blocks = 0;
  /** \brief Entries of the batch engine's first path pool; 0: sized by the call. A small pool makes
   *  the paths that do not fit run again into a larger one. */
  std::size_t first_path_pool = 0;
};

} // namespace multigpu
} // namespace pcl
