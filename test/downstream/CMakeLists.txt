# A tiny project that uses an installed pcl_multigpu the way a user's project would.
cmake_minimum_required (VERSION 3.18)
project (pcl_multigpu_downstream LANGUAGES C CXX)
set (CMAKE_CXX_STANDARD 17)
find_package (pcl_multigpu REQUIRED)
add_executable (downstream main.cpp)
target_link_libraries (downstream PRIVATE pcl_multigpu::pcl_multigpu)
