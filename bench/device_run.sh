#!/usr/bin/env bash
# Everything the GPU machine should run, in one device call (its working tree is this checkout).
# Here:   cmake --build build && ../shared/tools/device-bundle .devrun/b.tar.xz build/bin/{test_runtime,test_knn,\
#           test_kd_search,test_normals,test_orientation,test_registration,test_smoothing,test_geodesic,knn,\
#           pcl_consumers,normals,smoothing,icp,geodesic,segmentation,scaling}
#         and copy the scans the tests read into .devrun/data (pcl/{table_scene_mug_stereo_textured,milk,bun0,bun4}.pcd,
#         bunny/{bun000,bun045}.ply, models/{kitten.xyz,building.ply}, velodyne/*); carry [".devrun"].
# There:  bash bench/device_run.sh .devrun/b.tar.xz STEP...   (steps: tests quick knn sweep big consumers smooth icp icpfast
#         icppeer4m smoothlanes smoothprofile knn10 geodesic geodesicsweep geodesicplain geodesic10m segment normals
#         normalsfast normalsmorton smoothab core slim segslim segmentoff scaling confirm strided memory;
#         default: tests knn sweep big consumers smooth icp geodesic)
# Logs go to $OUT/<step>.txt; a summary is printed last.
set -uo pipefail
bundle=$1
shift
steps=${*:-tests knn sweep big consumers smooth icp geodesic}
root=$PWD
tar xJf "$bundle" -C /tmp
mkdir -p /tmp/shared /tmp/w
ln -sfn "$root/.devrun/data" /tmp/shared/data # tests look for ../shared/data
B=/tmp/bundle/run
out=${OUT:-/tmp/out}
mkdir -p "$out"
cd /tmp/w
# Shared by core, slim and segmentoff: the pass at Table 2's size, 50 iterations, with each lanes setting given;
# test_smoothing with every knob on; test_geodesic; the 173k and 2M segmentation traced (its log: $1).
lanes50 () {
  for g in "$@"; do
    echo "== PCL_MULTIGPU_SMOOTH_LANES=$g"
    PCL_MULTIGPU_SMOOTH_LANES=$g $B smoothing --devices cuda:0 --iterations 50 --no-mls 2>&1 | grep -E "build|smoothing:|total"
  done
}
knob_tests () {
  PCL_MULTIGPU_SMOOTH_ENCODE=1 PCL_MULTIGPU_GABRIEL_WARP=1 PCL_MULTIGPU_SMOOTH_LANES=-4 $B test_smoothing --gtest_filter='*cuda*' > "$out/test_smoothing_knobs.txt" 2>&1
  echo "== test_smoothing_knobs"; grep -E "^\[  (PASSED|FAILED) " "$out/test_smoothing_knobs.txt" | head -6
  grep -A4 -m2 "Failure" "$out/test_smoothing_knobs.txt" | head -10
}
geodesic_tests () {
  $B test_geodesic --gtest_filter='*cuda*' > "$out/test_geodesic.txt" 2>&1
  echo "== test_geodesic"; grep -E "^\[  (PASSED|FAILED) " "$out/test_geodesic.txt" | head -6; grep -A4 -m2 "Failure" "$out/test_geodesic.txt" | head -10
}
segment_traced () {
  PCL_MULTIGPU_TRACE=1 $B segmentation --devices cuda:0 --sizes 173000,2000000 > "$out/$1" 2>&1
  grep -vE "WARNING|^\[pcl_multigpu\]" "$out/$1" | tail -4
  grep -E "level\(s\) from here\)|merge step's|digest" "$out/$1" | tail -18
}
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader | tee "$out/gpu.txt"
for s in $steps; do
  case $s in
  tests)
    # One log per suite (gzipped, so that they come back), the verdicts and the first failures printed.
    $B test_runtime > "$out/test_runtime.txt" 2>&1
    for t in test_knn test_kd_search test_normals test_orientation test_registration test_smoothing test_geodesic; do
      $B $t --gtest_filter='*cuda*' > "$out/$t.txt" 2>&1
    done
    for t in test_runtime test_knn test_kd_search test_normals test_orientation test_registration test_smoothing test_geodesic; do
      echo "== $t"; grep -E "^\[  (PASSED|FAILED) " "$out/$t.txt" | head -6; grep -A4 -m2 "Failure" "$out/$t.txt" | head -10
      gzip -f "$out/$t.txt"
    done ;;
  quick)
    $B knn --workloads q1,self --repeat 1 --check 50 > "$out/quick.txt" 2>&1
    grep -E "^(q1|q2|q3|self|pcl_multigpu)|rror" "$out/quick.txt" ;;
  knn)
    { $B knn --repeat 3 --check 200; $B knn --k 10 --workloads q1 --repeat 3 --check 100;
      $B knn --k 100 --workloads q1 --repeat 3 --check 100; } > "$out/knn.txt" 2>&1
    grep -E "^(q1|q2|q3|self|pcl_multigpu)" "$out/knn.txt" ;;
  sweep)
    $B knn --sweep --workloads q1 --repeat 1 --check 0 > "$out/sweep.txt" 2>&1
    sed -n '/sweep/,/^$/p' "$out/sweep.txt" ;;
  big)
    { $B knn --n 100000000 --workloads self --repeat 1 --check 20;
      $B knn --n 30000000 --nq 200000000 --workloads q1 --repeat 1 --check 20 --host-results; } > "$out/big.txt" 2>&1
    grep -E "^(q1|self|pcl_multigpu)|rror" "$out/big.txt" ;;
  smooth)
    { $B smoothing --devices cuda:0 --devices cuda:0x2 --no-mls; $B smoothing --n 30000000 --iterations 100 --alpha 0.65 --devices cuda:0 --mls-n 1000000; } > "$out/smooth.txt" 2>&1
    grep -vE "^\s*smoothing +[0-9]+%|WARNING" "$out/smooth.txt" | tail -24 ;;
  smoothlanes)
    # Lanes a point in the smoothing passes (PCL_MULTIGPU_SMOOTH_LANES; 4, the default; 1: a thread a point;
    # 0: the same reading its row 16 bytes a load, 4 lanes' sums; -1: that with one running sum), Table 2's size.
    for g in 0 -1 1 4; do
      echo "== PCL_MULTIGPU_SMOOTH_LANES=$g"
      PCL_MULTIGPU_SMOOTH_LANES=$g $B smoothing --devices cuda:0 --iterations 50 --no-mls 2>&1 | grep -vE "^\s*smoothing +[0-9]+%|WARNING" | tail -4
    done > "$out/smoothlanes.txt" 2>&1
    for g in 0 4 8; do # the tests (double reference, devices bit for bit) with each
      echo "== test_smoothing, PCL_MULTIGPU_SMOOTH_LANES=$g"
      PCL_MULTIGPU_SMOOTH_LANES=$g $B test_smoothing --gtest_filter='*cuda*' 2>&1 | grep -E "^\[  (PASSED|FAILED) |Failure" -A3 | head -8
    done >> "$out/smoothlanes.txt" 2>&1
    cat "$out/smoothlanes.txt" ;;
  smoothprofile)
    # Where the pass's time goes (the counts in NOTES-smoothing do not explain 8.9 ms): Nsight Compute on a
    # few passes at 10M points, if the machine has it.
    NCU=$(command -v ncu || ls /usr/local/cuda/bin/ncu 2>/dev/null || true)
    if [ -n "$NCU" ]; then
      for g in 0 1; do
        PCL_MULTIGPU_SMOOTH_LANES=$g "$NCU" --target-processes all --kernel-name regex:pass --launch-skip 4 --launch-count 1 --section SpeedOfLight \
          --section MemoryWorkloadAnalysis --section WarpStateStats --section Occupancy \
          /tmp/bundle/run smoothing --devices cuda:0 --n 10000000 --iterations 3 --no-mls > "$out/smoothprofile_$g.txt" 2>&1
        grep -E "Duration|Throughput|Hit Rate|Stall|Occupancy|Warp Cycles|Issued" "$out/smoothprofile_$g.txt" | head -40
      done
    else
      echo "no ncu on this machine"
    fi ;;
  knn10)
    $B knn --k 10 --workloads q1 --repeat 3 --check 100 > "$out/knn10.txt" 2>&1
    grep -E "^(q1|pcl_multigpu)" "$out/knn10.txt" ;;
  geodesic)
    PCL_MULTIGPU_TRACE=1 $B geodesic --n 1000000 --batches 1,100,10000 --deltas 4,8,16,32 --batch-landmarks 0 --many 1000 > "$out/geodesic.txt" 2>&1
    grep -E "^(geodesic|search|  batch)|rror|geodesic paths:" "$out/geodesic.txt" ;;
  geodesicsweep)
    # The batch engine's bucket width (mean edges) for 10,000 graph paths, Euclidean and with 32 landmarks.
    for d in 0.25 0.5 1 2; do
      echo "== PCL_MULTIGPU_SSSP_BATCH_DELTA=$d"
      PCL_MULTIGPU_SSSP_BATCH_DELTA=$d $B geodesic --n 1000000 --batches 1 --deltas 16 --landmarks 32 2>&1 | grep -E "graph paths|rror"
    done > "$out/geodesicsweep.txt" 2>&1
    for bs in 128 512; do # the blocks' size, with the many-to-many distances of 1,000 points
      echo "== PCL_MULTIGPU_SSSP_BLOCK=$bs"
      PCL_MULTIGPU_SSSP_BLOCK=$bs $B geodesic --n 1000000 --batches 1 --deltas 16 --landmarks 32 --many 1000 2>&1 | grep -E "graph paths|distancesBetween|rror"
    done >> "$out/geodesicsweep.txt" 2>&1
    cat "$out/geodesicsweep.txt" ;;
  geodesicplain)
    $B geodesic --n 1000000 --batches 10000 --deltas 16 --landmarks 0 --batch-landmarks 0 > "$out/geodesicplain.txt" 2>&1
    grep -E "^(geodesic|search|  batch)|rror" "$out/geodesicplain.txt" ;;
  geodesic10m)
    # Issue 9's 10M-point batches (1, 100, 10,000), without the search section (its host Dijkstra checks
    # at 10M ran run 20's call past its limit). A call of its own, limit 600 s; traced on stderr.
    PCL_MULTIGPU_TRACE=1 $B geodesic --n 10000000 --batches 1,100,10000 --no-search > "$out/geodesic10m.txt" 2>&1
    grep -E "^(geodesic|search|  batch)|rror" "$out/geodesic10m.txt" ;;
  icp)
    { $B icp --devices cuda:0 --devices cuda:0x2 --peer-sizes 1000000; } > "$out/icp.txt" 2>&1
    grep -E "^(icp|  per|peers)|rror" "$out/icp.txt" ;;
  icpfast)
    { $B icp --devices cuda:0 --no-peers; $B icp --devices cuda:0 --iterations 20 --no-peers; } > "$out/icpfast.txt" 2>&1
    grep -E "^(icp|  per)|rror" "$out/icpfast.txt" ;;
  icppeer4m)
    $B icp --devices cuda:0 --peer-sizes 4000000 > "$out/icppeer4m.txt" 2>&1
    grep -E "^(icp|  per|peers)|rror" "$out/icppeer4m.txt" ;;
  normals)
    $B normals --devices cuda:0 --n 30000000 --cgal-n 3000000 --repeat 3 > "$out/normals.txt" 2>&1
    grep -vE "WARNING" "$out/normals.txt" | tail -9 ;;
  normalsfast)
    $B normals --devices cuda:0 --n 30000000 --cgal-n 3000000 --repeat 3 --no-peers > "$out/normalsfast.txt" 2>&1
    grep -vE "WARNING" "$out/normalsfast.txt" | tail -8 ;;
  normalsmorton)
    $B normals --devices cuda:0 --n 30000000 --cgal-n 3000000 --repeat 3 --no-peers --morton > "$out/normalsmorton.txt" 2>&1
    grep -vE "WARNING" "$out/normalsmorton.txt" | sed -n 1,10p ;;
  smoothab)
    # The row-load passes (lanes 0: a thread a point; -4: four lanes, interleaved rows) against 4 lanes
    # (the default) at Table 2's size (50 iterations), the tests with them, then Table 2's whole run (500
    # iterations) with lanes 0 and with -4.
    # Also the warp encoder (PCL_MULTIGPU_SMOOTH_ENCODE=1: the build's "exchange plan" is mostly the encode).
    for g in 0 -4 4; do
      echo "== PCL_MULTIGPU_SMOOTH_LANES=$g"
      PCL_MULTIGPU_SMOOTH_LANES=$g $B smoothing --devices cuda:0 --iterations 50 --no-mls 2>&1 | grep -E "build|smoothing:|total"
    done > "$out/smoothab.txt" 2>&1
    # And the Gabriel rows from the warp kNN (PCL_MULTIGPU_GABRIEL_WARP=1: the build's "kNN+EGN").
    for v in "PCL_MULTIGPU_SMOOTH_ENCODE=1" "PCL_MULTIGPU_GABRIEL_WARP=1" "PCL_MULTIGPU_SMOOTH_ENCODE=1 PCL_MULTIGPU_GABRIEL_WARP=1"; do
      echo "== PCL_MULTIGPU_SMOOTH_LANES=0 $v" >> "$out/smoothab.txt"
      env PCL_MULTIGPU_SMOOTH_LANES=0 $v $B smoothing --devices cuda:0 --iterations 50 --no-mls 2>&1 | grep -E "build|smoothing:|total" >> "$out/smoothab.txt"
    done
    PCL_MULTIGPU_SMOOTH_ENCODE=1 PCL_MULTIGPU_GABRIEL_WARP=1 PCL_MULTIGPU_SMOOTH_LANES=0 $B test_smoothing --gtest_filter='*cuda*' 2>&1 | grep -E "^\[  (PASSED|FAILED) |Failure" -A3 | head -8 >> "$out/smoothab.txt"
    PCL_MULTIGPU_SMOOTH_LANES=0 $B test_smoothing --gtest_filter='*cuda*' 2>&1 | grep -E "^\[  (PASSED|FAILED) |Failure" -A3 | head -8 >> "$out/smoothab.txt"
    PCL_MULTIGPU_SMOOTH_ENCODE=1 PCL_MULTIGPU_SMOOTH_LANES=-4 $B test_smoothing --gtest_filter='*cuda*' 2>&1 | grep -E "^\[  (PASSED|FAILED) |Failure" -A3 | head -8 >> "$out/smoothab.txt"
    PCL_MULTIGPU_SMOOTH_LANES=-4 $B smoothing --devices cuda:0 --no-mls 2>&1 | grep -vE "^\s*smoothing +[0-9]+%|WARNING" | tail -5 >> "$out/smoothab.txt"
    PCL_MULTIGPU_SMOOTH_LANES=0 $B smoothing --devices cuda:0 --no-mls 2>&1 | grep -vE "^\s*smoothing +[0-9]+%|WARNING" | tail -5 >> "$out/smoothab.txt"
    cat "$out/smoothab.txt" ;;
  core)
    # The least a short device budget should run (tenth session): the three four-lane pass kernels at Table
    # 2's size, the smoothing and geodesic suites with the opt-in knobs, Table 2's whole run with them, the
    # 173k and 2M segmentation traced. Each line's log is kept.
    lanes50 0 -4 4 > "$out/core.txt" 2>&1
    cat "$out/core.txt"
    knob_tests
    echo "== whole run, lanes -4, the warp encoder and Gabriel rows"
    PCL_MULTIGPU_SMOOTH_ENCODE=1 PCL_MULTIGPU_GABRIEL_WARP=1 PCL_MULTIGPU_SMOOTH_LANES=-4 $B smoothing --devices cuda:0 --no-mls > "$out/whole.txt" 2>&1
    grep -vE "^\s*smoothing +[0-9]+%|WARNING" "$out/whole.txt" | tail -6
    geodesic_tests
    segment_traced segment2m.txt
    # Where Table 1's 20.6 ms build goes (issue 8: the host bounding box against the replicas' grid), and
    # the box from the devices instead (PCL_MULTIGPU_DEVICE_BOUNDS=1: its test, then Query1 timed with it).
    $B test_knn --gtest_filter='*Bounds*cuda*' > "$out/test_knn_bounds.txt" 2>&1
    echo "== test_knn bounds"; grep -E "^\[  (PASSED|FAILED) " "$out/test_knn_bounds.txt" | head -4; grep -A4 -m2 "Failure" "$out/test_knn_bounds.txt" | head -10
    for b in 0 1; do
      echo "== knn q1 traced, PCL_MULTIGPU_DEVICE_BOUNDS=$b"
      PCL_MULTIGPU_DEVICE_BOUNDS=$b PCL_MULTIGPU_TRACE=1 $B knn --workloads q1 --repeat 3 --check 20 > "$out/knntrace$b.txt" 2>&1
      grep -E "KnnIndex::build" "$out/knntrace$b.txt" | tail -2; grep -E "^q1" "$out/knntrace$b.txt" | tail -2
    done ;;
  slim)
    # core in about four minutes, the most wanted first: the segmentation traced (its 2M time), the -4
    # and 4 lane passes at Table 2's size, the smoothing tests with every knob on, then test_geodesic.
    segment_traced segment2m.txt
    lanes50 -4 4 > "$out/slim.txt" 2>&1
    cat "$out/slim.txt"
    knob_tests
    geodesic_tests ;;
  strided)
    # Run 26: the rows strided by warps (PCL_MULTIGPU_SMOOTH_STRIDED=1) against each row's pieces
    # consecutive: test_smoothing (the encoder and kernel comparisons include both), Table 2's pass with each.
    $B test_smoothing --gtest_filter='*cuda*' 2>&1 | grep -E "^\[  (PASSED|FAILED) |Failure" -A3 | head -8
    for v in 0 1 0 1; do
      echo "== PCL_MULTIGPU_SMOOTH_STRIDED=$v"
      PCL_MULTIGPU_SMOOTH_STRIDED=$v $B smoothing --devices cuda:0 --iterations 50 --no-mls 2>&1 | grep -E "build|smoothing:"
    done
    for b in 64 256 512; do
      echo "== PCL_MULTIGPU_SMOOTH_BLOCK=$b"
      PCL_MULTIGPU_SMOOTH_BLOCK=$b $B smoothing --devices cuda:0 --iterations 50 --no-mls 2>&1 | grep -E "smoothing:"
    done ;;
  memory)
    # The device memory Table 2 takes (nvidia-smi sampled every 0.2 s, the peak printed): the smoothing
    # bench with the rows strided and not, and bench/scaling's Table 2 alone and after Table 1.
    peak () { # $1 name, then the command
      local name=$1; shift
      (while :; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits >> "$out/mem_$name.txt"; sleep 0.2; done) &
      local m=$!
      "$@" > "$out/run_$name.txt" 2>&1; local rc=$?
      kill $m; wait $m 2> /dev/null
      echo "== $name: rc $rc, peak $(sort -n "$out/mem_$name.txt" | tail -1) MiB"; grep -E "smoothing:|failed|error" "$out/run_$name.txt" | head -3
    }
    peak strided1 env PCL_MULTIGPU_SMOOTH_STRIDED=1 $B smoothing --devices cuda:0 --iterations 2 --no-mls
    peak strided0 env PCL_MULTIGPU_SMOOTH_STRIDED=0 $B smoothing --devices cuda:0 --iterations 2 --no-mls
    peak scaling_smooth $B scaling --tables smooth --iterations 2 --devices cuda:0
    peak scaling_both $B scaling --tables knn,smooth --iterations 2 --repeat 1 --devices cuda:0 ;;
  confirm)
    # Run 25's last call (~95 s): the suites the fifteenth session changed, Table 2's whole run with the
    # defaults, and the 173k / 2M segmentation twice, traced (digests).
    for t in test_knn test_smoothing test_geodesic test_normals; do
      echo "== $t"; $B $t --gtest_filter='*cuda*' 2>&1 | grep -E "^\[  (PASSED|FAILED) |Failure" -A3 | head -5
    done
    echo "== whole run"
    $B smoothing --devices cuda:0 --no-mls 2>&1 | grep -vE "^\s*smoothing +[0-9]+%|WARNING" | tail -5 | grep -E "build|smoothing:|total"
    for r in 1 2; do
      PCL_MULTIGPU_TRACE=1 $B segmentation --devices cuda:0 --sizes 173000,2000000 2>&1 | grep -E "digest|^ +[0-9]+ +[0-9]+ "
    done ;;
  segslim)
    # The least for issue 10: the 173k and 2M segmentation traced (digests, times), then test_geodesic cuda.
    segment_traced segment2m.txt
    geodesic_tests ;;
  segmentoff)
    # core's segmentation again with every pair of salient points measured (the grouping before 44d8818).
    PCL_MULTIGPU_SALIENT_BOUNDS=0 segment_traced segmentoff.txt ;;
  segment)
    $B segmentation --devices cuda:0 --sizes 2600,4700,10400,43000,173000,2000000 > "$out/segment.txt" 2>&1
    grep -vE "WARNING" "$out/segment.txt" | tail -9 ;;
  scaling)
    # Issue 8's tables over the pools bench/scaling picks (every GPU count up to the cards present; on one
    # card cuda:0, cuda:0x2, cuda:0x4), every pool's results compared with the first's bit for bit.
    NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1 $B scaling > "$out/scaling.txt" 2>&1
    echo "rc $?" >> "$out/scaling.txt"
    grep -vE "WARNING|no CUDA device" "$out/scaling.txt" ;;
  consumers)
    $B pcl_consumers --sizes 1000000,4000000 --repeat 3 --data /tmp/shared/data > "$out/consumers.txt" 2>&1
    tail -4 "$out/consumers.txt" ;;
  esac
done
