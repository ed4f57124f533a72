// Explicit instantiation of MultiGpuNormalEstimation for the point types PCL instantiates
// pcl::NormalEstimation with (features/src/normal_3d.cpp).
#include <pcl/impl/instantiate.hpp>
#include <pcl/point_types.h>

#include "pcl/multigpu/normal_estimation.h"

#ifndef PCL_NO_PRECOMPILE
#include "pcl/multigpu/impl/normal_estimation.hpp"
PCL_INSTANTIATE_PRODUCT (MultiGpuNormalEstimation,
                         ((pcl::PointSurfel)(pcl::PointXYZ)(pcl::PointXYZI)(pcl::PointXYZRGB)(pcl::PointXYZRGBA)(pcl::PointNormal))
                         ((pcl::Normal)(pcl::PointNormal)(pcl::PointXYZRGBNormal)))
#endif
