/** \file cuda_api.h
 *  \brief The few CUDA runtime calls the engine's host code makes, behind a CUDA-free interface.
 *
 *  Implemented in cuda_api.cu when the engine is built with CUDA, and in cuda_api_stub.cpp otherwise,
 *  where every call but deviceCount() throws InvalidArgument ("built without CUDA"). Every call is
 *  checked; a failure throws DeviceError. Streams are passed as opaque pointers (cudaStream_t). */
#pragma once

#include <cstddef>
#include <string>

namespace pcl {
namespace multigpu {
namespace cuda {

/** \brief Number of visible CUDA devices; 0 when there is none or no driver (never throws). */
int deviceCount ();
/** \brief Make `ordinal` the calling thread's current device. */
void setDevice (int ordinal);
/** \brief The device's name. */
std::string deviceName (int ordinal);
/** \brief Free and total memory of the calling thread's current device, in bytes. */
void memGetInfo (std::size_t& free_bytes, std::size_t& total_bytes);
/** \brief A non-blocking stream on the current device. */
void* createStream ();
/** \brief Destroy a stream made by createStream (never throws). */
void destroyStream (void* stream) noexcept;
/** \brief Wait for all work issued on the stream. */
void streamSynchronize (void* stream);
/** \brief cudaMalloc on device `ordinal`, the current device restored after (0 bytes gives nullptr). */
void* deviceMalloc (int ordinal, std::size_t bytes);
/** \brief cudaFree of memory of device `ordinal`, the current device restored after (never throws). */
void deviceFree (int ordinal, void* ptr) noexcept;
/** \brief Pinned host memory, portable to every device's context (cudaHostAlloc, cudaHostAllocPortable). */
void* hostMalloc (std::size_t bytes);
/** \brief Free pinned host memory (never throws). */
void hostFree (void* ptr) noexcept;
/** \brief Asynchronous copy of any kind (cudaMemcpyDefault) on the stream. */
void memcpyAsync (void* dst, const void* src, std::size_t bytes, void* stream);
/** \brief Where a pointer's memory lives, as cudaPointerGetAttributes tells. */
enum class MemoryKind
{
  Pageable, ///< plain host memory (unregistered)
  Pinned,   ///< page-locked or registered host memory
  Device,   ///< device or managed memory
  Unknown   ///< CUDA could not tell
};
/** \brief The kind of memory p points to (never throws). */
MemoryKind memoryKind (const void* p) noexcept;
/** \brief An event on the current device, without timing (cudaEventDisableTiming). */
void* createEvent ();
/** \brief Destroy an event made by createEvent (never throws). */
void destroyEvent (void* event) noexcept;
/** \brief Record the event on the stream. */
void eventRecord (void* event, void* stream);
/** \brief True once the work the event follows is done; false while it runs. */
bool eventQuery (void* event);
/** \brief Wait for the work the event follows. */
void eventSynchronize (void* event);
/** \brief The calling thread's current device. */
int currentDevice ();
/** \brief Asynchronous memset on the stream. */
void memsetAsync (void* dst, int value, std::size_t bytes, void* stream);

} // namespace cuda
} // namespace multigpu
} // namespace pcl
