#pragma once

#include <pcl/common/point_tests.h>
#include <pcl/console/print.h>

#include <string>
#include <vector>

#include "pcl/multigpu/normal_estimation.h"

namespace pcl {
namespace multigpu {

template <typename PointInT, typename PointOutT>
bool
MultiGpuNormalEstimation<PointInT, PointOutT>::initCompute ()
{
  // Feature::initCompute's checks, without building the search tree it would build on the surface.
  if (!pcl::PCLBase<PointInT>::initCompute ()) {
    PCL_ERROR ("[pcl::multigpu::%s::initCompute] Init failed.\n", this->getClassName ().c_str ());
    return false;
  }
  if (this->input_->points.empty ()) {
    PCL_ERROR ("[pcl::multigpu::%s::compute] input_ is empty!\n", this->getClassName ().c_str ());
    this->deinitCompute ();
    return false;
  }
  if (!this->surface_) {
    this->fake_surface_ = true;
    this->surface_ = this->input_;
  }
  if ((this->search_radius_ != 0.0) == (this->k_ != 0)) {
    PCL_ERROR ("[pcl::multigpu::%s::compute] Set exactly one of the radius (%f) and K (%d).\n", this->getClassName ().c_str (),
               this->search_radius_, this->k_);
    this->deinitCompute ();
    return false;
  }
  this->search_parameter_ = this->k_ != 0 ? static_cast<double> (this->k_) : this->search_radius_;
  return true;
}

template <typename PointInT, typename PointOutT>
void
MultiGpuNormalEstimation<PointInT, PointOutT>::computeFeature (PointCloudOut& output)
{
  const auto& input = *this->input_;
  const auto& surface = *this->surface_;
  const pcl::Indices& indices = *this->indices_;
  const std::size_t n = indices.size ();
  // Queries read in place when they are the whole input, in order; packed otherwise.
  bool identity = n == input.size ();
  for (std::size_t i = 0; identity && i < n; ++i) identity = indices[i] == static_cast<pcl::index_t> (i);
  std::vector<float> packed;
  const float* queries = reinterpret_cast<const float*> (input.data ());
  std::size_t stride = sizeof (PointInT);
  if (!identity) {
    packed.resize (3 * n);
    for (std::size_t i = 0; i < n; ++i) {
      const PointInT& p = input[indices[i]];
      packed[3 * i] = p.x;
      packed[3 * i + 1] = p.y;
      packed[3 * i + 2] = p.z;
    }
    queries = packed.data ();
    stride = 3 * sizeof (float);
  }
  std::vector<float> out;
  orient_result_ = OrientationResult ();
  try {
    KnnIndex index (pool_ ? pool_ : defaultDevicePool ());
    index.build (reinterpret_cast<const float*> (surface.data ()), surface.size (), sizeof (PointInT), this->k_ > 0 ? this->k_ : 16);
    const float vp[3] = {this->vpx_, this->vpy_, this->vpz_};
    const float radius = static_cast<float> (this->k_ > 0 ? 0.0 : this->search_radius_);
    // The whole input as its own surface: the indexed points are the queries (nothing sent twice).
    const bool self = identity && &surface == &input;
    std::vector<float> pts;
    if (orient_) { // the query points, packed, for the orientation
      pts.resize (3 * n);
      const char* base = reinterpret_cast<const char*> (queries);
      for (std::size_t i = 0; i < n; ++i) {
        const float* p = reinterpret_cast<const float*> (base + i * stride);
        for (int a = 0; a < 3; ++a) pts[3 * i + a] = p[a];
      }
    }
    if (self && orient_) { // the queries are the indexed points: normals and orientation in one pass (the curvature stays)
      OrientationOptions o = orient_options_;
      if (progress_) // the normals' step to this class's callback, the others to the options'
        o.progress = [this] (const char* step, std::size_t done, std::size_t total) {
          if (std::string (step) == "normals") progress_ (done, total);
          else if (orient_options_.progress) orient_options_.progress (step, done, total);
        };
      orient_result_ = orientedNormals (index, pts.data (), this->k_, radius, vp, out, o);
    } else if (self) ::pcl::multigpu::selfNormals (index, this->k_, radius, vp, out, progress_);
    else ::pcl::multigpu::normals (index, queries, n, stride, this->k_, radius, vp, out, progress_);
    if (orient_ && !self) { // over the query points (not the index's): their own graph
      std::vector<float> nrm (3 * n);
      for (std::size_t i = 0; i < n; ++i)
        for (int a = 0; a < 3; ++a) nrm[3 * i + a] = out[4 * i + a];
      orient_result_ = orientNormals (pool_ ? pool_ : defaultDevicePool (), pts.data (), n, nrm.data (), orient_options_);
      for (std::size_t i = 0; i < n; ++i)
        for (int a = 0; a < 3; ++a) out[4 * i + a] = nrm[3 * i + a];
    }
  } catch (const std::exception& e) {
    PCL_ERROR ("[pcl::multigpu::%s::computeFeature] %s\n", this->getClassName ().c_str (), e.what ());
    for (auto& p : output.points) p.normal[0] = p.normal[1] = p.normal[2] = p.curvature = std::numeric_limits<float>::quiet_NaN ();
    output.is_dense = false;
    return;
  }
  output.is_dense = true;
  for (std::size_t i = 0; i < n; ++i) {
    PointOutT& o = output[i];
    o.normal[0] = out[4 * i];
    o.normal[1] = out[4 * i + 1];
    o.normal[2] = out[4 * i + 2];
    o.curvature = out[4 * i + 3];
    if (!std::isfinite (o.curvature)) output.is_dense = false;
  }
}

} // namespace multigpu
} // namespace pcl

#define PCL_INSTANTIATE_MultiGpuNormalEstimation(T, NT) template class PCL_EXPORTS pcl::multigpu::MultiGpuNormalEstimation<T, NT>;
