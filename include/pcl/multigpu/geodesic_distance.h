/** \file geodesic_distance.h
 *  \brief GeodesicDistance: discrete geodesic distances on a raw point cloud (no triangulation) over its
 *  elliptic Gabriel graph, from one or many sources in one call (the paper's Section 6.1). */
#pragma once

#include <pcl/pcl_base.h>
#include <pcl/point_cloud.h>

#include <cstdint>
#include <memory>
#include <vector>

#include "pcl_multigpu/geodesic/geodesic_distance.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {

/** \brief Shortest-path distances over the symmetrised elliptic Gabriel graph (k nearest, aspect ratio
 *  alpha; edge length = Euclidean distance), built on the devices once per input cloud.
 *  compute(sources) gives every point its distance to the nearest source, that source (a geodesic
 *  Voronoi labelling) and its predecessor (on CUDA by near-far rounds, the host Dijkstra's distances bit
 *  for bit; see GeodesicSearch); shortestPath() walks the predecessors. With setIndices(), only the
 *  indexed points are in the graph (the others are unreachable). NaN points are unreachable. */
template <typename PointT>
class GeodesicDistance : public pcl::PCLBase<PointT>
{
public:
  using Ptr = shared_ptr<GeodesicDistance<PointT>>;
  using ConstPtr = shared_ptr<const GeodesicDistance<PointT>>;

  void setKSearch (int k) { k_ = k; reset (); }
  int getKSearch () const { return k_; }
  void setAlpha (float alpha) { alpha_ = alpha; reset (); }
  float getAlpha () const { return alpha_; }
  void setDevicePool (DevicePool::Ptr pool) { pool_ = std::move (pool); reset (); }
  void setInputCloud (const typename pcl::PCLBase<PointT>::PointCloudConstPtr& cloud) override
  {
    pcl::PCLBase<PointT>::setInputCloud (cloud);
    reset ();
  }
  void setIndices (const pcl::IndicesPtr& indices) override
  {
    pcl::PCLBase<PointT>::setIndices (indices);
    reset ();
  }

  /** \brief Distances from the given point indices (of the input cloud). Returns false (PCL_ERROR) for
   *  no input or bad sources. */
  bool
  compute (const pcl::Indices& sources, GeodesicField& field)
  {
    if (!this->initCompute ()) return false;
    std::vector<std::int32_t> s (sources.begin (), sources.end ());
    try {
      if (!search_) {
        // The graph over the indexed points, renumbered back to the cloud's indices.
        const pcl::Indices& idx = *this->indices_;
        std::vector<float> xyz (3 * this->input_->size (), std::numeric_limits<float>::quiet_NaN ());
        for (const auto i : idx)
          for (int a = 0; a < 3; ++a) xyz[3 * static_cast<std::size_t> (i) + a] = (*this->input_)[static_cast<std::size_t> (i)].data[a];
        graph_ = std::make_shared<GeodesicGraph> (gabrielGraph (pool_, xyz.data (), this->input_->size (), 3 * sizeof (float), k_, alpha_));
        search_ = std::make_shared<GeodesicSearch> (pool_, graph_, xyz.data ());
      }
      search_->distances (s.data (), s.size (), field);
    } catch (const std::exception& e) {
      PCL_ERROR ("[pcl::multigpu::GeodesicDistance::compute] %s\n", e.what ());
      this->deinitCompute ();
      return false;
    }
    this->deinitCompute ();
    return true;
  }

  /** \brief The graph of the last compute() (null before). */
  std::shared_ptr<const GeodesicGraph> graph () const { return graph_; }
  /** \brief The search of the last compute() (null before): distances and A* paths on the devices. */
  std::shared_ptr<const GeodesicSearch> search () const { return search_; }

private:
  void
  reset ()
  {
    graph_.reset ();
    search_.reset ();
  }

  int k_ = 30;
  float alpha_ = 0.65f;
  DevicePool::Ptr pool_;
  std::shared_ptr<GeodesicGraph> graph_;
  std::shared_ptr<GeodesicSearch> search_;
};

} // namespace multigpu
} // namespace pcl
