find_package (GTest REQUIRED)

add_executable (test_runtime test_runtime.cpp)
target_link_libraries (test_runtime PRIVATE pcl_multigpu::engine GTest::gtest GTest::gtest_main)
add_executable (test_knn test_knn.cpp)
target_link_libraries (test_knn PRIVATE pcl_multigpu::engine GTest::gtest GTest::gtest_main)

# Each suite runs twice: its CPU cases for CI, its CUDA cases under the label gpu (device machine only).
foreach (suite test_runtime test_knn)
  add_test (NAME ${suite}_cpu COMMAND ${suite} --gtest_filter=-*cuda*:*Cuda*)
  add_test (NAME ${suite}_gpu COMMAND ${suite} --gtest_filter=*cuda*:*Cuda*)
  set_tests_properties (${suite}_gpu PROPERTIES LABELS gpu)
endforeach ()

# find_package(pcl_multigpu) from an installed tree, as a user's project does.
add_test (NAME install_downstream COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/install_downstream.sh ${PROJECT_BINARY_DIR} ${PROJECT_SOURCE_DIR})

find_package (PCL 1.10 REQUIRED COMPONENTS common io search kdtree features segmentation surface registration)
find_package (OpenMP REQUIRED COMPONENTS CXX)
add_executable (test_kd_search test_kd_search.cpp)
target_link_libraries (test_kd_search PRIVATE pcl_multigpu::pcl_multigpu pcl_io pcl_segmentation pcl_surface OpenMP::OpenMP_CXX
                       GTest::gtest GTest::gtest_main)
add_test (NAME test_kd_search_cpu COMMAND test_kd_search --gtest_filter=-*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
add_test (NAME test_kd_search_gpu COMMAND test_kd_search --gtest_filter=*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
set_tests_properties (test_kd_search_gpu PROPERTIES LABELS gpu)

add_executable (test_normals test_normals.cpp)
target_link_libraries (test_normals PRIVATE pcl_multigpu::pcl_multigpu pcl_io GTest::gtest GTest::gtest_main)
add_test (NAME test_normals_cpu COMMAND test_normals --gtest_filter=-*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
add_test (NAME test_normals_gpu COMMAND test_normals --gtest_filter=*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
set_tests_properties (test_normals_gpu PROPERTIES LABELS gpu)

add_executable (test_orientation test_orientation.cpp)
target_link_libraries (test_orientation PRIVATE pcl_multigpu::engine GTest::gtest GTest::gtest_main)
add_test (NAME test_orientation_cpu COMMAND test_orientation --gtest_filter=-*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
add_test (NAME test_orientation_gpu COMMAND test_orientation --gtest_filter=*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
set_tests_properties (test_orientation_gpu PROPERTIES LABELS gpu)

add_executable (test_registration test_registration.cpp)
target_link_libraries (test_registration PRIVATE pcl_multigpu::pcl_multigpu pcl_io GTest::gtest GTest::gtest_main)
add_test (NAME test_registration_cpu COMMAND test_registration --gtest_filter=-*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
add_test (NAME test_registration_gpu COMMAND test_registration --gtest_filter=*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
set_tests_properties (test_registration_gpu PROPERTIES LABELS gpu)
