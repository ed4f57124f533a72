// Explicit instantiation of GabrielTaubinFilter for PCL's xyz point types.
#include <pcl/impl/instantiate.hpp>
#include <pcl/point_types.h>

#include "pcl/multigpu/gabriel_taubin_filter.h"

#ifndef PCL_NO_PRECOMPILE
#include "pcl/multigpu/impl/gabriel_taubin_filter.hpp"
PCL_INSTANTIATE (GabrielTaubinFilter, PCL_XYZ_POINT_TYPES)
#endif
