/** \file icp_engine.h
 *  \brief IcpEngine: the ICP loop's per-iteration work on the device pool (the paper's Sections 4.2 and 5.3):
 *  correspondences by 1-NN with the maximum distance as the search cap, and the sums of the closed-form
 *  rigid update, reduced on the devices in double in a fixed order.
 *
 *  Both clouds are recentred on one double-precision centre (the target's bounding-box centre) before
 *  they become float, so a scan 10 km from the origin registers as well as one at the origin. Grids are
 *  built once per setTarget() / setSource(), over the clouds as given; an iteration transforms the
 *  queries, never the clouds: forward queries are T s against the target grid, reverse queries (reciprocal
 *  check, bidirectional) are T^-1 t against the source grid.
 *
 *  The source points (and, bidirectional, the target points) are split over the devices in whole units of
 *  kIcpBlock * kIcpUnit points of the grid's cell order; each unit is summed in a fixed pattern and the
 *  units are added on the host in order, so the result is the same bit for bit for every split. */
#pragma once

#include <cstddef>
#include <vector>

#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/icp/icp_kernel.h"
#include "pcl_multigpu/runtime/device_pool.h"

namespace pcl {
namespace multigpu {

/** \brief One iteration's outcome. Transforms are 4x4 row-major, in the original (not recentred) frame. */
struct IcpStep
{
  std::size_t pairs = 0; ///< correspondences used
  double mse = 0.0;      ///< mean squared correspondence distance (before the update)
  bool solved = false;   ///< false when too few pairs or a degenerate system (delta is then identity)
  double delta[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1}; ///< the incremental transform
  double ms = 0.0;       ///< device work and solve, wall clock
  double search_ms = 0.0; ///< of which the correspondences and their sums on the devices (the rest: the solve)
};

class IcpEngine
{
public:
  explicit IcpEngine (DevicePool::Ptr pool = nullptr);

  void setDevicePool (DevicePool::Ptr pool);
  const DevicePool::Ptr& getDevicePool () const { return pool_; }

  /** \brief The reference cloud. normals (optional, 3 floats at normal_stride bytes per point) are used by
   *  point-to-plane steps; without them, point to plane estimates them once (k nearest, k = normal_k). */
  void setTarget (const float* xyz, std::size_t n, std::size_t stride, const float* normals = nullptr, std::size_t normal_stride = 0);
  /** \brief The moving cloud (recentred on the target's centre: call after setTarget()). */
  void setSource (const float* xyz, std::size_t n, std::size_t stride);
  /** \brief Neighbours for the target normals that point to plane estimates (default 16). */
  void setNormalK (int k) { normal_k_ = k; }

  std::size_t targetSize () const { return target_.validSize (); }
  std::size_t sourceSize () const { return source_.validSize (); }

  /** \brief Correspondences of the source under T (4x4 row-major, original frame) within max_distance
   *  (PCL's test: squared distance <= max_distance^2), then the update that best aligns them: point to
   *  point (Horn's closed form) or point to plane (linearised, 6x6 Cholesky, exact rotation of the
   *  solved angle-axis). */
  IcpStep step (const double T[16], double max_distance, IcpMode mode, bool plane);

  /** \brief Whether each search starts from a tight bound (default on): a source point's from its
   *  previous match's distance, a target point's reverse search (bidirectional) from its previous reverse
   *  match's, the reciprocal check from the source point it checks. The same pairs either way; off for
   *  measurements and the tests' comparison. */
  void setReuseMatches (bool on) { reuse_matches_ = on; }
  bool getReuseMatches () const { return reuse_matches_; }

  /** \brief The recentring centre. */
  const double* centre () const { return centre_; }

private:
  void ensureNormals ();

  DevicePool::Ptr pool_;
  KnnIndex target_, source_;
  std::vector<float> target_shifted_, target_normals_;
  std::vector<DeviceBuffer<float>> normals_on_device_;
  std::vector<DeviceBuffer<double>> scratch_; ///< per device: the block and unit sums of an iteration
  DeviceBuffer<std::int32_t> forward_match_;  ///< one device, bidirectional: each source point's forward match
  std::vector<DeviceBuffer<std::int32_t>> matches_; ///< per device: each source point's last match (IcpArgs::match)
  std::vector<DeviceBuffer<std::int32_t>> reverse_matches_; ///< per device: each target point's last reverse match
  bool matches_valid_ = false;                 ///< matches_ hold the last step's (else they are reset first)
  bool reuse_matches_ = true;
  bool have_normals_ = false;
  int normal_k_ = 16;
  double centre_[3] = {0, 0, 0};
};

namespace detail {
/** \brief Rigid inverse (4x4 row-major). */
void icpInverse (const double T[16], double I[16]);
/** \brief T in the frame recentred on c (both clouds minus c): translate(-c) T translate(c). */
void icpToShifted (const double T[16], const double c[3], double S[16]);
/** \brief The inverse of icpToShifted. */
void icpToOriginal (const double S[16], const double c[3], double T[16]);
/** \brief The top 3x4 of M as floats (IcpArgs::T). */
void icpToFloat3x4 (const double M[16], float out[12]);
/** \brief An iteration's outcome from its sums (kIcpPointSums or kIcpPlaneSums, recentred frame): pairs,
 *  mse, the update solved and moved to the original frame. */
void icpFinishStep (const double* sums, bool plane, const double centre[3], IcpStep& out);
} // namespace detail

/** \brief C = A B (4x4 row-major; C may alias A or B). */
void icpCompose (const double A[16], const double B[16], double C[16]);

/** \brief Horn's closed form from point-to-point sums (kIcpPointSums): the rotation and translation that
 *  map the q's onto the t's, as a 4x4 row-major matrix. False when fewer than 3 pairs. */
bool icpSolvePointToPoint (const double* sums, double out[16]);
/** \brief The point-to-plane update from its sums (kIcpPlaneSums). False when singular. */
bool icpSolvePointToPlane (const double* sums, double out[16]);

} // namespace multigpu
} // namespace pcl
