cmake_minimum_required (VERSION 3.18)
# C is enabled because PCL's io component pulls in VTK, whose CMake config needs it (MPI::MPI_C).
project (pcl_multigpu VERSION 0.1.0 LANGUAGES C CXX)

set (CMAKE_CXX_STANDARD 17)
set (CMAKE_CXX_STANDARD_REQUIRED ON)
set (CMAKE_CXX_EXTENSIONS OFF)
set (CMAKE_POSITION_INDEPENDENT_CODE ON)
if (NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set (CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif ()

include (CheckLanguage)
include (GNUInstallDirs)
check_language (CUDA)
if (CMAKE_CUDA_COMPILER)
  set (_cuda_default ON)
else ()
  set (_cuda_default OFF)
endif ()
option (PCL_MULTIGPU_WITH_CUDA "Build the CUDA backend" ${_cuda_default})
option (PCL_MULTIGPU_BUILD_TESTS "Build the tests" ON)
option (PCL_MULTIGPU_BUILD_BENCH "Build the benchmarks" ON)
option (PCL_MULTIGPU_BUILD_EXAMPLES "Build the example tools" ON)

if (PCL_MULTIGPU_WITH_CUDA)
  if (NOT CMAKE_CUDA_COMPILER)
    message (FATAL_ERROR "PCL_MULTIGPU_WITH_CUDA is ON but no CUDA compiler was found")
  endif ()
  if (NOT DEFINED CMAKE_CUDA_ARCHITECTURES)
    set (CMAKE_CUDA_ARCHITECTURES "80;86;89;90" CACHE STRING "CUDA architectures (A100, RTX 30xx, RTX 40xx, H100)")
  endif ()
  enable_language (CUDA)
  set (CMAKE_CUDA_STANDARD 17)
  set (CMAKE_CUDA_STANDARD_REQUIRED ON)
  find_package (CUDAToolkit REQUIRED)
  set (PCL_MULTIGPU_WITH_CUDA_VALUE 1)
else ()
  set (PCL_MULTIGPU_WITH_CUDA_VALUE 0)
endif ()
message (STATUS "pcl_multigpu: CUDA backend ${PCL_MULTIGPU_WITH_CUDA}")

find_package (OpenMP REQUIRED COMPONENTS CXX)
find_package (Threads REQUIRED)
find_package (Boost 1.65 REQUIRED) # headers only: Boost.Graph's max-flow in segmentation/boundary_cut.cpp

# MPI (optional): runtime/comm_mpi.h, the Communicator of one rank per process, and the mpi tests.
find_package (MPI COMPONENTS CXX)
option (PCL_MULTIGPU_WITH_MPI "Build the MPI communicator (runtime/comm_mpi.h)" ${MPI_CXX_FOUND})
if (PCL_MULTIGPU_WITH_MPI)
  if (NOT MPI_CXX_FOUND)
    message (FATAL_ERROR "PCL_MULTIGPU_WITH_MPI is ON but find_package(MPI COMPONENTS CXX) found no MPI")
  endif ()
  set (PCL_MULTIGPU_WITH_MPI_VALUE 1)
else ()
  set (PCL_MULTIGPU_WITH_MPI_VALUE 0)
endif ()
message (STATUS "pcl_multigpu: MPI communicator ${PCL_MULTIGPU_WITH_MPI}")

configure_file (pcl_multigpu/config.h.in ${PROJECT_BINARY_DIR}/include/pcl_multigpu/config.h @ONLY)

# ------------------------------------------------------------------------------------------------
# The engine: PCL-free C++17 + CUDA.
set (ENGINE_SOURCES
  pcl_multigpu/runtime/error.cpp
  pcl_multigpu/runtime/comm.cpp
  pcl_multigpu/runtime/ghost_exchange.cpp
  pcl_multigpu/runtime/device_pool.cpp
  pcl_multigpu/runtime/staging.cpp
  pcl_multigpu/grid/grid.cpp
  pcl_multigpu/grid/grid_cpu.cpp
  pcl_multigpu/grid/host_grid.cpp
  pcl_multigpu/grid/partition.cpp
  pcl_multigpu/knn/host_knn.cpp
  pcl_multigpu/knn/knn_index.cpp
  pcl_multigpu/knn/knn_cpu.cpp
  pcl_multigpu/knn/partitioned_knn.cpp
  pcl_multigpu/knn/spatial_rows.cpp
  pcl_multigpu/normals/normal_estimation.cpp
  pcl_multigpu/normals/normals_cpu.cpp
  pcl_multigpu/normals/partitioned_normals.cpp
  pcl_multigpu/orientation/normal_orientation.cpp
  pcl_multigpu/orientation/boruvka_cpu.cpp
  pcl_multigpu/orientation/partitioned_orientation.cpp
  pcl_multigpu/smoothing/taubin_smoother.cpp
  pcl_multigpu/smoothing/partitioned_smoother.cpp
  pcl_multigpu/smoothing/smooth_cpu.cpp
  pcl_multigpu/smoothing/gabriel_rows_cpu.cpp
  pcl_multigpu/geodesic/geodesic_distance.cpp
  pcl_multigpu/geodesic/geodesic_path.cpp
  pcl_multigpu/segmentation/host_search.cpp
  pcl_multigpu/segmentation/protrusion.cpp
  pcl_multigpu/segmentation/protrusion_function.cpp
  pcl_multigpu/segmentation/salient_points.cpp
  pcl_multigpu/segmentation/core_region.cpp
  pcl_multigpu/segmentation/protrusion_cut.cpp
  pcl_multigpu/segmentation/boundary_cut.cpp
  pcl_multigpu/segmentation/deeper_level.cpp
  pcl_multigpu/segmentation/merge_step.cpp
  pcl_multigpu/icp/icp_engine.cpp
  pcl_multigpu/icp/icp_cpu.cpp
  pcl_multigpu/icp/partitioned_icp.cpp)
if (PCL_MULTIGPU_WITH_MPI)
  list (APPEND ENGINE_SOURCES pcl_multigpu/runtime/comm_mpi.cpp)
endif ()
if (PCL_MULTIGPU_WITH_CUDA)
  list (APPEND ENGINE_SOURCES pcl_multigpu/runtime/cuda_api.cu pcl_multigpu/grid/grid_cuda.cu pcl_multigpu/knn/knn_cuda.cu
       pcl_multigpu/normals/normals_cuda.cu pcl_multigpu/orientation/boruvka_cuda.cu
       pcl_multigpu/smoothing/gabriel_rows_cuda.cu pcl_multigpu/smoothing/smooth_cuda.cu pcl_multigpu/icp/icp_cuda.cu pcl_multigpu/geodesic/sssp_cuda.cu
       pcl_multigpu/geodesic/sssp_batch_cuda.cu)
else ()
  list (APPEND ENGINE_SOURCES pcl_multigpu/runtime/cuda_api_stub.cpp pcl_multigpu/grid/grid_cuda_stub.cpp
       pcl_multigpu/knn/knn_cuda_stub.cpp pcl_multigpu/normals/normals_stub.cpp
       pcl_multigpu/orientation/boruvka_stub.cpp pcl_multigpu/smoothing/smooth_stub.cpp
       pcl_multigpu/icp/icp_stub.cpp pcl_multigpu/geodesic/sssp_stub.cpp)
endif ()

add_library (pcl_multigpu_engine SHARED ${ENGINE_SOURCES})
add_library (pcl_multigpu::engine ALIAS pcl_multigpu_engine)
set_target_properties (pcl_multigpu_engine PROPERTIES EXPORT_NAME engine OUTPUT_NAME pcl_multigpu_engine
                       VERSION ${PROJECT_VERSION} SOVERSION ${PROJECT_VERSION_MAJOR}.${PROJECT_VERSION_MINOR})
target_include_directories (pcl_multigpu_engine PUBLIC
  $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}>
  $<BUILD_INTERFACE:${PROJECT_BINARY_DIR}/include>
  $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_compile_options (pcl_multigpu_engine PRIVATE
  # -ffp-contract=off: the host rounds every product and sum as the CUDA build (--fmad=false) does.
  $<$<COMPILE_LANGUAGE:CXX>:-Wall -Wextra -ffp-contract=off>
  # --fmad=false: no contraction of a*b+c into FMA, so that distances, dot products and transforms round
  # exactly as on the host (the CPU backend, FLANN, PCL): the same neighbours and distances bit for bit.
  $<$<COMPILE_LANGUAGE:CUDA>:--expt-relaxed-constexpr -lineinfo --fmad=false>)
target_link_libraries (pcl_multigpu_engine PRIVATE OpenMP::OpenMP_CXX Threads::Threads Boost::headers)
if (PCL_MULTIGPU_WITH_MPI)
  # PUBLIC: the installed comm_mpi.h includes <mpi.h> (MPI_Comm is in its signatures).
  target_link_libraries (pcl_multigpu_engine PUBLIC MPI::MPI_CXX)
endif ()
if (PCL_MULTIGPU_WITH_CUDA)
  target_link_libraries (pcl_multigpu_engine PRIVATE CUDA::cudart)
  set_target_properties (pcl_multigpu_engine PROPERTIES CUDA_SEPARABLE_COMPILATION OFF)
endif ()

# ------------------------------------------------------------------------------------------------
# The PCL adapters: drop-in classes, templated on PointT. Never io or visualization (VTK).
find_package (PCL 1.10 REQUIRED COMPONENTS common search kdtree features filters registration)
set (PCL_MULTIGPU_PCL_LIBS pcl_common pcl_search pcl_kdtree pcl_features pcl_filters pcl_registration)
add_library (pcl_multigpu SHARED src/kd_search.cpp src/normal_estimation.cpp src/gabriel_taubin_filter.cpp)
add_library (pcl_multigpu::pcl_multigpu ALIAS pcl_multigpu)
set_target_properties (pcl_multigpu PROPERTIES EXPORT_NAME pcl_multigpu OUTPUT_NAME pcl_multigpu
                       VERSION ${PROJECT_VERSION} SOVERSION ${PROJECT_VERSION_MAJOR}.${PROJECT_VERSION_MINOR}
                       INSTALL_RPATH "$ORIGIN")
target_include_directories (pcl_multigpu PUBLIC
  $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}/include>
  $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_include_directories (pcl_multigpu SYSTEM PUBLIC ${PCL_INCLUDE_DIRS})
target_compile_options (pcl_multigpu PRIVATE -Wall -Wextra)
target_link_libraries (pcl_multigpu PUBLIC pcl_multigpu_engine ${PCL_MULTIGPU_PCL_LIBS})

# ------------------------------------------------------------------------------------------------
# Install and package config: find_package(pcl_multigpu) then link pcl_multigpu::pcl_multigpu.
set_target_properties (pcl_multigpu_engine PROPERTIES INSTALL_RPATH "$ORIGIN")
install (TARGETS pcl_multigpu_engine pcl_multigpu EXPORT pcl_multigpuTargets
  LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}
  ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
  RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
if (PCL_MULTIGPU_WITH_MPI)
  set (_skip_headers "")
else ()
  set (_skip_headers PATTERN comm_mpi.h EXCLUDE) # nothing to link it to
endif ()
install (DIRECTORY pcl_multigpu/ DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/pcl_multigpu
  FILES_MATCHING PATTERN "*.h" ${_skip_headers})
install (FILES ${PROJECT_BINARY_DIR}/include/pcl_multigpu/config.h DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/pcl_multigpu)
install (DIRECTORY include/pcl DESTINATION ${CMAKE_INSTALL_INCLUDEDIR} FILES_MATCHING PATTERN "*.h" PATTERN "*.hpp")
include (CMakePackageConfigHelpers)
set (PCL_MULTIGPU_CMAKE_DIR ${CMAKE_INSTALL_LIBDIR}/cmake/pcl_multigpu)
install (EXPORT pcl_multigpuTargets NAMESPACE pcl_multigpu:: DESTINATION ${PCL_MULTIGPU_CMAKE_DIR})
configure_package_config_file (cmake/pcl_multigpuConfig.cmake.in ${PROJECT_BINARY_DIR}/pcl_multigpuConfig.cmake
  INSTALL_DESTINATION ${PCL_MULTIGPU_CMAKE_DIR})
write_basic_package_version_file (${PROJECT_BINARY_DIR}/pcl_multigpuConfigVersion.cmake COMPATIBILITY SameMinorVersion)
install (FILES ${PROJECT_BINARY_DIR}/pcl_multigpuConfig.cmake ${PROJECT_BINARY_DIR}/pcl_multigpuConfigVersion.cmake
  DESTINATION ${PCL_MULTIGPU_CMAKE_DIR})

# ------------------------------------------------------------------------------------------------
set (CMAKE_RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/bin)
if (PCL_MULTIGPU_BUILD_TESTS)
  enable_testing ()
  add_subdirectory (test)
endif ()
if (PCL_MULTIGPU_BUILD_BENCH)
  add_subdirectory (bench)
endif ()
if (PCL_MULTIGPU_BUILD_EXAMPLES)
  add_subdirectory (examples)
endif ()
