/** \file geodesic_path.h
 *  \brief GeodesicPath: locally shortest point-to-point paths on a raw point cloud (the paper's Section
 *  6.1), one pair or a batch, without a triangulation. The method and its choices are documented in
 *  pcl_multigpu/geodesic/geodesic_path.h. */
#pragma once

#include <pcl/pcl_base.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <algorithm>
#include <array>
#include <memory>
#include <utility>
#include <thread>
#include <vector>

#include "pcl/multigpu/geodesic_distance.h"
#include "pcl_multigpu/geodesic/geodesic_path.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {

/** \brief Paths between cloud points (indices) or arbitrary coordinates (snapped to the nearest cloud
 *  point). The cloud's Gabriel graph, grid and normals (the given ones, or estimated) are built once per
 *  input cloud. The graph paths run on the pool's devices (A* on CUDA, many searches a launch for a
 *  batch), the refinements on the host threads. A cloud far from the origin (a scan in map coordinates) is
 *  recentred first, as ICP recentres it (detail::recentringShift: per axis, the whole-number centre of
 *  its bounding box, where the box lies farther from 0 than its extent): the graph, the normals and the
 *  refinement work on coordinates near the origin, exact copies of the input's, and the path's points are
 *  moved back (so its ends are the two cloud points, bit for bit). */
template <typename PointT>
class GeodesicPath : public pcl::PCLBase<PointT>
{
public:
  using Ptr = shared_ptr<GeodesicPath<PointT>>;

  void setKSearch (int k) { k_ = k; solver_.reset (); }
  void setAlpha (float alpha) { alpha_ = alpha; solver_.reset (); }
  void setMaxIterations (int n) { max_iterations_ = n; }
  /** \brief Landmarks for the graph paths (ALT: GeodesicSearch::useLandmarks, A* with `count`
   *  precomputed distance fields as a second lower bound): count > 0 that many from the next compute()
   *  on, 0 never, -1 (the default) 32 once a batch of at least 1000 pairs comes, on CPU pools (on CUDA
   *  pools only when asked for, until the device landmarks have run on a GPU: bench/RESULTS.md). The
   *  same paths either way. */
  void setLandmarks (int count) { landmarks_ = count; }
  void setDevicePool (DevicePool::Ptr pool) { pool_ = std::move (pool); solver_.reset (); }
  /** \brief Called during compute() with each step's progress (GeodesicProgress, pcl_multigpu/geodesic/
   *  geodesic_path.h: the first compute() of an input "graph" and, without given normals, "normals"; then,
   *  when the batch takes them, "landmarks" ((0, 1), (1, 1)); then "paths", the paths done of the batch).
   *  Must not throw. None by default; the same paths either way. */
  void setProgressCallback (GeodesicProgress callback) { progress_ = std::move (callback); }
  void setInputCloud (const typename pcl::PCLBase<PointT>::PointCloudConstPtr& cloud) override
  {
    pcl::PCLBase<PointT>::setInputCloud (cloud);
    solver_.reset ();
  }
  /** \brief The cloud's normals (one per point; signs free, NaN where unknown). Without them the normals
   *  of a PointT that has some (pcl::PointNormal, ...) are used, else they are estimated on the devices. */
  void
  setInputNormals (const pcl::PointCloud<pcl::Normal>::ConstPtr& normals)
  {
    normals_ = normals;
    solver_.reset ();
  }

