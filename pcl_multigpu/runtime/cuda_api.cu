#include "pcl_multigpu/runtime/cuda_api.h"
#include "pcl_multigpu/runtime/cuda_check.cuh"
#include "pcl_multigpu/runtime/launch.cuh"

namespace pcl {
namespace multigpu {
namespace cuda {

int
deviceCount ()
{
  int n = 0;
  if (cudaGetDeviceCount (&n) != cudaSuccess) {
    (void) cudaGetLastError ();
    return 0;
  }
  return n;
}

void setDevice (int ordinal) { PCL_MULTIGPU_CUDA_CHECK (cudaSetDevice (ordinal)); }

std::string
deviceName (int ordinal)
{
  cudaDeviceProp prop;
  PCL_MULTIGPU_CUDA_CHECK (cudaGetDeviceProperties (&prop, ordinal));
  return prop.name;
}

void memGetInfo (std::size_t& free_bytes, std::size_t& total_bytes) { PCL_MULTIGPU_CUDA_CHECK (cudaMemGetInfo (&free_bytes, &total_bytes)); }

void*
createStream ()
{
  cudaStream_t s = nullptr;
  PCL_MULTIGPU_CUDA_CHECK (cudaStreamCreateWithFlags (&s, cudaStreamNonBlocking));
  return s;
}

void destroyStream (void* stream) noexcept { if (stream) (void) cudaStreamDestroy (static_cast<cudaStream_t> (stream)); }

void streamSynchronize (void* stream) { PCL_MULTIGPU_CUDA_CHECK (cudaStreamSynchronize (static_cast<cudaStream_t> (stream))); }

void*
deviceMalloc (int ordinal, std::size_t bytes)
{
  if (bytes == 0) return nullptr;
  const detail::ScopedDevice on (ordinal);
  void* p = nullptr;
  PCL_MULTIGPU_CUDA_CHECK (cudaMalloc (&p, bytes));
  return p;
}

void
deviceFree (int ordinal, void* ptr) noexcept
{
  if (!ptr) return;
  int previous = 0;
  const bool known = cudaGetDevice (&previous) == cudaSuccess;
  if (!known || previous != ordinal) (void) cudaSetDevice (ordinal);
  (void) cudaFree (ptr);
  if (known && previous != ordinal) (void) cudaSetDevice (previous);
  (void) cudaGetLastError ();
}

void*
hostMalloc (std::size_t bytes)
{
  if (bytes == 0) return nullptr;
  void* p = nullptr;
  PCL_MULTIGPU_CUDA_CHECK (cudaHostAlloc (&p, bytes, cudaHostAllocPortable));
  return p;
}

void hostFree (void* ptr) noexcept { if (ptr) (void) cudaFreeHost (ptr); }

void
memcpyAsync (void* dst, const void* src, std::size_t bytes, void* stream)
{
  if (bytes == 0) return;
  PCL_MULTIGPU_CUDA_CHECK (cudaMemcpyAsync (dst, src, bytes, cudaMemcpyDefault, static_cast<cudaStream_t> (stream)));
}

MemoryKind
memoryKind (const void* p) noexcept
{
  cudaPointerAttributes a;
  if (cudaPointerGetAttributes (&a, p) != cudaSuccess) {
    (void) cudaGetLastError ();
    return MemoryKind::Unknown;
  }
  switch (a.type) {
  case cudaMemoryTypeUnregistered: return MemoryKind::Pageable;
  case cudaMemoryTypeHost: return MemoryKind::Pinned;
  default: return MemoryKind::Device;
  }
}

void*
createEvent ()
{
  cudaEvent_t e = nullptr;
  PCL_MULTIGPU_CUDA_CHECK (cudaEventCreateWithFlags (&e, cudaEventDisableTiming));
  return e;
}

void destroyEvent (void* event) noexcept { if (event) (void) cudaEventDestroy (static_cast<cudaEvent_t> (event)); }

void eventRecord (void* event, void* stream) { PCL_MULTIGPU_CUDA_CHECK (cudaEventRecord (static_cast<cudaEvent_t> (event), static_cast<cudaStream_t> (stream))); }

bool
eventQuery (void* event)
{
  const cudaError_t e = cudaEventQuery (static_cast<cudaEvent_t> (event));
  if (e == cudaErrorNotReady) return false;
  PCL_MULTIGPU_CUDA_CHECK (e);
  return true;
}

void eventSynchronize (void* event) { PCL_MULTIGPU_CUDA_CHECK (cudaEventSynchronize (static_cast<cudaEvent_t> (event))); }

int
currentDevice ()
{
  int d = 0;
  PCL_MULTIGPU_CUDA_CHECK (cudaGetDevice (&d));
  return d;
}

void
memsetAsync (void* dst, int value, std::size_t bytes, void* stream)
{
  if (bytes == 0) return;
  PCL_MULTIGPU_CUDA_CHECK (cudaMemsetAsync (dst, value, bytes, static_cast<cudaStream_t> (stream)));
}

} // namespace cuda
} // namespace multigpu
} // namespace pcl
