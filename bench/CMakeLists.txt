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
