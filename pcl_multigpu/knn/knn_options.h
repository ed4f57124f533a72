/** \file knn_options.h
 *  \brief The kNN engine's options (KnnIndex::setOptions), in a header of their own so that the modules
 *  that run the kNN kernels for their own ends (the Gabriel rows) can name them. */
#pragma once

#include <cstddef>

namespace pcl {
namespace multigpu {

/** \brief Which CUDA kernel answers a k-neighbour query (k <= 128; larger k always take a thread and a
 *  scratch row in device memory). The answers are the same; the CPU backend has one way. */
enum class KnnKernel
{
  Warp,          ///< a warp a query, the list in registers (knn_warp.cuh): the default, the fastest measured
  ThreadPerQuery ///< a thread a query running the portable functor (knn_kernel.h): for the tests and A/B runs
};

/** \brief Where the grid's bounding box is taken. The same box either way, so the same grid. */
enum class BoundsSource
{
  Automatic, ///< on the devices when every device of the pool is a GPU, else one host pass
  Host,      ///< one pass over the points on the host before the upload
  Devices    ///< each device over its own copy (on CUDA a reduction after the upload)
};

/** \brief How a KnnIndex builds and searches. */
struct KnnOptions
{
  double cell_size = 0.0;       ///< forced fine cell edge (<= 0: automatic)
  double points_per_cell = 0.0; ///< points a cell the automatic rule aims at (<= 0: from the build's k hint)
  bool query_cell_order = true; ///< visit host queries in cell order (false: as given; the same answers, slower)
  std::size_t memory_budget = 0; ///< working bytes each logical device may use for a query (0: 70% of its free memory)
  KnnKernel kernel = KnnKernel::Warp;
  BoundsSource bounds = BoundsSource::Automatic;
};

} // namespace multigpu
} // namespace pcl
