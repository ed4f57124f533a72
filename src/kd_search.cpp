// Explicit instantiation of MultiGpuKdSearch for PCL's xyz point types.
#include <pcl/impl/instantiate.hpp>
#include <pcl/point_types.h>

#include "pcl/multigpu/kd_search.h"

#ifndef PCL_NO_PRECOMPILE
#include "pcl/multigpu/impl/kd_search.hpp"
PCL_INSTANTIATE (MultiGpuKdSearch, PCL_XYZ_POINT_TYPES)
#endif
