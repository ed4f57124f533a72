// The CUDA entry points of a CPU-only build: no device is visible, and asking for one says why.
#include "pcl_multigpu/runtime/cuda_api.h"
#include "pcl_multigpu/runtime/error.h"

namespace pcl {
namespace multigpu {
namespace cuda {

namespace {
[[noreturn]] void
notBuilt ()
{
  throw InvalidArgument ("pcl_multigpu was built without CUDA (PCL_MULTIGPU_WITH_CUDA=OFF): no CUDA device can be used");
}
} // namespace

int deviceCount () { return 0; }
void setDevice (int) { notBuilt (); }
std::string deviceName (int) { notBuilt (); }
void memGetInfo (std::size_t&, std::size_t&) { notBuilt (); }
void* createStream () { notBuilt (); }
void destroyStream (void*) noexcept {}
void streamSynchronize (void*) { notBuilt (); }
void* deviceMalloc (int, std::size_t) { notBuilt (); }
void deviceFree (int, void*) noexcept {}
void* hostMalloc (std::size_t) { notBuilt (); }
void hostFree (void*) noexcept {}
void memcpyAsync (void*, const void*, std::size_t, void*) { notBuilt (); }
void memsetAsync (void*, int, std::size_t, void*) { notBuilt (); }
MemoryKind memoryKind (const void*) noexcept { return MemoryKind::Pageable; }
int currentDevice () { notBuilt (); }
void* createEvent () { notBuilt (); }
void destroyEvent (void*) noexcept {}
void eventRecord (void*, void*) { notBuilt (); }
bool eventQuery (void*) { notBuilt (); }
void eventSynchronize (void*) { notBuilt (); }

} // namespace cuda
} // namespace multigpu
} // namespace pcl
