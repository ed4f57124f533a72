find_package (GTest REQUIRED)
find_package (OpenMP REQUIRED COMPONENTS CXX)
find_package (PCL 1.10 REQUIRED COMPONENTS common io search kdtree features segmentation surface registration)

# One gtest suite per area. Each is registered twice: its CPU cases for CI, and its CUDA cases under the
# label gpu (they need the device machine; without a GPU they skip).
function (pcl_multigpu_suite name)
  add_executable (${name} ${name}.cpp)
  target_link_libraries (${name} PRIVATE ${ARGN} GTest::gtest GTest::gtest_main)
  add_test (NAME ${name}_cpu COMMAND ${name} --gtest_filter=-*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
  add_test (NAME ${name}_gpu COMMAND ${name} --gtest_filter=*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
  set_tests_properties (${name}_gpu PROPERTIES LABELS gpu)
endfunction ()

pcl_multigpu_suite (test_runtime pcl_multigpu::engine)
pcl_multigpu_suite (test_knn pcl_multigpu::engine)
pcl_multigpu_suite (test_orientation pcl_multigpu::engine)
pcl_multigpu_suite (test_kd_search pcl_multigpu::pcl_multigpu pcl_io pcl_segmentation pcl_surface OpenMP::OpenMP_CXX)
pcl_multigpu_suite (test_normals pcl_multigpu::pcl_multigpu pcl_io)
pcl_multigpu_suite (test_registration pcl_multigpu::pcl_multigpu pcl_io)
pcl_multigpu_suite (test_smoothing pcl_multigpu::pcl_multigpu)
pcl_multigpu_suite (test_geodesic pcl_multigpu::pcl_multigpu)

# find_package(pcl_multigpu) from an installed tree, as a user's project does.
add_test (NAME install_downstream COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/install_downstream.sh ${PROJECT_BINARY_DIR} ${PROJECT_SOURCE_DIR})
