// bench/staging: host <-> device copies of a pageable vector, the pinned staging (runtime/staging.h)
// against the plain copy and against the link's and the host's own ceilings, in one process.
//
//   staging [--mb 360] [--repeat 5]
//
// Rows: the plain cudaMemcpyAsync from and into pageable memory (the driver's staging); the same from
// and into pinned memory (the link's ceiling); the host copy alone, pageable into pinned, on all OpenMP
// threads (the host's ceiling); copyStagedWith() over chunk and piece sizes, in turns and pipelined;
// copyStaged() from the main thread and from a device pool's thread, as the engine calls it. Median wall time of --repeat
// copies after one warm-up, GB/s of the copied bytes.
#include <omp.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <functional>
#include <string>
#include <vector>

#include "bench_common.h"
#include "pcl_multigpu/runtime/cuda_api.h"
#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/runtime/host_parallel.h"
#include "pcl_multigpu/runtime/staging.h"

namespace mg = pcl::multigpu;

namespace {

double
medianMs (int repeat, const std::function<void ()>& f)
{
  f (); // warm-up
  std::vector<double> t;
  for (int r = 0; r < repeat; ++r) {
    const auto a = std::chrono::steady_clock::now ();
    f ();
    t.push_back (std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - a).count ());
  }
  std::sort (t.begin (), t.end ());
  return t[t.size () / 2];
}

} // namespace

