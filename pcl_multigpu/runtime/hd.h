/** \file hd.h
 *  \brief PCL_MULTIGPU_HD marks functions compiled for both the host and the device. */
#pragma once

#if defined(__CUDACC__)
/** \brief `__host__ __device__` under nvcc, nothing otherwise. */
#define PCL_MULTIGPU_HD __host__ __device__ __forceinline__
#else
#define PCL_MULTIGPU_HD inline
#endif
