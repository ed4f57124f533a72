// bench/icp_modes: which correspondence rule recovers real turntable scans best, and why (issue 33, item 6).
//
//   icp_modes [--data DIR] [--devices SPEC] [--trials 8] [--angle 5] [--shift 0.005] [--distance 0.01]
//             [--iterations 100]
//
// The Stanford bunny's range scans (DIR/bunny, ../shared/data by default) with the poses of bun.conf as the
// truth. Every pair of scans whose true relative rotation is at most 60 degrees is registered from the
// truth disturbed by --angle degrees about a random axis and --shift metres in a random direction (seeded,
// --trials per pair), with MultiGpuIcp one-way, reciprocal and bidirectional and with PCL's
// IterativeClosestPoint one-way and reciprocal (PCL has no bidirectional rule), all with the same maximum
// correspondence distance and iterations. It prints each rule's median and mean rotation error from the
// truth over all trials, and each rule's bias: the error of a run that starts at the truth itself (where a
// rule's objective has its minimum away from the truth, ICP walks there from anywhere near), and the share
// of the pairs at the truth that are longer than 2 mm (matches outside the two scans' overlap), with the
// iterations that run took (where a rule stops at once, its convergence test passed on the first update).
#include <pcl/filters/filter.h>
#include <pcl/io/ply_io.h>
#include <pcl/registration/icp.h>
#include <pcl/registration/transformation_estimation_svd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <map>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "pcl/multigpu/icp.h"
#include "pcl/multigpu/kd_search.h"
#include "pcl_multigpu/runtime/device_pool.h"

using Cloud = pcl::PointCloud<pcl::PointXYZ>;
namespace mg = pcl::multigpu;