int
main (int argc, char** argv)
{
  const std::size_t mb = std::stoul (bench::arg (argc, argv, "--mb", "360"));
  const int repeat = std::stoi (bench::arg (argc, argv, "--repeat", "5"));
  if (mg::cuda::deviceCount () == 0) {
    std::printf ("staging: no CUDA device visible: nothing to measure\n");
    return 0;
  }
  mg::cuda::setDevice (0);
  const std::size_t n = mb << 20;
  void* stream = mg::cuda::createStream ();
  void* dev = mg::cuda::deviceMalloc (0, n);
  char* pinned = static_cast<char*> (mg::cuda::hostMalloc (n));
  std::vector<char> pageable (n), back (n);
  for (std::size_t i = 0; i < n; i += 4096) pageable[i] = static_cast<char> (i >> 12);
  std::memset (back.data (), 1, n); // touched, as a result vector that is reused
  std::memset (pinned, 1, n);
  std::printf ("pcl_multigpu bench/staging: %s, %zu MB, %d host threads, median of %d\n\n", mg::cuda::deviceName (0).c_str (), mb,
               omp_get_max_threads (), repeat);
  std::printf ("%-44s %10s %8s %10s %8s\n", "copy", "up ms", "GB/s", "down ms", "GB/s");
  auto row = [&] (const std::string& name, const std::function<void ()>& up, const std::function<void ()>& down) {
    const double u = medianMs (repeat, up), d = down ? medianMs (repeat, down) : 0.0;
    const double gb = static_cast<double> (n) / 1e9;
    if (down) std::printf ("%-44s %10.2f %8.1f %10.2f %8.1f\n", name.c_str (), u, gb / (u / 1e3), d, gb / (d / 1e3));
    else std::printf ("%-44s %10.2f %8.1f %10s %8s\n", name.c_str (), u, gb / (u / 1e3), "-", "-");
    std::fflush (stdout);
  };
  row ("cudaMalloc + cudaFree of the bytes (no copy)", [&] { mg::cuda::deviceFree (0, mg::cuda::deviceMalloc (0, n)); }, nullptr);
  row ("plain cudaMemcpyAsync, pageable", [&] {
    mg::cuda::memcpyAsync (dev, pageable.data (), n, stream);
    mg::cuda::streamSynchronize (stream);
  }, [&] {
    mg::cuda::memcpyAsync (back.data (), dev, n, stream);
    mg::cuda::streamSynchronize (stream);
  });
  row ("plain cudaMemcpyAsync, pinned (the link)", [&] {
    mg::cuda::memcpyAsync (dev, pinned, n, stream);
    mg::cuda::streamSynchronize (stream);
  }, [&] {
    mg::cuda::memcpyAsync (pinned, dev, n, stream);
    mg::cuda::streamSynchronize (stream);
  });
  for (std::size_t piece : {std::size_t (256) << 10, std::size_t (1) << 20, std::size_t (4) << 20})
    row ("host memcpy only, pieces of " + std::to_string (piece >> 10) + " KB", [&] {
      mg::detail::hostParallelChunks (n, piece, [&] (std::size_t b, std::size_t e) { std::memcpy (pinned + b, pageable.data () + b, e - b); });
    }, [&] {
      mg::detail::hostParallelChunks (n, piece, [&] (std::size_t b, std::size_t e) { std::memcpy (back.data () + b, pinned + b, e - b); });
    });
  for (bool pipe : {false, true})
    for (std::size_t chunk_mb : {4, 8, 16, 32})
      for (std::size_t piece_kb : {256, 1024}) {
        if ((piece_kb << 10) > (chunk_mb << 20)) continue;
        const std::size_t C = chunk_mb << 20, P = piece_kb << 10;
        row (std::string (pipe ? "pipelined" : "in turns") + ", chunks " + std::to_string (chunk_mb) + " MB, pieces " + std::to_string (piece_kb) +
                 " KB",
             [&] { mg::detail::copyStagedWith (dev, pageable.data (), n, stream, C, P, pipe); },
             [&] { mg::detail::copyStagedWith (back.data (), dev, n, stream, C, P, pipe); });
      }
  row ("copyStaged (the defaults)", [&] { mg::detail::copyStaged (dev, pageable.data (), n, stream); },
       [&] { mg::detail::copyStaged (back.data (), dev, n, stream); });
  // As the engine calls it: from a device pool's thread, on that device's stream.
  const mg::DevicePool::Ptr pool = mg::DevicePool::create ("cuda:0");
  row ("copyStaged on the pool's thread", [&] { pool->run ([&] (std::size_t) { mg::detail::copyStaged (dev, pageable.data (), n, pool->stream (0)); }); },
       [&] { pool->run ([&] (std::size_t) { mg::detail::copyStaged (back.data (), dev, n, pool->stream (0)); }); });
  row ("copyStaged again, main thread, the pool alive", [&] { mg::detail::copyStaged (dev, pageable.data (), n, stream); },
       [&] { mg::detail::copyStaged (back.data (), dev, n, stream); });
  row ("copyStaged on the pool's thread, main stream", [&] { pool->run ([&] (std::size_t) { mg::detail::copyStaged (dev, pageable.data (), n, stream); }); },
       [&] { pool->run ([&] (std::size_t) { mg::detail::copyStaged (back.data (), dev, n, stream); }); });
  row ("host memcpy only, 1 MB pieces, on the pool's thread", [&] {
    pool->run ([&] (std::size_t) {
      mg::detail::hostParallelChunks (n, std::size_t (1) << 20, [&] (std::size_t b, std::size_t e) { std::memcpy (pinned + b, pageable.data () + b, e - b); });
    });
  }, nullptr);
  row ("threads seen on the pool's thread (as ms)", [&] {
    pool->run ([&] (std::size_t) {
      int t = 0;
#pragma omp parallel
      {
#pragma omp single
        t = omp_get_num_threads ();
      }
      std::printf ("  (omp_get_num_threads on the pool's thread: %d, max %d, procs %d)\n", t, omp_get_max_threads (), omp_get_num_procs ());
    });
  }, nullptr);
  const bool same = std::memcmp (back.data (), pageable.data (), n) == 0;
  std::printf ("\nround trip intact: %s\n", same ? "yes" : "NO");
  mg::cuda::hostFree (pinned);
  mg::cuda::deviceFree (0, dev);
  mg::cuda::destroyStream (stream);
  return same ? 0 : 1;
}
