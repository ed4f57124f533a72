find_package (GTest REQUIRED)
find_package (OpenMP REQUIRED COMPONENTS CXX)
find_package (PCL 1.10 REQUIRED COMPONENTS common io search kdtree features segmentation surface registration)

# One gtest suite per area. Each is registered twice: its CPU cases for CI, and its CUDA cases under the
# label gpu (they need the device machine; without a GPU they skip). Each has a time limit, about five times
# its longest run on two cores (test_registration_cpu, ~120 s): a case that hangs fails there, with the
# suite's output up to its "[ RUN ]" line, instead of holding the whole run until CI's own limit.
set (PCL_MULTIGPU_SUITE_TIMEOUT 600 CACHE STRING "ctest time limit of each gtest suite, in seconds")
function (pcl_multigpu_suite name)
  add_executable (${name} ${name}.cpp)
  target_link_libraries (${name} PRIVATE ${ARGN} GTest::gtest GTest::gtest_main)
  add_test (NAME ${name}_cpu COMMAND ${name} --gtest_filter=-*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
  add_test (NAME ${name}_gpu COMMAND ${name} --gtest_filter=*cuda*:*Cuda* WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
  set_tests_properties (${name}_cpu PROPERTIES TIMEOUT ${PCL_MULTIGPU_SUITE_TIMEOUT})
  set_tests_properties (${name}_gpu PROPERTIES LABELS gpu TIMEOUT ${PCL_MULTIGPU_SUITE_TIMEOUT})
endfunction ()

pcl_multigpu_suite (test_runtime pcl_multigpu::engine OpenMP::OpenMP_CXX)
pcl_multigpu_suite (test_knn pcl_multigpu::engine)
pcl_multigpu_suite (test_partition pcl_multigpu::engine)
pcl_multigpu_suite (test_orientation pcl_multigpu::engine)
pcl_multigpu_suite (test_kd_search pcl_multigpu::pcl_multigpu pcl_io pcl_segmentation pcl_surface OpenMP::OpenMP_CXX)
pcl_multigpu_suite (test_normals pcl_multigpu::pcl_multigpu pcl_io)
pcl_multigpu_suite (test_registration pcl_multigpu::pcl_multigpu pcl_io)
pcl_multigpu_suite (test_smoothing pcl_multigpu::pcl_multigpu)
pcl_multigpu_suite (test_geodesic pcl_multigpu::pcl_multigpu)
pcl_multigpu_suite (test_distributed_search pcl_multigpu::pcl_multigpu)

# MPI programs (label mpi; built with PCL_MULTIGPU_WITH_MPI only): pcl_multigpu_mpi_suite (name target)
# registers ${name}_np1 .. ${name}_np4, each running the built target under mpiexec with that many ranks
# (--oversubscribe: more ranks than cores, as on CI's two). The target (an executable with its own main,
# e.g. an MpiSession) is to exit non-zero on every rank when a test failed on any.
if (PCL_MULTIGPU_WITH_MPI)
  function (pcl_multigpu_mpi_suite name target)
    foreach (np 1 2 3 4)
      add_test (NAME ${name}_np${np}
                COMMAND ${MPIEXEC_EXECUTABLE} ${MPIEXEC_NUMPROC_FLAG} ${np} --oversubscribe ${MPIEXEC_PREFLAGS}
                        $<TARGET_FILE:${target}> ${MPIEXEC_POSTFLAGS}
                WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
      # Open MPI 4.1 refuses to start as root (containers, CI) unless both OMPI_ALLOW_RUN_AS_ROOT variables
      # are set; they do nothing for other users. Shared-memory messages go without CMA's single copy
      # (process_vm_readv), which a container's seccomp profile may refuse ("Read -1, expected N, errno = 1",
      # open-mpi/ompi#4948): one more copy, and no dependence on the container's ptrace rights.
      set_tests_properties (${name}_np${np} PROPERTIES LABELS mpi TIMEOUT 300 ENVIRONMENT
        "OMPI_ALLOW_RUN_AS_ROOT=1;OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1;OMPI_MCA_btl_vader_single_copy_mechanism=none")
    endforeach ()
  endfunction ()

  add_executable (test_mpi test_mpi.cpp)
  target_link_libraries (test_mpi PRIVATE pcl_multigpu::engine MPI::MPI_CXX GTest::gtest)
  pcl_multigpu_mpi_suite (test_mpi test_mpi)
  add_executable (test_mpi_knn test_mpi_knn.cpp)
  target_link_libraries (test_mpi_knn PRIVATE pcl_multigpu::engine MPI::MPI_CXX GTest::gtest)
  pcl_multigpu_mpi_suite (test_mpi_knn test_mpi_knn)
  add_executable (test_mpi_search test_mpi_search.cpp)
  target_link_libraries (test_mpi_search PRIVATE pcl_multigpu::pcl_multigpu MPI::MPI_CXX GTest::gtest)
  pcl_multigpu_mpi_suite (test_mpi_search test_mpi_search)
endif ()

# find_package(pcl_multigpu) from an installed tree, as a user's project does.
add_test (NAME install_downstream COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/install_downstream.sh ${PROJECT_BINARY_DIR} ${PROJECT_SOURCE_DIR})
set_tests_properties (install_downstream PROPERTIES TIMEOUT ${PCL_MULTIGPU_SUITE_TIMEOUT})

# The tools' tests, CPU only (PCL_MULTIGPU_DEVICES=cpu), so that they run in CI's ctest -LE gpu.
if (PCL_MULTIGPU_BUILD_EXAMPLES)
  find_package (Python3 COMPONENTS Interpreter)
  # A test of the tools run by a Python script of test/tools/ (the tools' folder and a work folder as its
  # arguments), labelled tools, CPU only. Not skipped in silence where python3 is missing: it fails, saying so.
  function (pcl_multigpu_tool_test name script timeout)
    if (Python3_Interpreter_FOUND)
      add_test (NAME ${name}
                COMMAND ${Python3_EXECUTABLE} ${CMAKE_CURRENT_SOURCE_DIR}/tools/${script} $<TARGET_FILE_DIR:pcl_mg_knn>
                        ${CMAKE_CURRENT_BINARY_DIR}/${name}_work)
    else ()
      message (WARNING "python3 not found: the test ${name} will fail until it is installed")
      add_test (NAME ${name} COMMAND sh -c "echo '${name} needs python3, which CMake did not find' >&2; exit 1")
    endif ()
    set_tests_properties (${name} PROPERTIES LABELS tools TIMEOUT ${timeout} ENVIRONMENT PCL_MULTIGPU_DEVICES=cpu ${ARGN})
  endfunction ()

  # The six tools against a generated matrix of bad files, bad flags and failing writes (issue 33): every bad
  # case exits 1 with one line on stderr, no signal, no hang, the input and an earlier output unchanged;
  # about two minutes on two cores.
  pcl_multigpu_tool_test (tools_matrix tool_matrix.py 900)
  # pcl_mg_render (issue 30) renders small generated clouds and the PNGs are checked: size, not blank, the
  # expected colours; and its bad-input lines. Skipped (77) only where it cannot run: no xvfb-run and no X
  # display (scripts/test asks setup-deps for xvfb), or the tool not built (PCL without visualization).
  pcl_multigpu_tool_test (tools_render render_test.py 300 SKIP_RETURN_CODE 77)
  # The progress bars (issue 30, examples/tool_progress.h): redirected, the tools print their stage lines
  # alone (no '\r', no bar frame); under a pseudo-terminal every stage of more than two seconds draws its
  # bar, at most ten frames a second; about 40 s on two cores.
  pcl_multigpu_tool_test (tools_progress progress_test.py 300)
  # The tools under mpirun (issue 29, examples/tool_mpi.h): the rows digest of 2 and 3 ranks equals the run
  # alone's, and the normals', ICP's and smoothing's outputs are its bytes; errors every rank meets are told
  # once, a rank's own error names it, and a rank that fails inside the collective work ends the job; about
  # 50 s on two cores.
  if (PCL_MULTIGPU_WITH_MPI)
    pcl_multigpu_tool_test (tools_mpi mpi_test.py 600)
    set_property (TEST tools_mpi APPEND PROPERTY LABELS mpi)
    set_property (TEST tools_mpi APPEND PROPERTY ENVIRONMENT MPIEXEC=${MPIEXEC_EXECUTABLE})
  endif ()
endif ()
