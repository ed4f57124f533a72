/** \file cuda_check.cuh
 *  \brief Checking every CUDA call and launch (nvcc-only translation units). */
#pragma once

#include <cuda_runtime.h>

#include "pcl_multigpu/runtime/error.h"

/** \brief Evaluate a CUDA runtime call; throw DeviceError with the call, file:line and message on failure. */
#define PCL_MULTIGPU_CUDA_CHECK(call)                                                                      \
  do {                                                                                                     \
    const cudaError_t pcl_mg_err_ = (call);                                                                \
    if (pcl_mg_err_ != cudaSuccess) {                                                                      \
      (void) cudaGetLastError ();                                                                          \
      throw ::pcl::multigpu::DeviceError (#call, __FILE__, __LINE__,                                       \
                                          std::string (cudaGetErrorName (pcl_mg_err_)) + ": " +            \
                                              cudaGetErrorString (pcl_mg_err_));                           \
    }                                                                                                      \
  } while (0)

/** \brief Check the launch just made (configuration errors, and earlier asynchronous faults). */
#define PCL_MULTIGPU_CUDA_CHECK_LAUNCH(name) PCL_MULTIGPU_CUDA_CHECK (cudaPeekAtLastError ())
