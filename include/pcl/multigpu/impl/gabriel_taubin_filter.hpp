#pragma once

#include <cmath>
#include <vector>

#include "pcl/multigpu/gabriel_taubin_filter.h"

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
  TaubinSmoother smoother (pool_);
  smoother.build (xyz.data (), idx.size (), 3 * sizeof (float), k_, alpha_);
  const double sigma = sigma_ > 0.0 ? sigma_ : TaubinSmoother::kDefaultSigmaFactor * smoother.meanEdgeLength ();
  smoother.smooth (iterations_, lambda_, mu_, sigma, progress_);
  smoother.result (xyz.data (), 3 * sizeof (float));
  for (std::size_t t = 0; t < idx.size (); ++t) {
    PointT& p = output[static_cast<std::size_t> (idx[t])];
    if (!(std::isfinite (p.x) && std::isfinite (p.y) && std::isfinite (p.z))) continue;
    p.x = xyz[3 * t];
    p.y = xyz[3 * t + 1];
    p.z = xyz[3 * t + 2];
  }
  timings_ = smoother.timings ();
  edges_ = smoother.edges ();
  sigma_used_ = sigma;
}

#define PCL_INSTANTIATE_GabrielTaubinFilter(T) template class PCL_EXPORTS pcl::multigpu::GabrielTaubinFilter<T>;
