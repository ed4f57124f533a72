/** \file taubin_smoother.h
 *  \brief TaubinSmoother: elliptic Gabriel Taubin smoothing (the paper's Section 4.1, Algorithm 5,
 *  Equation 1) of a point cloud on one or many devices, with the minimal exchange between devices.
 *
 *  build() makes the grid (KnnIndex), then on every device the elliptic Gabriel neighbourhoods (EGN) of
 *  its own points from their k nearest (gabriel_kernel.h has the exact test), and the exchange plan.
 *  smooth() runs Taubin iterations: a pass with lambda then a pass with mu, Gaussian weights
 *  w = exp(-d^2 / sigma^2).
 *
 *  Layout. The valid points are kept in the grid's cell (Morton) order, so that the neighbours a pass
 *  gathers are mostly in cache, and recentred on their bounding-box centre (coordinates far from the
 *  origin keep their precision over hundreds of passes; the centre is added back, in double, on output).
 *  Logical device d owns the contiguous range d of that order (pool.split). Its arrays are local, twice
 *  (read and write buffers): its own points, then its halo, the neighbours of its points that it does not
 *  own (the paper's MasterReceivePoints), so a device holds about N / D points plus the halo, not N. Its
 *  rows name local positions. A pass updates the own points. After each pass every device gathers, for
 *  every other device, the points of its range in that device's halo (MasterSendPoints), a contiguous run
 *  there, and writes them into it: device to device on one GPU or between GPUs with peer access, staged
 *  through pinned host memory otherwise (the receiver copies them in before its next pass). The lists are
 *  built once, in build(). (The grid that build() searches, KnnIndex's, is still on every device.) Each device evaluates the
 *  same arithmetic on the same values in the same order as a single device would, so the result does not
 *  depend on how many devices run it (bit for bit, on a given backend).
 *
 *  NaN/Inf points are not smoothed and are never anyone's neighbour; their coordinates are left as they
 *  are by result(). */
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <vector>

#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/runtime/buffer.h"
#include "pcl_multigpu/runtime/device_pool.h"
#include "pcl_multigpu/smoothing/gabriel_kernel.h"
#include "pcl_multigpu/smoothing/gabriel_rows.h"

namespace pcl {
namespace multigpu {

namespace detail {
class SmoothDevice;
}

/** \brief Times of the last build() and smooth(), in milliseconds. Device-side times are the slowest
 *  device's, measured with events on CUDA. */
struct SmoothTimings
{
  double index_ms = 0.0;       ///< grid build (upload included)
  double gabriel_ms = 0.0;     ///< kNN + elliptic Gabriel test on the devices
  double plan_ms = 0.0;        ///< halo lists and exchange buffers
  double smooth_ms = 0.0;      ///< the passes (device time, all passes of the last smooth())
  double exchange_ms = 0.0;    ///< gathers, copies and scatters between devices (device time)
  double wall_ms = 0.0;        ///< smooth() from call to return
  std::size_t passes = 0;      ///< passes of the last smooth()
  std::size_t halo_points = 0; ///< points exchanged per pass, all devices together
  bool staged = false;         ///< some pair of devices exchanges through pinned host memory
};

/** \brief Called after every few iterations with (iterations done, iterations asked), on the caller's
 *  thread. */
using SmoothProgress = std::function<void (int, int)>;

/** \brief Elliptic Gabriel Taubin smoothing over a device pool. Not copyable. */
class TaubinSmoother
{
public:
  /** \brief sigma = kDefaultSigmaFactor x meanEdgeLength() unless given (bench/NOTES-smoothing.md). */
  static constexpr double kDefaultSigmaFactor = 2.0;

  explicit TaubinSmoother (DevicePool::Ptr pool = nullptr);
  ~TaubinSmoother ();
  TaubinSmoother (const TaubinSmoother&) = delete;
  TaubinSmoother& operator= (const TaubinSmoother&) = delete;

  /** \brief Use this pool from the next build() on. */
  void setDevicePool (DevicePool::Ptr pool);
  const DevicePool::Ptr& getDevicePool () const { return pool_; }