namespace {

struct Scan
{
  std::string name;
  Cloud::Ptr cloud;
  Eigen::Matrix4d pose; ///< scan to the common frame (bun.conf)
};

std::vector<Scan>
readScans (const std::string& dir)
{
  std::ifstream conf (dir + "/bun.conf");
  std::vector<Scan> scans;
  std::string line;
  while (std::getline (conf, line)) {
    std::istringstream in (line);
    std::string kind, file;
    double t[3], q[4];
    if (!(in >> kind >> file >> t[0] >> t[1] >> t[2] >> q[0] >> q[1] >> q[2] >> q[3]) || kind != "bmesh") continue;
    Scan s;
    s.name = file.substr (0, file.find ('.'));
    s.cloud.reset (new Cloud);
    if (pcl::io::loadPLYFile (dir + "/" + file, *s.cloud) < 0 || s.cloud->empty ()) continue;
    pcl::Indices kept;
    s.cloud->is_dense = false; // the PLY reader may claim dense for a range grid with holes
    pcl::removeNaNFromPointCloud (*s.cloud, *s.cloud, kept); // stock PCL's search asserts on NaN
    // bun.conf: translation, then the quaternion (i, j, k, real) of the inverse rotation (Scanalyze's
    // convention: with it the neighbouring scans overlap, 92% of bun000 within 2 mm of bun045; with the
    // quaternion taken as the rotation itself, 1%).
    const Eigen::Quaterniond r (q[3], q[0], q[1], q[2]);
    s.pose.setIdentity ();
    s.pose.block<3, 3> (0, 0) = r.normalized ().conjugate ().toRotationMatrix ();
    s.pose.block<3, 1> (0, 3) = Eigen::Vector3d (t[0], t[1], t[2]);
    scans.push_back (s);
  }
  return scans;
}

/** \brief The rotation angle of r, from atan2 of its skew and symmetric parts: acos of the trace alone
 *  cannot tell angles below ~0.02 degrees apart in a float matrix (cos rounds to 1). */
double
rotationDeg (const Eigen::Matrix3d& r)
{
  const Eigen::Vector3d w (r (2, 1) - r (1, 2), r (0, 2) - r (2, 0), r (1, 0) - r (0, 1));
  return std::atan2 (0.5 * w.norm (), 0.5 * (r.trace () - 1.0)) * 180.0 / M_PI;
}

/** \brief A rigid disturbance: `deg` about a random axis, `shift` in a random direction. */
Eigen::Matrix4d
disturbance (std::mt19937& rng, double deg, double shift)
{
  std::normal_distribution<double> g (0.0, 1.0);
  Eigen::Vector3d axis (g (rng), g (rng), g (rng)), dir (g (rng), g (rng), g (rng));
  Eigen::Matrix4d m = Eigen::Matrix4d::Identity ();
  m.block<3, 3> (0, 0) = Eigen::AngleAxisd (deg * M_PI / 180.0, axis.normalized ()).toRotationMatrix ();
  m.block<3, 1> (0, 3) = shift * dir.normalized ();
  return m;
}

enum Rule { OursOneWay, OursReciprocal, OursBidirectional, PclOneWay, PclReciprocal, MixedOneWay, MixedReciprocal, kRules };
const char* kRuleNames[kRules] = {"ours one-way", "ours reciprocal", "ours bidirectional", "PCL one-way", "PCL reciprocal",
                                  "our pairs, PCL's loop 1w", "our pairs, PCL's loop rc"};

struct Run
{
  double rot_deg = 0, trans_mm = 0;
  bool converged = false;
  int iterations = 0;
};

/** \brief PCL's ICP with its iteration count readable. */
struct PclIcp : pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ>
{
  int iterations () const { return nr_iterations_; }
};

Run
align (Rule rule, const Scan& src, const Scan& tgt, const Eigen::Matrix4d& truth, const Eigen::Matrix4d& guess, double max_d,
       int iterations, const mg::DevicePool::Ptr& pool)
{
  Cloud out;
  Eigen::Matrix4f m;
  bool converged = false;
  int used = 0;
  const Eigen::Matrix4f g = guess.cast<float> ();
  if (rule <= OursBidirectional || rule >= MixedOneWay) {
    mg::MultiGpuIcp<pcl::PointXYZ, pcl::PointXYZ> icp;
    // Mixed: a user-set transformation estimation (PCL's float SVD) makes MultiGpuIcp run PCL's own loop
    // with the devices' correspondences: where it then agrees with PCL, the difference is in our loop.
    if (rule >= MixedOneWay)
      icp.setTransformationEstimation (
          pcl::registration::TransformationEstimation<pcl::PointXYZ, pcl::PointXYZ>::Ptr (new pcl::registration::TransformationEstimationSVD<pcl::PointXYZ, pcl::PointXYZ>));
    icp.setDevicePool (pool);
    icp.setInputSource (src.cloud);
    icp.setInputTarget (tgt.cloud);
    icp.setMaxCorrespondenceDistance (max_d);
    icp.setMaximumIterations (iterations);
    icp.setTransformationEpsilon (1e-10);
    icp.setUseReciprocalCorrespondences (rule == OursReciprocal || rule == MixedReciprocal);
    icp.setUseBidirectionalCorrespondences (rule == OursBidirectional);
    icp.align (out, g);
    m = icp.getFinalTransformation ();
    converged = icp.hasConverged ();
    used = icp.iterations ();
  } else {
    PclIcp icp;
    icp.setInputSource (src.cloud);
    icp.setInputTarget (tgt.cloud);
    icp.setMaxCorrespondenceDistance (max_d);
    icp.setMaximumIterations (iterations);
    icp.setTransformationEpsilon (1e-10);
    icp.setUseReciprocalCorrespondences (rule == PclReciprocal);
    icp.align (out, g);
    m = icp.getFinalTransformation ();
    converged = icp.hasConverged ();
    used = icp.iterations ();
  }
  const Eigen::Matrix4d e = truth.inverse () * m.cast<double> ();
  Run r;
  r.rot_deg = rotationDeg (e.block<3, 3> (0, 0));
  r.trans_mm = 1000.0 * e.block<3, 1> (0, 3).norm ();
  r.converged = converged;
  r.iterations = used;
  return r;
}

/** \brief At the truth: the shares of forward pairs (source to target) and reverse pairs (target to
 *  source) within max_d that are longer than 2 mm. */
void
pairShares (const Scan& src, const Scan& tgt, const Eigen::Matrix4d& truth, double max_d, double& fwd_long, double& rev_long,
            std::size_t& fwd, std::size_t& rev)
{
  Cloud moved;
  pcl::transformPointCloud (*src.cloud, moved, truth.cast<float> ());
  auto share = [&] (const Cloud& q, const Cloud::Ptr& ref, std::size_t& n) {
    pcl::search::KdTree<pcl::PointXYZ> tree;
    tree.setInputCloud (ref);
    pcl::Indices i (1);
    std::vector<float> d (1);
    std::size_t in = 0, far = 0;
    for (const auto& p : q.points)
      if (tree.nearestKSearch (p, 1, i, d) == 1 && d[0] < max_d * max_d) {
        ++in;
        far += d[0] > 0.002 * 0.002;
      }
    n = in;
    return in ? static_cast<double> (far) / static_cast<double> (in) : 0.0;
  };
  fwd_long = share (moved, tgt.cloud, fwd);
  Cloud::Ptr moved_ptr (new Cloud (moved));
  rev_long = share (*tgt.cloud, moved_ptr, rev);
}

double
median (std::vector<double> v)
{
  if (v.empty ()) return 0;
  std::sort (v.begin (), v.end ());
  const std::size_t h = v.size () / 2;
  return v.size () % 2 ? v[h] : 0.5 * (v[h - 1] + v[h]);
}

} // namespace

