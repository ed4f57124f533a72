#!/usr/bin/env bash
# Everything the GPU machine should run, in one device call (its working tree is this checkout).
# Here:   cmake --build build && ../shared/tools/device-bundle .devrun/b.tar.xz build/bin/{test_runtime,test_knn,\
#           test_kd_search,test_normals,test_orientation,test_registration,test_smoothing,test_geodesic,knn,\
#           pcl_consumers,normals,smoothing,icp,geodesic,segmentation,scaling,partitioned,test_partition,\
#           test_distributed_search,test_mpi,test_mpi_knn,test_mpi_search,pcl_mg_normals,pcl_mg_smooth}
#         (the steps that use the others: partition, mpi*, normalsranks, smoothranks, outofcore; the carry holds
#         64 MiB: leave out what the steps asked for do not run)
#         and copy the scans the tests read into .devrun/data (pcl/{table_scene_mug_stereo_textured,milk,bun0,bun4}.pcd,
#         bunny/{bun000,bun045}.ply, models/{kitten.xyz,building.ply}, velodyne/*); carry [".devrun"].
# There:  bash bench/device_run.sh .devrun/b.tar.xz STEP...   (steps: tests quick knn sweep big consumers smooth
#         smoothportable icp icpfast icppeer4m knn10 geodesic geodesicplain geodesic10m segment normals normalsfast
#         normalsmorton segslim scaling confirm partition mpi mpiweak mpistrong normalsranks smoothranks table2x4 outofcore; default: tests knn sweep big consumers smooth icp geodesic)
# Variants are flags of the benches (issue 28: only PCL_MULTIGPU_DEVICES and PCL_MULTIGPU_TRACE are read).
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
# Shared by segslim: test_geodesic on CUDA; the 173k and 2M segmentation traced (its log: $1, digests).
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
  smoothportable)
    # Table 2's pass with SmoothArithmetic::Portable (the CPU backend's bits) beside the default (the SFU's 2^x).
    for v in "" --portable "" --portable; do
      echo "== smoothing $v"; $B smoothing --devices cuda:0 --iterations 50 --no-mls $v 2>&1 | grep -E "build|smoothing:"
    done > "$out/smoothportable.txt" 2>&1
    cat "$out/smoothportable.txt" ;;
  knn10)
    $B knn --k 10 --workloads q1 --repeat 3 --check 100 > "$out/knn10.txt" 2>&1
    grep -E "^(q1|pcl_multigpu)" "$out/knn10.txt" ;;
  geodesic)
    PCL_MULTIGPU_TRACE=1 $B geodesic --n 1000000 --batches 1,100,10000 --deltas 4,8,16,32 --batch-landmarks 0 --many 1000 > "$out/geodesic.txt" 2>&1
    grep -E "^(geodesic|search|  batch)|rror|geodesic paths:" "$out/geodesic.txt" ;;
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
  segment)
    $B segmentation --devices cuda:0 --sizes 2600,4700,10400,43000,173000,2000000 > "$out/segment.txt" 2>&1
    grep -vE "WARNING" "$out/segment.txt" | tail -9 ;;
  scaling)
    # Issue 8's tables over the pools bench/scaling picks (every GPU count up to the cards present; on one
    # card cuda:0, cuda:0x2, cuda:0x4), every pool's results compared with the first's bit for bit.
    NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1 $B scaling > "$out/scaling.txt" 2>&1
    echo "rc $?" >> "$out/scaling.txt"
    grep -vE "WARNING|no CUDA device" "$out/scaling.txt" ;;
  partition)
    # Issue 29 on CUDA: the partitioned kNN and radius rows, the distributed PCL search (thread ranks).
    for t in test_partition test_distributed_search; do
      $B $t --gtest_filter='*cuda*' > "$out/$t.txt" 2>&1
      echo "== $t"; grep -E "^\[  (PASSED|FAILED) " "$out/$t.txt" | head -6; grep -A4 -m2 "Failure" "$out/$t.txt" | head -10
    done ;;
  mpi|mpiweak|mpistrong)
    # Issue 29 under mpiexec (bench/mpi_bundle.sh's Open MPI, carried as .devrun/ompi.tar.xz): the MPI
    # suites on the CUDA backend, every rank on the one GPU; then weak / strong scaling of the partitioned
    # self-kNN on 1, 2 and 4 ranks sharing it, 16 / R host threads a rank.
    [ -d /tmp/ompi ] || tar xJf "$root/.devrun/ompi.tar.xz" -C /tmp
    source /tmp/ompi/env.sh
    if [ "$s" = mpi ]; then
      for np in 2 4; do
        for t in test_mpi test_mpi_knn test_mpi_search; do
          PCL_MULTIGPU_DEVICES=cuda OMP_NUM_THREADS=$((16 / np)) mpiexec -np $np --bind-to none $B $t > "$out/${t}_np$np.txt" 2>&1
          echo "== $t np $np: rc $?"; grep -E "PASSED|FAILED|failure|rror" "$out/${t}_np$np.txt" | head -6
        done
      done
    else
      mode=${s#mpi}
      for layout in scattered tiles; do
        for np in 1 2 4; do
          OMP_NUM_THREADS=$((16 / np)) mpiexec -np $np --bind-to none $B scaling --mpi --modes $mode --weak-n 25000000 --strong-n 100000000 \
            --layout $layout --devices cuda:0 > "$out/scaling_${mode}_${layout}_np$np.txt" 2>&1
          echo "== $mode $layout np $np: rc $?"; grep -E "^(strong|weak)" "$out/scaling_${mode}_${layout}_np$np.txt"
        done
      done
      # The shared-memory transport's single copy (CMA), where the machine allows it, against the two copies.
      if [ "$mode" = weak ]; then
        OMPI_MCA_btl_vader_single_copy_mechanism=cma OMP_NUM_THREADS=8 mpiexec -np 2 --bind-to none $B scaling --mpi --modes weak \
          --weak-n 25000000 --devices cuda:0 > "$out/scaling_weak_cma_np2.txt" 2>&1
        echo "== weak scattered np 2, CMA: rc $?"; grep -E "^weak|rror" "$out/scaling_weak_cma_np2.txt" | head -3
      fi
    fi ;;
  normalsranks)
    # Issue 29: normals and their orientation across partitions and ranks on CUDA. The thread-rank and MPI
    # suites; the partitioned oriented normals of one rank beside orientedNormals (30M resident and out of
    # core under 2 GB; 100M under 8 GB, no peer); pcl_mg_normals --demo 20M alone and on 2 ranks sharing
    # the GPU, the two outputs compared byte for byte.
    [ -d /tmp/ompi ] || tar xJf "$root/.devrun/ompi.tar.xz" -C /tmp
    source /tmp/ompi/env.sh
    $B test_distributed_search --gtest_filter='*cuda*' > "$out/test_distributed_search.txt" 2>&1
    echo "== test_distributed_search"; grep -E "^\[  (PASSED|FAILED) " "$out/test_distributed_search.txt" | head -6; grep -A4 -m2 "Failure" "$out/test_distributed_search.txt" | head -10
    for t in test_mpi test_mpi_search; do
      PCL_MULTIGPU_DEVICES=cuda OMP_NUM_THREADS=8 mpiexec -np 2 --bind-to none $B $t > "$out/${t}_np2.txt" 2>&1
      echo "== $t np 2: rc $?"; grep -E "PASSED|FAILED|failure|rror" "$out/${t}_np2.txt" | head -6
    done
    PCL_MULTIGPU_TRACE=1 $B partitioned --n 30000000 --k 16 --oriented 12 --devices cuda:0 --budgets-mb 0,2048 --repeat 1 > "$out/oriented30m.txt" 2>&1
    echo "== oriented 30M: rc $?"; grep -vE "^\[pcl_multigpu\]" "$out/oriented30m.txt"
    PCL_MULTIGPU_TRACE=1 $B partitioned --n 100000000 --k 16 --oriented 12 --devices cuda:0 --budgets-mb 8192 --repeat 0 --no-peer > "$out/oriented100m.txt" 2>&1
    echo "== oriented 100M: rc $?"; grep -vE "^\[pcl_multigpu\]" "$out/oriented100m.txt"; grep -E "partitionedOrient" "$out/oriented100m.txt" | head -2
    PCL_MULTIGPU_DEVICES=cuda:0 $B pcl_mg_normals --demo 20000000 /tmp/w/alone.pcd -k 16 --orient > "$out/tool_alone.txt" 2>&1
    echo "== pcl_mg_normals alone: rc $?"; grep -E "normals|orient|Wrote" "$out/tool_alone.txt"
    PCL_MULTIGPU_TRACE=1 PCL_MULTIGPU_DEVICES=cuda:0 OMP_NUM_THREADS=8 mpiexec -np 2 --bind-to none --output-filename "$out/tool_np2" $B pcl_mg_normals \
      --demo 20000000 /tmp/w/ranks.pcd -k 16 --orient > "$out/tool_np2.txt" 2>&1
    echo "== pcl_mg_normals np 2: rc $?"; grep -hE "ranks:|Wrote|partitionedOrient|PartitionedKnnIndex: rank" "$out"/tool_np2/1/rank.0/std* | cut -c1-250
    cmp /tmp/w/alone.pcd /tmp/w/ranks.pcd && echo "outputs: the same bytes"
    rm -f /tmp/w/alone.pcd /tmp/w/ranks.pcd ;;
  smoothranks)
    # Issue 29: the smoothing across ranks with CUDA ranks (the search on the GPU, the passes on the host):
    # the thread-rank and MPI suites' smoothing cases; pcl_mg_smooth --demo 2M alone on the CPU backend (the
    # reference bits) and on 2 ranks sharing the GPU, the outputs compared byte for byte.
    [ -d /tmp/ompi ] || tar xJf "$root/.devrun/ompi.tar.xz" -C /tmp
    source /tmp/ompi/env.sh
    $B test_distributed_search --gtest_filter='*Smoothing*cuda*' > "$out/test_distributed_search.txt" 2>&1
    echo "== test_distributed_search smoothing"; grep -E "^\[  (PASSED|FAILED) " "$out/test_distributed_search.txt" | head -6; grep -A4 -m2 "Failure" "$out/test_distributed_search.txt" | head -10
    PCL_MULTIGPU_DEVICES=cuda OMP_NUM_THREADS=8 mpiexec -np 2 --bind-to none $B test_mpi_search --gtest_filter='*Smoothing*' > "$out/test_mpi_search_np2.txt" 2>&1
    echo "== test_mpi_search smoothing np 2: rc $?"; grep -E "PASSED|FAILED|failure|rror" "$out/test_mpi_search_np2.txt" | head -6
    PCL_MULTIGPU_DEVICES=cpu $B pcl_mg_smooth --demo 2000000 /tmp/w/alone.pcd -iterations 20 > "$out/smooth_alone.txt" 2>&1
    echo "== pcl_mg_smooth alone (cpu): rc $?"; grep -E "Smoothed|Wrote" "$out/smooth_alone.txt"
    PCL_MULTIGPU_DEVICES=cuda:0 OMP_NUM_THREADS=8 mpiexec -np 2 --bind-to none --output-filename "$out/smooth_np2" $B pcl_mg_smooth \
      --demo 2000000 /tmp/w/ranks.pcd -iterations 20 > "$out/smooth_np2.txt" 2>&1
    echo "== pcl_mg_smooth np 2 (cuda ranks): rc $?"; grep -hE "Smoothed|Wrote" "$out"/smooth_np2/1/rank.0/std* | cut -c1-250
    cmp /tmp/w/alone.pcd /tmp/w/ranks.pcd && echo "outputs: the same bytes"
    rm -f /tmp/w/alone.pcd /tmp/w/ranks.pcd ;;
  table2x4)
    # Issue 29: Table 2 on cuda:0 and cuda:0x4, each logical device's memory (DevicePool::memoryUse).
    $B smoothing --devices cuda:0 --devices cuda:0x4 --no-mls > "$out/table2x4.txt" 2>&1
    grep -E "^smoothing|build|ms/pass|memory" "$out/table2x4.txt" ;;
  outofcore)
    # Issue 29: 200M points' self-kNN in 2 streamed partitions, traced (round one, round two's capped
    # indexes, the first query's deliveries).
    PCL_MULTIGPU_TRACE=1 $B partitioned --n 200000000 --k 16 --devices cuda:0 --budgets-mb 16384 --repeat 1 --no-peer --check 8 > "$out/outofcore.txt" 2>&1
    echo "rc $?"; grep -E "queries searched|PartitionedKnnIndex::build|rank 0:" "$out/outofcore.txt"; tail -3 "$out/outofcore.txt" | head -2 ;;
  consumers)
    $B pcl_consumers --sizes 1000000,4000000 --repeat 3 --data /tmp/shared/data > "$out/consumers.txt" 2>&1
    tail -4 "$out/consumers.txt" ;;
  esac
done
