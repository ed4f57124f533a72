/** \file knn_backend.h
 *  \brief Internal: kNN, hybrid kNN and radius rows of one query batch on one device's grid, dispatched to
 *  the backend of the grid's device (knn_cpu.cpp, knn_cuda.cu). Output pointers are in that device's
 *  memory; row r belongs to query batch.begin + r. Timings go to the grid's `timings`. */
#pragma once

#include <cstddef>
#include <cstdint>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/knn/knn_options.h"

namespace pcl {
namespace multigpu {
namespace detail {

std::size_t knnBytesPerQueryCpu (const DeviceGrid& g, std::size_t stride, int k);
std::size_t knnBytesPerQueryCuda (const DeviceGrid& g, std::size_t stride, int k);
void knnRowsCpu (DeviceGrid& g, const QueryBatch& b, int k, float cap2, KnnKernel kernel, std::int32_t* idx, float* d2, std::int32_t* counts);
void knnRowsCuda (DeviceGrid& g, const QueryBatch& b, int k, float cap2, KnnKernel kernel, std::int32_t* idx, float* d2, std::int32_t* counts);
void radiusCountsCpu (DeviceGrid& g, const QueryBatch& b, float radius, std::uint32_t* counts);
void radiusCountsCuda (DeviceGrid& g, const QueryBatch& b, float radius, std::uint32_t* counts);
void radiusRowsCpu (DeviceGrid& g, const QueryBatch& b, float radius, const std::int64_t* offsets, std::int32_t* idx, float* d2);
void radiusRowsCuda (DeviceGrid& g, const QueryBatch& b, float radius, const std::int64_t* offsets, std::int32_t* idx, float* d2);
/** \brief On a GPU, in place on the grid's stream: every index v >= 0 of idx[0, n) becomes labels[v]. */
void relabelRowsCuda (DeviceGrid& g, std::int32_t* idx, std::size_t n, const std::int32_t* labels);

/** \brief Working bytes per query of a chunk of k-neighbour queries (k = 0: radius), results excluded. */
inline std::size_t
knnBytesPerQuery (const DeviceGrid& g, std::size_t stride, int k)
{
  return g.device ().isCuda () ? knnBytesPerQueryCuda (g, stride, k) : knnBytesPerQueryCpu (g, stride, k);
}

/** \brief kNN rows (width k, k <= validSize) of the batch: squared distance < cap2. */
inline void
knnRows (DeviceGrid& g, const QueryBatch& b, int k, float cap2, KnnKernel kernel, std::int32_t* idx, float* d2, std::int32_t* counts)
{
  if (g.device ().isCuda ()) knnRowsCuda (g, b, k, cap2, kernel, idx, d2, counts);
  else knnRowsCpu (g, b, k, cap2, kernel, idx, d2, counts);
}

/** \brief Neighbours within the radius, per query. */
inline void
radiusCounts (DeviceGrid& g, const QueryBatch& b, float radius, std::uint32_t* counts)
{
  if (g.device ().isCuda ()) radiusCountsCuda (g, b, radius, counts);
  else radiusCountsCpu (g, b, radius, counts);
}

/** \brief The neighbours within the radius: query r's start at offsets[r] (relative to the batch). */
inline void
radiusRows (DeviceGrid& g, const QueryBatch& b, float radius, const std::int64_t* offsets, std::int32_t* idx, float* d2)
{
  if (g.device ().isCuda ()) radiusRowsCuda (g, b, radius, offsets, idx, d2);
  else radiusRowsCpu (g, b, radius, offsets, idx, d2);
}

/** \brief Every index v >= 0 of the rows idx[0, n) (the device's memory) becomes labels[v] (labels in that
 *  device's memory): KnnIndex::setRowLabels(). */
inline void
relabelRows (DeviceGrid& g, std::int32_t* idx, std::size_t n, const std::int32_t* labels)
{
  if (g.device ().isCuda ()) {
    relabelRowsCuda (g, idx, n, labels);
    return;
  }
#pragma omp parallel for schedule(static)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
    const std::int32_t v = idx[i];
    if (v >= 0) idx[i] = labels[v];
  }
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