int
main (int argc, char** argv)
{
  std::string data = "../shared/data", devices;
  int trials = 8, iterations = 100;
  double angle = 5.0, shift = 0.005, max_d = 0.01;
  for (int a = 1; a + 1 < argc; a += 2) {
    const std::string f = argv[a], v = argv[a + 1];
    if (f == "--data") data = v;
    else if (f == "--devices") devices = v;
    else if (f == "--trials") trials = std::stoi (v);
    else if (f == "--iterations") iterations = std::stoi (v);
    else if (f == "--angle") angle = std::stod (v);
    else if (f == "--shift") shift = std::stod (v);
    else if (f == "--distance") max_d = std::stod (v);
    else {
      std::fprintf (stderr, "icp_modes: unknown flag %s\n", f.c_str ());
      return 2;
    }
  }
  const std::vector<Scan> scans = readScans (data + "/bunny");
  if (scans.size () < 2) {
    std::printf ("icp_modes: no bunny scans under %s/bunny (bun.conf and its .ply files): nothing to do\n", data.c_str ());
    return 0;
  }
  const mg::DevicePool::Ptr pool = devices.empty () ? mg::defaultDevicePool () : mg::DevicePool::create (devices);
  std::printf ("icp_modes: %zu bunny scans, devices %s, %d trials a pair, disturbance %.1f deg + %.1f mm, max distance %.1f mm, "
               "%d iterations\n\n",
               scans.size (), pool->describe ().c_str (), trials, angle, 1000 * shift, 1000 * max_d, iterations);
  std::printf ("%-18s %6s %8s %8s  %-48s %-34s\n", "pair", "true", "fwd>2mm", "rev>2mm", "bias at the truth (deg): ours 1w/rc/bi",
               "PCL 1w/rc");
  std::vector<double> errors[kRules], bias[kRules], bias_its[kRules];
  std::mt19937 rng (20261224);
  for (std::size_t s = 0; s < scans.size (); ++s)
    for (std::size_t t = 0; t < scans.size (); ++t) {
      if (s == t) continue;
      const Eigen::Matrix4d truth = scans[t].pose.inverse () * scans[s].pose; // source to target
      const double true_deg = rotationDeg (truth.block<3, 3> (0, 0));
      if (true_deg > 60.0 || s > t) continue; // one direction per pair
      double fl, rl;
      std::size_t fn, rn;
      pairShares (scans[s], scans[t], truth, max_d, fl, rl, fn, rn);
      if (fn < 1000 || rn < 1000) continue; // too little overlap to register
      double b[kRules];
      int its[kRules];
      for (int r = 0; r < kRules; ++r) {
        const Run run = align (static_cast<Rule> (r), scans[s], scans[t], truth, truth, max_d, iterations, pool);
        b[r] = run.rot_deg;
        its[r] = run.iterations;
        bias[r].push_back (b[r]);
        bias_its[r].push_back (run.iterations);
      }
      for (int k = 0; k < trials; ++k) {
        const Eigen::Matrix4d guess = truth * disturbance (rng, angle, shift);
        for (int r = 0; r < kRules; ++r)
          errors[r].push_back (align (static_cast<Rule> (r), scans[s], scans[t], truth, guess, max_d, iterations, pool).rot_deg);
      }
      char pair[64], ours[64], pcls[64];
      std::snprintf (pair, sizeof pair, "%s>%s", scans[s].name.c_str (), scans[t].name.c_str ());
      std::snprintf (ours, sizeof ours, "%.3f / %.3f / %.3f (%d/%d/%d it)", b[0], b[1], b[2], its[0], its[1], its[2]);
      std::snprintf (pcls, sizeof pcls, "%.3f / %.3f (%d/%d it); mixed %.3f / %.3f", b[3], b[4], its[3], its[4], b[5], b[6]);
      std::printf ("%-18s %6.1f %7.1f%% %7.1f%%  %-48s %-34s\n", pair, true_deg, 100 * fl, 100 * rl, ours, pcls);
      std::fflush (stdout);
    }
  std::printf ("\n%-20s %14s %14s %14s %16s %14s\n", "rule", "median (deg)", "mean (deg)", "worst (deg)", "bias median", "bias its");
  for (int r = 0; r < kRules; ++r) {
    double mean = 0, worst = 0;
    for (double e : errors[r]) {
      mean += e;
      worst = std::max (worst, e);
    }
    mean /= errors[r].empty () ? 1.0 : static_cast<double> (errors[r].size ());
    std::printf ("%-20s %14.3f %14.3f %14.3f %16.3f %14.1f\n", kRuleNames[r], median (errors[r]), mean, worst, median (bias[r]),
                 median (bias_its[r]));
  }
  return 0;
}
