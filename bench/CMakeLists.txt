find_package (OpenMP REQUIRED COMPONENTS CXX)
find_package (nanoflann QUIET)

add_executable (knn knn.cpp)
target_link_libraries (knn PRIVATE pcl_multigpu::pcl_multigpu OpenMP::OpenMP_CXX)
if (TARGET nanoflann::nanoflann)
  target_link_libraries (knn PRIVATE nanoflann::nanoflann)
endif ()

find_package (PCL 1.10 REQUIRED COMPONENTS common io search kdtree features segmentation filters)
add_executable (pcl_consumers pcl_consumers.cpp)
target_link_libraries (pcl_consumers PRIVATE pcl_multigpu::pcl_multigpu pcl_io pcl_segmentation pcl_filters OpenMP::OpenMP_CXX)

find_package (CGAL QUIET)
find_package (TBB QUIET)
if (CGAL_FOUND)
  add_executable (normals normals.cpp)
  target_link_libraries (normals PRIVATE pcl_multigpu::pcl_multigpu CGAL::CGAL OpenMP::OpenMP_CXX)
  if (TARGET TBB::tbb)
    target_link_libraries (normals PRIVATE TBB::tbb)
    target_compile_definitions (normals PRIVATE CGAL_LINKED_WITH_TBB)
  endif ()
else ()
  message (STATUS "bench/normals needs CGAL (libcgal-dev): not built")
endif ()

add_executable (smoothing smoothing.cpp)
target_link_libraries (smoothing PRIVATE pcl_multigpu::pcl_multigpu pcl_surface pcl_search OpenMP::OpenMP_CXX)

add_executable (icp icp.cpp)
target_link_libraries (icp PRIVATE pcl_multigpu::pcl_multigpu OpenMP::OpenMP_CXX)

add_executable (geodesic geodesic.cpp)
target_link_libraries (geodesic PRIVATE pcl_multigpu::pcl_multigpu OpenMP::OpenMP_CXX)

add_executable (segmentation segmentation.cpp)
target_link_libraries (segmentation PRIVATE pcl_multigpu::pcl_multigpu)

add_executable (scaling scaling.cpp scaling_mpi.cpp) # scaling_mpi.cpp: --mpi, compiled empty without MPI
target_link_libraries (scaling PRIVATE pcl_multigpu::pcl_multigpu OpenMP::OpenMP_CXX)

find_package (PCL 1.10 REQUIRED COMPONENTS common io registration filters)
add_executable (icp_modes icp_modes.cpp)
target_link_libraries (icp_modes PRIVATE pcl_multigpu::pcl_multigpu pcl_io pcl_registration pcl_filters)

add_executable (staging staging.cpp)
target_link_libraries (staging PRIVATE pcl_multigpu::engine OpenMP::OpenMP_CXX)

add_executable (partitioned partitioned.cpp)
target_link_libraries (partitioned PRIVATE pcl_multigpu::pcl_multigpu OpenMP::OpenMP_CXX)
