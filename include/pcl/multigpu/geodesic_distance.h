/** \file geodesic_distance.h
 *  \brief GeodesicDistance: discrete geodesic distances on a raw point cloud (no triangulation) over its
 *  elliptic Gabriel graph, from one or many sources in one call (the paper's Section 6.1). */
#pragma once

#include <pcl/pcl_base.h>
#include <pcl/point_cloud.h>

#include <array>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <vector>

#include "pcl_multigpu/geodesic/geodesic_distance.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {

namespace detail {

/** \brief The shift that brings a cloud far from the origin near it before its coordinates are worked
 *  on in float, as the ICP engine recentres (IcpEngine::setTarget): per axis, the centre of the bounding
 *  box of the finite points (of `indices` when given), rounded to a whole number, where the box lies
 *  farther from 0 than its extent and a half; 0 otherwise (a cloud around the origin gains nothing and is
 *  left as it is, bit for bit). Then every coordinate p and the shift c differ by a multiple of p's float
 *  spacing (c is whole) and by no more than |p|: p - c is exact in float. */
template <typename PointT>
std::array<double, 3>
recentringShift (const pcl::PointCloud<PointT>& cloud, const pcl::Indices* indices = nullptr)
{
  double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  const std::size_t n = indices ? indices->size () : cloud.size ();
  for (std::size_t j = 0; j < n; ++j) {
    const PointT& p = cloud[indices ? static_cast<std::size_t> ((*indices)[j]) : j];
    if (!(std::isfinite (p.x) && std::isfinite (p.y) && std::isfinite (p.z))) continue;
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min (lo[a], double (p.data[a]));
      hi[a] = std::max (hi[a], double (p.data[a]));
    }
  }
  std::array<double, 3> c{0.0, 0.0, 0.0};
  for (int a = 0; a < 3; ++a) {
    // |p - c| <= extent / 2 + 1 / 2 <= |mid| - extent / 2 <= |p| for every p of the box.
    const double mid = 0.5 * (lo[a] + hi[a]), extent = hi[a] - lo[a];
    if (lo[a] <= hi[a] && std::abs (mid) >= extent + 0.5) c[static_cast<std::size_t> (a)] = std::round (mid);
  }
  return c;
}

/** \brief Whether a shift moves anything. */
inline bool
shifts (const std::array<double, 3>& c)
{
  return c[0] != 0.0 || c[1] != 0.0 || c[2] != 0.0;
}

} // namespace detail

/** \brief Shortest-path distances over the symmetrised elliptic Gabriel graph (k nearest, aspect ratio
 *  alpha; edge length = Euclidean distance), built on the devices once per input cloud.
 *  compute(sources) gives every point its distance to the nearest source, that source (a geodesic
 *  Voronoi labelling) and its predecessor (on CUDA by near-far rounds, the host Dijkstra's distances bit
 *  for bit; see GeodesicSearch); shortestPath() walks the predecessors. With setIndices(), only the
 *  indexed points are in the graph (the others are unreachable). NaN points are unreachable. A cloud far
 *  from the origin is recentred (detail::recentringShift) before the graph is built: distances are
 *  unchanged by it, and the graph is the one of the cloud near the origin. */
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
        const std::array<double, 3> c = detail::recentringShift (*this->input_, &idx);
        std::vector<float> xyz (3 * this->input_->size (), std::numeric_limits<float>::quiet_NaN ());
        for (const auto i : idx)
          for (int a = 0; a < 3; ++a)
            xyz[3 * static_cast<std::size_t> (i) + a] =
                static_cast<float> (double ((*this->input_)[static_cast<std::size_t> (i)].data[a]) - c[static_cast<std::size_t> (a)]);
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
