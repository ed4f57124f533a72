#pragma once

#include <cmath>
#include <vector>

#include "pcl/multigpu/gabriel_taubin_filter.h"
#include "pcl_multigpu/smoothing/partitioned_smoother.h"

template <typename PointT>
void
pcl::multigpu::GabrielTaubinFilter<PointT>::applyFilter (PointCloud& output)
{
  // The whole input is the output; only the indexed points' xyz change.
  if (&output != this->input_.get ()) output = *this->input_;
  const std::vector<int>& idx = *this->indices_;
  std::vector<float> xyz (3 * idx.size ());
  for (std::size_t t = 0; t < idx.size (); ++t) {
    const PointT& p = (*this->input_)[static_cast<std::size_t> (idx[t])];
    xyz[3 * t] = p.x;
    xyz[3 * t + 1] = p.y;
    xyz[3 * t + 2] = p.z;
  }
  double sigma = 0.0;
  if (comm_) {
    // Collective: this rank's points are its share of the ranks' cloud.
    const double t0 = detail::nowMs ();
    PartitionedKnnIndex index (pool_, comm_);
    index.setOptions (partition_options_);
    index.build (xyz.data (), idx.size (), 3 * sizeof (float), k_ + 1);
    const double t_index = detail::nowMs () - t0;
    PartitionedSmoother smoother (index);
    smoother.build (xyz.data (), 3 * sizeof (float), k_, alpha_);
    sigma = sigma_ > 0.0 ? sigma_ : TaubinSmoother::kDefaultSigmaFactor * smoother.meanEdgeLength ();
    smoother.smooth (iterations_, lambda_, mu_, sigma, progress_);
    smoother.result (xyz.data (), 3 * sizeof (float));
    const PartitionedSmoothTimings& t = smoother.timings ();
    timings_ = SmoothTimings ();
    timings_.index_ms = t_index;
    timings_.gabriel_ms = t.search_ms + t.gabriel_ms;
    timings_.smooth_ms = t.smooth_ms;
    timings_.exchange_ms = t.exchange_ms;
    timings_.wall_ms = t.wall_ms;
    timings_.passes = t.passes;
    timings_.halo_points = t.ghost_points;
    timings_.staged = comm_->size () > 1; // the ranks exchange through host memory
    edges_ = static_cast<std::size_t> (smoother.edges ());
  } else {
    TaubinSmoother smoother (pool_);
    smoother.build (xyz.data (), idx.size (), 3 * sizeof (float), k_, alpha_);
    sigma = sigma_ > 0.0 ? sigma_ : TaubinSmoother::kDefaultSigmaFactor * smoother.meanEdgeLength ();
    smoother.smooth (iterations_, lambda_, mu_, sigma, progress_);
    smoother.result (xyz.data (), 3 * sizeof (float));
    timings_ = smoother.timings ();
    edges_ = smoother.edges ();
  }
  for (std::size_t t = 0; t < idx.size (); ++t) {
    PointT& p = output[static_cast<std::size_t> (idx[t])];
    if (!(std::isfinite (p.x) && std::isfinite (p.y) && std::isfinite (p.z))) continue;
    p.x = xyz[3 * t];
    p.y = xyz[3 * t + 1];
    p.z = xyz[3 * t + 2];
  }
  sigma_used_ = sigma;
}

#define PCL_INSTANTIATE_GabrielTaubinFilter(T) template class PCL_EXPORTS pcl::multigpu::GabrielTaubinFilter<T>;
