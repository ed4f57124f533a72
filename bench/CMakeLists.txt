find_package (OpenMP REQUIRED COMPONENTS CXX)
find_package (nanoflann QUIET)

add_executable (knn knn.cpp)
target_link_libraries (knn PRIVATE pcl_multigpu::pcl_multigpu OpenMP::OpenMP_CXX)
if (TARGET nanoflann::nanoflann)
  target_link_libraries (knn PRIVATE nanoflann::nanoflann)
endif ()
