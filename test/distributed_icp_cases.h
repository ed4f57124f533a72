// The partitioned ICP's shared case (test_distributed_search on in-process ranks, test_mpi_search on MPI
// ranks): each rank gives uneven shares of a seeded target (a shell, a blob, outliers, duplicates, NaN) and
// of a source (part of the target moved by a known pose, with noise and outliers). Three iterations of
// every correspondence rule, point to point and to plane (normals estimated, and given), from a pose off
// the true one: every step's pairs equal IcpEngine's over the whole clouds (its pairs are checked against
// PCL in test_registration), its pose within 1e-9 of IcpEngine's, and its mse and pose the same bits as a
// PartitionedIcpEngine of one rank over the whole clouds.
#pragma once

#include <cmath>
#include <cstring>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "distributed_search_cases.h"
#include "pcl/multigpu/icp.h"
#include "pcl_multigpu/icp/icp_engine.h"
#include "pcl_multigpu/icp/partitioned_icp.h"

namespace pcl_multigpu_test {

/** \brief Run the case on this rank; "" when everything agrees, else the first mismatch. */
inline std::string
distributedIcpMismatch (const pcl::multigpu::Communicator::Ptr& comm, const pcl::multigpu::DevicePool::Ptr& pool,
                        const pcl::multigpu::PartitionOptions& options)
{
  namespace mg = pcl::multigpu;
  const XyzCloud::Ptr target = distributedTestCloud (6000, 45);
  std::vector<float> tp (3 * target->size ()), sp, tn (3 * target->size ());
  for (std::size_t i = 0; i < target->size (); ++i) {
    tp[3 * i] = (*target)[i].x + 1000.f; // far from the origin: the recentring matters
    tp[3 * i + 1] = (*target)[i].y;
    tp[3 * i + 2] = (*target)[i].z - 500.f;
    const float r = std::sqrt ((*target)[i].x * (*target)[i].x + (*target)[i].y * (*target)[i].y + (*target)[i].z * (*target)[i].z);
    tn[3 * i] = r > 0 ? (*target)[i].x / r : NAN; // radial "normals", given for the plane rule
    tn[3 * i + 1] = r > 0 ? (*target)[i].y / r : NAN;
    tn[3 * i + 2] = r > 0 ? (*target)[i].z / r : NAN;
  }
  // The source: every other target point moved by a small rotation about z and a shift, with noise.
  std::mt19937 rng (46);
  std::normal_distribution<float> noise (0.f, 0.01f);
  const double c = std::cos (0.05), s = std::sin (0.05);
  for (std::size_t i = 0; i < target->size (); i += 2) {
    const double x = tp[3 * i] - 1000.0, y = tp[3 * i + 1], z = tp[3 * i + 2] + 500.0;
    sp.push_back (static_cast<float> (c * x - s * y + 1000.0 + 0.05) + noise (rng));
    sp.push_back (static_cast<float> (s * x + c * y - 0.03) + noise (rng));
    sp.push_back (static_cast<float> (z - 500.0 + 0.02) + noise (rng));
  }
  const std::size_t nt = tp.size () / 3, nsrc = sp.size () / 3;
  std::size_t tb, te, sb, se;
  unevenShare (nt, comm->rank (), comm->size (), tb, te);
  unevenShare (nsrc, comm->rank (), comm->size (), sb, se);

  std::ostringstream err;
  struct Rule
  {
    mg::IcpMode mode;
    bool plane, given;
    const char* name;
  };
  const Rule rules[] = {{mg::kIcpOneWay, false, false, "one-way"},
                        {mg::kIcpReciprocal, false, false, "reciprocal"},
                        {mg::kIcpBidirectional, false, false, "bidirectional"},
                        {mg::kIcpOneWay, true, false, "one-way to plane, normals estimated"},
                        {mg::kIcpBidirectional, true, true, "bidirectional to plane, normals given"}};
  for (const Rule& rule : rules) {
    mg::IcpEngine ref (mg::DevicePool::create ("cpu"));
    ref.setReuseMatches (false);
    ref.setTarget (tp.data (), nt, 12, rule.given ? tn.data () : nullptr, 12);
    ref.setSource (sp.data (), nsrc, 12);
    mg::PartitionedIcpEngine one (mg::DevicePool::create ("cpu"), mg::selfCommunicator ());
    one.setTarget (tp.data (), nt, 12, rule.given ? tn.data () : nullptr, 12);
    one.setSource (sp.data (), nsrc, 12);
    mg::PartitionedIcpEngine dist (pool, comm);
    dist.setPartitionOptions (options);
    dist.setTarget (tp.data () + 3 * tb, te - tb, 12, rule.given ? tn.data () + 3 * tb : nullptr, 12);
    dist.setSource (sp.data () + 3 * sb, se - sb, 12);
    double Tr[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1}, Td[16], To[16];
    std::memcpy (Td, Tr, sizeof Tr);
    std::memcpy (To, Tr, sizeof Tr);
    for (int it = 0; it < 3; ++it) {
      const double md = 0.3;
      const mg::IcpStep r = ref.step (Tr, md, rule.mode, rule.plane);
      const mg::IcpStep o = one.step (To, md, rule.mode, rule.plane);
      const mg::IcpStep d = dist.step (Td, md, rule.mode, rule.plane);
      const std::string what = std::string (rule.name) + ", iteration " + std::to_string (it);
      if (d.pairs != r.pairs || d.pairs == 0) {
        err << what << ": " << d.pairs << " pairs, IcpEngine " << r.pairs;
        return err.str ();
      }
      if (d.pairs != o.pairs || std::memcmp (&d.mse, &o.mse, sizeof d.mse) != 0 || std::memcmp (d.delta, o.delta, sizeof d.delta) != 0 ||
          d.solved != o.solved) {
        err << what << ": the pose or mse differs from one rank's in its bits (mse " << d.mse << " and " << o.mse << ")";
        return err.str ();
      }
      for (int k = 0; k < 16; ++k)
        if (!(std::fabs (d.delta[k] - r.delta[k]) < 1e-9)) {
          err << what << ": delta[" << k << "] " << d.delta[k] << ", IcpEngine " << r.delta[k];
          return err.str ();
        }
      if (!(std::fabs (d.mse - r.mse) <= 1e-12 * std::max (1.0, r.mse))) {
        err << what << ": mse " << d.mse << ", IcpEngine " << r.mse;
        return err.str ();
      }
      mg::icpCompose (r.delta, Tr, Tr);
      mg::icpCompose (o.delta, To, To);
      mg::icpCompose (d.delta, Td, Td);
    }
  }
  // The PCL class with a communicator: each rank its shares, align() collective; the same final
  // transformation bits as with one rank's communicator over the whole clouds, near the class's own.
  auto cloudOf = [] (const std::vector<float>& p, std::size_t b, std::size_t e) {
    XyzCloud::Ptr c (new XyzCloud);
    for (std::size_t i = b; i < e; ++i) c->push_back (pcl::PointXYZ (p[3 * i], p[3 * i + 1], p[3 * i + 2]));
    return c;
  };
  auto align = [&] (const mg::Communicator::Ptr& with, const mg::DevicePool::Ptr& on, XyzCloud::Ptr src, XyzCloud::Ptr tgt, int& iterations) {
    mg::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ, double> icp;
    icp.setDevicePool (on);
    if (with) icp.setCommunicator (with);
    icp.setInputSource (src);
    icp.setInputTarget (tgt);
    icp.setMaxCorrespondenceDistance (0.3);
    icp.setMaximumIterations (6);
    icp.setUseReciprocalCorrespondences (true);
    XyzCloud out;
    icp.align (out);
    iterations = icp.iterations ();
    return Eigen::Matrix4d (icp.getFinalTransformation ());
  };
  int it_single = 0, it_one = 0, it_dist = 0;
  const Eigen::Matrix4d single = align (nullptr, mg::DevicePool::create ("cpu"), cloudOf (sp, 0, nsrc), cloudOf (tp, 0, nt), it_single);
  const Eigen::Matrix4d one = align (mg::selfCommunicator (), mg::DevicePool::create ("cpu"), cloudOf (sp, 0, nsrc), cloudOf (tp, 0, nt), it_one);
  const Eigen::Matrix4d dist = align (comm, pool, cloudOf (sp, sb, se), cloudOf (tp, tb, te), it_dist);
  if (std::memcmp (one.data (), dist.data (), sizeof (double) * 16) != 0 || it_one != it_dist) {
    err << "MultiGpuIcp across ranks: the final transformation differs from one rank's in its bits (" << it_dist << " and " << it_one
        << " iterations)";
    return err.str ();
  }
  if (!((dist - single).cwiseAbs ().maxCoeff () < 1e-9) || it_dist != it_single) {
    err << "MultiGpuIcp across ranks: " << (dist - single).cwiseAbs ().maxCoeff () << " from the one-process class's transformation, " << it_dist
        << " iterations against " << it_single;
    return err.str ();
  }
  return "";
}

} // namespace pcl_multigpu_test
