/** \file knn_cuda.cuh
 *  \brief Internal (nvcc only): the kNN kernels' launch over staged queries, for the CUDA files of the
 *  modules that search the grid for their own ends (the Gabriel rows take the warp kNN's lists). */
#pragma once

#include <cstdint>

#include "pcl_multigpu/grid/grid_cuda.cuh"
#include "pcl_multigpu/knn/knn_options.h"

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief kNN rows of the staged queries on the grid's stream (k <= validSize, squared distance < cap2):
 *  a warp a query for k <= 128 with KnnKernel::Warp, else a thread a query (a scratch row in the grid's
 *  workspace for k > 128). Does not synchronise. */
void launchKnnRows (CudaGrid& grid, const StagedQueries& a, int k, float cap2, KnnKernel kernel, std::int32_t* idx, float* d2,
                    std::int32_t* counts);

} // namespace detail
} // namespace multigpu
} // namespace pcl