  /** \brief The path between two cloud points. */
  bool compute (int from, int to, GeodesicPathResult& out)
  {
    std::vector<GeodesicPathResult> r;
    if (!compute (std::vector<std::pair<int, int>>{{from, to}}, r)) return false;
    out = std::move (r[0]);
    return true;
  }
  /** \brief The path between the cloud points nearest two positions. */
  bool compute (const PointT& from, const PointT& to, GeodesicPathResult& out)
  {
    if (!prepare ()) return false;
    auto nearestOf = [&] (const PointT& p) {
      return solver_->nearest (static_cast<float> (double (p.x) - centre_[0]), static_cast<float> (double (p.y) - centre_[1]),
                               static_cast<float> (double (p.z) - centre_[2]));
    };
    return compute (nearestOf (from), nearestOf (to), out);
  }
  /** \brief Many pairs at once. False (PCL_ERROR) for no input or an index out of range. */
  bool
  compute (const std::vector<std::pair<int, int>>& pairs, std::vector<GeodesicPathResult>& out)
  {
    if (!prepare ()) return false;
    for (const auto& p : pairs)
      if (p.first < 0 || p.second < 0 || static_cast<std::size_t> (p.first) >= this->input_->size () ||
          static_cast<std::size_t> (p.second) >= this->input_->size ()) {
        PCL_ERROR ("[pcl::multigpu::GeodesicPath::compute] endpoint index out of range\n");
        return false;
      }
    out.assign (pairs.size (), GeodesicPathResult{});
    const DevicePool::Ptr pool = pool_ ? pool_ : defaultDevicePool ();
    if (!solver_->search ().landmarks () && (landmarks_ > 0 || (landmarks_ < 0 && pairs.size () >= 1000 && !pool->allCuda ()))) {
      try {
        if (progress_) progress_ ("landmarks", 0, 1);
        solver_->useLandmarks (static_cast<std::size_t> (landmarks_ > 0 ? landmarks_ : 32));
        if (progress_) progress_ ("landmarks", 1, 1);
      } catch (const std::exception& e) {
        PCL_ERROR ("[pcl::multigpu::GeodesicPath::compute] %s\n", e.what ());
        return false;
      }
    }
    // The graph paths on the pool's devices (batches of searches, see GeodesicPathSolver::paths), the
    // refinement on the host threads: the CPU devices' threads, or for a GPU pool every core.
    std::vector<std::pair<std::int32_t, std::int32_t>> p32 (pairs.size ());
    for (std::size_t i = 0; i < pairs.size (); ++i) p32[i] = {pairs[i].first, pairs[i].second};
    int threads = 0;
    for (std::size_t d = 0; d < pool->size (); ++d) threads += pool->device (d).isCuda () ? 0 : pool->cpuThreads (d);
    if (threads == 0) threads = static_cast<int> (std::max (1u, std::thread::hardware_concurrency ()));
    solver_->paths (p32, 0, p32.size (), out, max_iterations_, threads, progress_);
    if (detail::shifts (centre_))
      for (GeodesicPathResult& r : out)
        for (std::size_t i = 0; i < r.points.size (); ++i) r.points[i] = static_cast<float> (double (r.points[i]) + centre_[i % 3]);
    return true;
  }

  /** \brief The engine solver of the current input (null before the first compute()): its graph, its
   *  GeodesicSearch. Its coordinates are the input's minus getCentre(). */
  std::shared_ptr<const GeodesicPathSolver> solver () const { return solver_; }
  /** \brief The shift subtracted from the input before the solver was built (zero for a cloud around the
   *  origin; valid after the first compute()). */
  const std::array<double, 3>& getCentre () const { return centre_; }

private:
  bool
  prepare ()
  {
    if (!this->input_ || this->input_->empty ()) {
      PCL_ERROR ("[pcl::multigpu::GeodesicPath::compute] no input cloud\n");
      return false;
    }
    if (!solver_) {
      centre_ = detail::recentringShift (*this->input_);
      std::vector<float> xyz (3 * this->input_->size ());
      for (std::size_t i = 0; i < this->input_->size (); ++i)
        for (int a = 0; a < 3; ++a) xyz[3 * i + a] = static_cast<float> (double ((*this->input_)[i].data[a]) - centre_[static_cast<std::size_t> (a)]);
      const float* nrm = nullptr;
      std::size_t nrm_stride = 12;
      std::vector<float> own; // the PointT's own normal fields
      if (normals_) {
        if (normals_->size () != this->input_->size ()) {
          PCL_ERROR ("[pcl::multigpu::GeodesicPath::compute] %zu normals for %zu points\n", normals_->size (), this->input_->size ());
          return false;
        }
        nrm = normals_->front ().normal;
        nrm_stride = sizeof (pcl::Normal);
      } else if constexpr (pcl::traits::has_normal_v<PointT>) {
        own.resize (3 * this->input_->size ());
        for (std::size_t i = 0; i < this->input_->size (); ++i)
          for (int a = 0; a < 3; ++a) own[3 * i + a] = (*this->input_)[i].normal[a];
        nrm = own.data ();
      }
      solver_ = std::make_shared<GeodesicPathSolver> (pool_ ? pool_ : defaultDevicePool (), xyz.data (), this->input_->size (), 12, k_, alpha_, nrm,
                                                      nrm_stride, progress_);
    }
    return true;
  }

  int k_ = 30;
  float alpha_ = 0.65f;
  int max_iterations_ = 100;
  int landmarks_ = -1;
  DevicePool::Ptr pool_;
  pcl::PointCloud<pcl::Normal>::ConstPtr normals_;
  GeodesicProgress progress_;
  std::shared_ptr<GeodesicPathSolver> solver_;
  std::array<double, 3> centre_{0.0, 0.0, 0.0};
};

} // namespace multigpu
} // namespace pcl
