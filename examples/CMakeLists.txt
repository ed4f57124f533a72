find_package (PCL 1.10 REQUIRED COMPONENTS common io search kdtree)
find_package (OpenMP REQUIRED COMPONENTS CXX)
add_executable (pcl_mg_knn pcl_mg_knn.cpp)
target_link_libraries (pcl_mg_knn PRIVATE pcl_multigpu::pcl_multigpu pcl_io OpenMP::OpenMP_CXX)