  /** \brief Stage every exchange through pinned host memory even where devices could copy directly (the
   *  path taken between GPUs without peer access); for testing that path on any machine. From the next
   *  build() on. */
  void setStagedExchange (bool staged) { force_staged_ = staged; }
  /** \brief How the CUDA backend finds the Gabriel rows (the same rows every way; from the next build() on). */
  void setGabrielKernel (GabrielKernel kernel) { gabriel_kernel_ = kernel; }
  /** \brief How the CUDA backend lays out the neighbour rows (the same bits every way; from the next
   *  build() on). */
  void setRowLayout (SmoothRowLayout layout) { row_layout_ = layout; }
  /** \brief How the CUDA backend computes the weights' 2^x (Fast by default; Portable: the CPU backend's
   *  bits; from the next build() on). */
  void setArithmetic (SmoothArithmetic arithmetic) { arithmetic_ = arithmetic; }
  SmoothArithmetic getArithmetic () const { return arithmetic_; }

  /** \brief Neighbourhoods of n points read at stride_bytes: the k nearest (k >= 1; fewer when the cloud
   *  has fewer other valid points; k <= 127), pruned by the elliptic Gabriel test with aspect ratio alpha
   *  in (0, 1]. Throws InvalidArgument for bad arguments, DeviceError on device failure. */
  void build (const float* xyz, std::size_t n, std::size_t stride_bytes, int k, float alpha);

  /** \brief Points given to build(), valid or not. */
  std::size_t size () const { return n_; }
  /** \brief Points being smoothed (finite). */
  std::size_t validSize () const { return nv_; }
  /** \brief Directed EGN edges (sum of the neighbourhood sizes). */
  std::size_t edges () const { return edges_; }
  /** \brief Edges stored as 32-bit positions (their row has a neighbour more than 32767 sorted positions
   *  away); the others take 16 bits (RowHeader). */
  std::size_t wideEdges () const { return wide_edges_; }
  /** \brief Mean EGN edge length in the input (0 without edges); the default sigma is twice this. The
   *  exact sum of the rows' float lengths rounded once (ExactFloatSum) over the edges: the same bits on
   *  either backend, for any split over devices, and across ranks (PartitionedSmoother). */
  double meanEdgeLength () const { return mean_edge_; }

  /** \brief Run `iterations` Taubin iterations (each a lambda pass then a mu pass) from the current
   *  positions. sigma > 0: w = exp(-d^2/sigma^2); sigma == 0: sigma = kDefaultSigmaFactor x meanEdgeLength(); sigma = +inf:
   *  uniform weights. progress (optional) is called about every 1% of the iterations and at the end. */
  void smooth (int iterations, float lambda, float mu, double sigma = 0.0, const SmoothProgress& progress = {});
  /** \brief Back to the positions given to build(). */
  void reset ();
  /** \brief Write the current positions of the valid points into xyz (n points at stride_bytes, the
   *  layout given to build()); the invalid points' entries are not touched. Like graph(), it uses the
   *  smoother's scratch (the other pass buffer, the sorted order): not to be called from two threads at
   *  once, nor beside smooth(). */
  void result (float* xyz, std::size_t stride_bytes) const;

  /** \brief The EGN graph in input indices (CSR: point i's neighbours are nbr[offsets[i], offsets[i+1]),
   *  in the order the passes take them: ascending in the engine's cell order, see RowHeader; invalid
   *  points have none). Copied from the devices. */
  void graph (std::vector<std::int64_t>& offsets, std::vector<std::int32_t>& nbr) const;

  const SmoothTimings& timings () const { return timings_; }

private:
  struct Part;
  struct Link;
  void passes (int first_pass, int count, float lambda, float mu, float inv_sigma2);
  /** \brief Device d's initial local array (its own points, then its halo) into its buffer 0. */
  void exportLocal (std::size_t d);

  DevicePool::Ptr pool_;
  KnnIndex index_;
  std::vector<std::unique_ptr<Part>> parts_;
  std::vector<std::unique_ptr<Link>> links_;
  /** \brief order_, downloaded from the grid when first needed (result() on several devices, graph()). */
  const std::vector<std::uint32_t>& sortedOrder () const;
  mutable std::vector<std::uint32_t> order_; ///< input index of each sorted position (see sortedOrder())
  float centre_[3] = {0.f, 0.f, 0.f};
  std::size_t n_ = 0, nv_ = 0, edges_ = 0, wide_edges_ = 0;
  double mean_edge_ = 0.0;
  bool force_staged_ = false;
  GabrielKernel gabriel_kernel_ = GabrielKernel::WarpTest;
  SmoothRowLayout row_layout_ = SmoothRowLayout::Automatic;
  SmoothArithmetic arithmetic_ = SmoothArithmetic::Fast;
  int cur_ = 0;      ///< buffer holding the latest positions
  int pending_ = -1; ///< receive parity of halo values not yet scattered into buffer cur_, or -1
  SmoothTimings timings_;
};

} // namespace multigpu
} // namespace pcl
