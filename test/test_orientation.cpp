// Consistent normal orientation (Borůvka forest) on analytic surfaces and scans with given normals.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <random>
#include <string>
#include <tuple>
#include <vector>

#include "pcl_multigpu/knn/knn_index.h"
#include "pcl_multigpu/normals/normal_estimation.h"
#include "pcl_multigpu/orientation/normal_orientation.h"
#include "pcl_multigpu/runtime/error.h"
#include "../examples/scan_normals.h"
#include "test_common.h"

using namespace pcl_multigpu_test;
namespace mg = pcl::multigpu;

namespace {

struct Surface
{
  std::vector<float> points, truth; // truth: outward unit normals
};

Surface
sphere (std::size_t n, float noise, std::mt19937& rng)
{
  Surface s;
  std::normal_distribution<float> g (0.f, 1.f);
  for (std::size_t i = 0; i < n; ++i) {
    float v[3] = {g (rng), g (rng), g (rng)};
    const float l = std::sqrt (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    for (int a = 0; a < 3; ++a) {
      s.truth.push_back (v[a] / l);
      s.points.push_back (v[a] / l + noise * g (rng));
    }
  }
  return s;
}

Surface
torus (std::size_t n, float R, float r, float noise, std::mt19937& rng)
{
  Surface s;
  std::uniform_real_distribution<float> u (0.f, 6.2831853f);
  std::normal_distribution<float> g (0.f, 1.f);
  while (s.points.size () < 3 * n) {
    const float a = u (rng), b = u (rng);
    // Area-uniform: accept with probability proportional to R + r cos b.
    if (std::uniform_real_distribution<float> (0.f, R + r) (rng) > R + r * std::cos (b)) continue;
    const float nx = std::cos (b) * std::cos (a), ny = std::cos (b) * std::sin (a), nz = std::sin (b);
    const float c[3] = {R * std::cos (a), R * std::sin (a), 0.f};
    const float nn[3] = {nx, ny, nz};
    for (int k = 0; k < 3; ++k) {
      s.truth.push_back (nn[k]);
      s.points.push_back (c[k] + r * nn[k] + noise * (R + r) * g (rng));
    }
  }
  return s;
}

/** \brief A genus-2 surface, (x (x-1)^2 (x-2) + y^2)^2 + z^2 = 0.01 (two handles), sampled by projecting
 *  random points of its box onto it (Newton steps along the gradient); outward = the gradient. */
Surface
genus2 (std::size_t n, float noise, std::mt19937& rng)
{
  auto f = [] (double x, double y, double z, double g[3]) {
    const double q = x * (x - 1) * (x - 1) * (x - 2) + y * y;
    const double dq = (x - 1) * (x - 1) * (x - 2) + 2 * x * (x - 1) * (x - 2) + x * (x - 1) * (x - 1); // dq/dx
    g[0] = 2 * q * dq;
    g[1] = 2 * q * 2 * y;
    g[2] = 2 * z;
    return q * q + z * z - 0.01;
  };
  Surface s;
  std::uniform_real_distribution<double> ux (-0.2, 2.2), uy (-0.8, 0.8), uz (-0.15, 0.15);
  std::normal_distribution<float> g (0.f, 1.f);
  while (s.points.size () < 3 * n) {
    double p[3] = {ux (rng), uy (rng), uz (rng)}, grad[3];
    double v = 1.0;
    for (int it = 0; it < 40 && std::fabs (v) > 1e-12; ++it) {
      v = f (p[0], p[1], p[2], grad);
      const double g2 = grad[0] * grad[0] + grad[1] * grad[1] + grad[2] * grad[2];
      if (g2 < 1e-20) break;
      for (int a = 0; a < 3; ++a) p[a] -= v * grad[a] / g2;
    }
    if (std::fabs (v) > 1e-9 || !(p[0] > -0.5 && p[0] < 2.5)) continue;
    f (p[0], p[1], p[2], grad);
    const double gl = std::sqrt (grad[0] * grad[0] + grad[1] * grad[1] + grad[2] * grad[2]);
    for (int a = 0; a < 3; ++a) {
      s.truth.push_back (static_cast<float> (grad[a] / gl));
      s.points.push_back (static_cast<float> (p[a]) + noise * 2.4f * g (rng));
    }
  }
  return s;
}

/** \brief Unoriented normals: estimated, then with random signs. */
std::vector<float>
unorientedNormals (const mg::DevicePool::Ptr& pool, const std::vector<float>& pts, std::mt19937& rng, int k = 16)
{
  mg::KnnIndex index (pool);
  index.build (pts.data (), pts.size () / 3, 12, k);
  std::vector<float> out4;
  const float vp[3] = {0.f, 0.f, 0.f};
  pcl::multigpu::normals (index, pts.data (), pts.size () / 3, 12, k, 0.f, vp, out4);
  std::vector<float> n (pts.size ());
  for (std::size_t i = 0; i < pts.size () / 3; ++i) {
    const float s = (rng () & 1) ? 1.f : -1.f;
    for (int a = 0; a < 3; ++a) n[3 * i + a] = s * out4[4 * i + a];
  }
  return n;
}

using OrientBackend = BackendTest;

TEST_P (OrientBackend, ClosedSurfacesComeOutOutward)
{
  // Noise sigma up to 0.5% of the size (sphere diameter 2, torus width 2 (R + r)): `noise` 0.005 and
  // 0.01 are 0.25% and 0.5% for both. Normals from k = 40 (the paper's Table 4): with k = 16 at 0.5%,
  // 1.7% of the torus's normals are off by more than 60 degrees before orientation, and no orientation
  // can be right there; among the others 99.98% came out outward.
  for (float noise : {0.f, 0.005f, 0.01f}) {
    for (int shape = 0; shape < 2; ++shape) {
      const Surface s = shape == 0 ? sphere (30000, noise, rng_) : torus (40000, 1.f, 0.35f, noise, rng_);
      std::vector<float> n = unorientedNormals (pool_, s.points, rng_, 40);
      const mg::OrientationResult r = mg::orientNormals (pool_, s.points.data (), s.points.size () / 3, n.data ());
      // A closed surface has two consistent orientations: the anchor (largest z toward +z) picks outward.
      EXPECT_GE (pcl_multigpu_examples::signAgreement (n, s.truth), 0.999) << (shape ? "torus" : "sphere") << " noise " << noise;
      EXPECT_EQ (r.components, 1u);
      EXPECT_EQ (r.tree_edges, s.points.size () / 3 - 1);
      EXPECT_GT (r.rounds, 0);
    }
  }
}

TEST_P (OrientBackend, Genus2SurfaceComesOutOutward)
{
  // Noise up to 0.5% of the size (0.005: 6% of the handles' thickness). The normals need a large
  // neighbourhood there: measured (60,000 points, 0.5%), the share of normals more than 60 degrees off
  // before orientation is 21.7% with k = 16, 4.0% with k = 40, 0.25% with k = 80, and the share outward
  // after orientation 92.9%, 99.07%, 99.955%. With k = 80 normals the orientation meets 99.9%.
  for (float noise : {0.f, 0.001f, 0.005f}) {
    const Surface s = genus2 (60000, noise, rng_);
    std::vector<float> n = unorientedNormals (pool_, s.points, rng_, 80);
    const mg::OrientationResult r = mg::orientNormals (pool_, s.points.data (), s.points.size () / 3, n.data ());
    EXPECT_GE (pcl_multigpu_examples::signAgreement (n, s.truth), 0.999) << "genus 2, noise " << noise;
    EXPECT_EQ (r.components, 1u);
  }
}

TEST_P (OrientBackend, PiecesGetOneRootEachAndViewpointAnchors)
{
  // Two spheres far apart: two components, each anchored on its own.
  Surface a = sphere (5000, 0.f, rng_), b = sphere (5000, 0.f, rng_);
  for (std::size_t i = 0; i < b.points.size (); i += 3) b.points[i] += 10.f;
  a.points.insert (a.points.end (), b.points.begin (), b.points.end ());
  a.truth.insert (a.truth.end (), b.truth.begin (), b.truth.end ());
  std::vector<float> n = unorientedNormals (pool_, a.points, rng_);
  a.points[0] = NAN; // an invalid point is left alone
  mg::OrientationOptions arrays;
  arrays.per_point = true;
  const mg::OrientationResult r = mg::orientNormals (pool_, a.points.data (), a.points.size () / 3, n.data (), arrays);
  EXPECT_EQ (r.components, 2u);
  EXPECT_EQ (r.valid, a.points.size () / 3 - 1);
  ASSERT_EQ (r.component.size (), a.points.size () / 3);
  EXPECT_EQ (r.component[0], -1);
  EXPECT_EQ (r.flipped_count, static_cast<std::size_t> (std::count (r.flipped.begin (), r.flipped.end (), 1)));
  EXPECT_GE (pcl_multigpu_examples::signAgreement (n, a.truth), 0.999);
  // A viewpoint inside the first sphere: its anchor's normal turns toward it, so that sphere comes out
  // inward, the other (anchored at its point nearest the viewpoint) outward... toward the viewpoint too.
  mg::OrientationOptions o;
  o.use_viewpoint = true;
  o.viewpoint[0] = 5.f; // between the spheres: each one's nearest point faces it, outward for both
  std::vector<float> m = unorientedNormals (pool_, a.points, rng_);
  mg::orientNormals (pool_, a.points.data (), a.points.size () / 3, m.data (), o);
  EXPECT_GE (pcl_multigpu_examples::signAgreement (m, a.truth), 0.999);
}

TEST_P (OrientBackend, ScanWithGivenNormals)
{
  // kitten.xyz carries oriented normals. (cube.pwn's are not: every one has a non-negative axis
  // component, on opposite faces alike, so sign agreement with it means nothing (its own axes oriented
  // agree 49.9% with it, bench/normals); building.ply's signs are mixed inside its planes:
  // BuildingGivenNormalsAreNoOrientation.)
  for (const char* name : {"models/kitten.xyz"}) {
    const std::string path = dataPath (name);
    if (path.empty ()) GTEST_SKIP () << noData (name);
    std::vector<float> pts, truth;
    ASSERT_TRUE (pcl_multigpu_examples::readScanWithNormals (path, pts, truth)) << name;
    ASSERT_GT (pts.size (), 3000u) << name;
    std::vector<float> n = unorientedNormals (pool_, pts, rng_);
    mg::orientNormals (pool_, pts.data (), pts.size () / 3, n.data ());
    double agree = pcl_multigpu_examples::signAgreement (n, truth);
    agree = std::max (agree, 1.0 - agree); // a closed scan's global sign is the anchor's choice
    EXPECT_GE (agree, 0.99) << name;
  }
}

TEST_P (OrientBackend, SameForestOnEveryBackendAndSplit)
{
  const Surface s = torus (20000, 1.f, 0.3f, 0.003f, rng_);
  std::vector<float> n = unorientedNormals (pool_, s.points, rng_);
  std::vector<float> n1 = n;
  const auto one = mg::DevicePool::create ("cpu");
  mg::OrientationOptions o;
  o.per_point = true;
  const mg::OrientationResult a = mg::orientNormals (pool_, s.points.data (), s.points.size () / 3, n.data (), o);
  const mg::OrientationResult b = mg::orientNormals (one, s.points.data (), s.points.size () / 3, n1.data (), o);
  ASSERT_EQ (a.forest.size (), s.points.size () / 3 - 1);
  EXPECT_EQ (a.forest, b.forest);
  EXPECT_EQ (a.flipped, b.flipped);
  EXPECT_EQ (a.component, b.component);
  EXPECT_EQ (a.flipped_count, b.flipped_count);
  EXPECT_EQ (n, n1);
  // Without the arrays: the same flips, the counts alone.
  std::vector<float> n2 = n1;
  for (std::size_t i = 0; i < n2.size (); i += 21) // unorient every seventh normal again
    for (int c = 0; c < 3; ++c) n2[i + c] = -n2[i + c];
  std::vector<float> n3 = n2;
  mg::OrientationOptions counts;
  const mg::OrientationResult c = mg::orientNormals (pool_, s.points.data (), s.points.size () / 3, n2.data (), counts);
  const mg::OrientationResult d = mg::orientNormals (one, s.points.data (), s.points.size () / 3, n3.data (), counts);
  EXPECT_TRUE (c.forest.empty () && c.flipped.empty () && c.component.empty ());
  EXPECT_EQ (c.tree_edges, a.tree_edges);
  EXPECT_EQ (c.components, 1u);
  EXPECT_EQ (c.flipped_count, d.flipped_count);
  EXPECT_EQ (n2, n3);
}

TEST_P (OrientBackend, OnTheNormalsIndexAsOnItsOwn)
{
  // A pipeline's call: the normals' index reused for the graph, the normals in selfNormals'
  // rows of four (the curvature left alone). The same flips as the packed call with its own index.
  const Surface s = torus (30000, 1.f, 0.35f, 0.004f, rng_);
  const std::size_t n = s.points.size () / 3;
  mg::KnnIndex index (pool_);
  index.build (s.points.data (), n, 12, 40);
  std::vector<float> out4;
  const float vp[3] = {0.f, 0.f, 0.f};
  pcl::multigpu::selfNormals (index, 40, 0.f, vp, out4);
  std::vector<float> packed (3 * n);
  for (std::size_t i = 0; i < n; ++i) {
    const float sign = (rng_ () & 1) ? 1.f : -1.f;
    for (int a = 0; a < 3; ++a) packed[3 * i + a] = out4[4 * i + a] *= sign;
  }
  const std::vector<float> before = out4;
  mg::OrientationOptions o;
  o.per_point = true;
  const mg::OrientationResult a = mg::orientNormals (index, s.points.data (), out4.data (), 4, o);
  const mg::OrientationResult b = mg::orientNormals (pool_, s.points.data (), n, packed.data (), o);
  EXPECT_EQ (a.forest, b.forest);
  EXPECT_EQ (a.flipped, b.flipped);
  EXPECT_EQ (a.components, 1u);
  std::size_t differ = 0;
  for (std::size_t i = 0; i < n; ++i) {
    for (int c = 0; c < 3; ++c) differ += out4[4 * i + c] != packed[3 * i + c];
    differ += out4[4 * i + 3] != before[4 * i + 3]; // the curvature untouched
  }
  EXPECT_EQ (differ, 0u);
  EXPECT_GE (pcl_multigpu_examples::signAgreement (packed, s.truth), 0.999);
  EXPECT_THROW (mg::orientNormals (index, s.points.data (), out4.data (), 2, o), mg::InvalidArgument);
  // Both steps in one call (on GPUs the normals stay there in between): the same rows, bit for bit (the
  // result does not depend on the signs the normals came in with), the same forest.
  std::vector<float> fused;
  const mg::OrientationResult c = mg::orientedNormals (index, s.points.data (), 40, 0.f, vp, fused, o);
  ASSERT_EQ (fused.size (), out4.size ());
  EXPECT_EQ (c.forest, a.forest);
  differ = 0;
  for (std::size_t i = 0; i < fused.size (); ++i) differ += !(fused[i] == out4[i] || (std::isnan (fused[i]) && std::isnan (out4[i])));
  EXPECT_EQ (differ, 0u);
  EXPECT_EQ (c.tree_edges, n - 1);
}

/** \brief Every (step, done, total) call of an OrientationProgress. */
using StepCalls = std::vector<std::tuple<std::string, std::size_t, std::size_t>>;

/** \brief The steps in the order they came, each begun with done 0, done never decreasing within it and
 *  ended with done == total. */
std::vector<std::string>
checkedSteps (const StepCalls& calls)
{
  std::vector<std::string> steps;
  for (std::size_t i = 0; i < calls.size (); ++i) {
    const auto& [step, done, total] = calls[i];
    const bool first = i == 0 || std::get<0> (calls[i - 1]) != step;
    const bool last = i + 1 == calls.size () || std::get<0> (calls[i + 1]) != step;
    if (first) {
      steps.push_back (step);
      EXPECT_EQ (done, 0u) << step;
    } else {
      EXPECT_GE (done, std::get<1> (calls[i - 1])) << step << " call " << i;
    }
    EXPECT_LE (done, total) << step;
    if (last) EXPECT_EQ (done, total) << step;
  }
  return steps;
}

TEST_P (OrientBackend, ProgressCallbackTellsTheStepsAndChangesNothing)
{
  // The index, the graph, then the forest's rounds (its edges so far, of n - 1); the same forest and
  // flips as without the callback. orientedNormals tells the normals first.
  const Surface s = torus (30000, 1.f, 0.3f, 0.003f, rng_);
  const std::size_t n = s.points.size () / 3;
  const std::vector<float> n0 = unorientedNormals (pool_, s.points, rng_);
  std::vector<float> plain = n0, told = n0;
  mg::OrientationOptions o;
  o.per_point = true;
  const mg::OrientationResult a = mg::orientNormals (pool_, s.points.data (), n, plain.data (), o);
  StepCalls calls;
  o.progress = [&calls] (const char* step, std::size_t done, std::size_t total) { calls.emplace_back (step, done, total); };
  const mg::OrientationResult b = mg::orientNormals (pool_, s.points.data (), n, told.data (), o);
  EXPECT_EQ (checkedSteps (calls), (std::vector<std::string>{"index", "graph", "forest"}));
  std::size_t rounds_told = 0;
  for (const auto& c : calls) rounds_told += std::get<0> (c) == "forest" && std::get<1> (c) > 0 && std::get<1> (c) < n - 1 ? 1 : 0;
  EXPECT_GE (rounds_told, 1u); // the rounds before the last one
  EXPECT_EQ (std::get<2> (calls.back ()), n - 1);
  EXPECT_EQ (a.forest, b.forest);
  EXPECT_EQ (a.flipped, b.flipped);
  EXPECT_EQ (a.rounds, b.rounds);
  EXPECT_EQ (plain, told);
  // Normals and orientation in one pass.
  mg::KnnIndex index (pool_);
  index.build (s.points.data (), n, 12, 16);
  const float vp[3] = {0.f, 0.f, 0.f};
  std::vector<float> fused_plain, fused_told;
  mg::OrientationOptions q;
  const mg::OrientationResult c = mg::orientedNormals (index, s.points.data (), 16, 0.f, vp, fused_plain, q);
  calls.clear ();
  q.progress = o.progress;
  const mg::OrientationResult d = mg::orientedNormals (index, s.points.data (), 16, 0.f, vp, fused_told, q);
  EXPECT_EQ (checkedSteps (calls), (std::vector<std::string>{"normals", "graph", "forest"}));
  EXPECT_EQ (c.tree_edges, d.tree_edges);
  ASSERT_EQ (fused_plain.size (), fused_told.size ());
  std::size_t differ = 0;
  for (std::size_t i = 0; i < fused_plain.size (); ++i)
    differ += !(fused_plain[i] == fused_told[i] || (std::isnan (fused_plain[i]) && std::isnan (fused_told[i])));
  EXPECT_EQ (differ, 0u);
}

TEST_P (OrientBackend, BuildingScanAcrossCreases)
{
  // building.ply: roofs, walls and ground meeting at sharp edges, normals given outward. Crossing a
  // right-angled edge, n_u . n_v says nothing; the crease-aware relation (OrientGraph::relation) does.
  // Measured with k = 40 normals and k = 12 orientation: 86.9% in sign with the given normals (43% with
  // Hoppe's n_u . n_v alone, the default). The 99% is out of any orientation's reach on this file
  // (BuildingGivenNormalsAreNoOrientation): this guards what there is.
  const std::string path = dataPath ("models/building.ply");
  if (path.empty ()) GTEST_SKIP () << noData ("models/building.ply");
  std::vector<float> pts, truth;
  ASSERT_TRUE (pcl_multigpu_examples::readScanWithNormals (path, pts, truth));
  ASSERT_EQ (pts.size (), 300000u);
  std::vector<float> n = unorientedNormals (pool_, pts, rng_, 40);
  std::vector<float> hoppe = n;
  mg::OrientationOptions o;
  o.crease_aware = true;
  mg::orientNormals (pool_, pts.data (), pts.size () / 3, n.data (), o);
  mg::orientNormals (pool_, pts.data (), pts.size () / 3, hoppe.data ());
  std::printf ("[ info     ] building.ply: %.2f%% in sign crease-aware, %.2f%% Hoppe's\n", 100 * pcl_multigpu_examples::signAgreement (n, truth), 100 * pcl_multigpu_examples::signAgreement (hoppe, truth));
  EXPECT_GE (pcl_multigpu_examples::signAgreement (n, truth), 0.85);
  EXPECT_GT (pcl_multigpu_examples::signAgreement (n, truth), pcl_multigpu_examples::signAgreement (hoppe, truth));
}

TEST_P (OrientBackend, BuildingGivenNormalsAreNoOrientation)
{
  // building.ply's given normals are not a consistent orientation, so sign agreement with them cannot
  // reach the 99% whatever the method: inside single planar segments (its segment_index) the
  // signs are mixed (segment 1, a wall of 6,460 points: 730 point the other way, spread over the whole
  // wall, at the same offset from its plane), so an orientation constant over each plane agrees with at
  // most 98.41% of the points even with every unlabelled point counted as right; and the given normals
  // themselves come back from the orientation (which makes neighbours agree, whatever signs it is given)
  // at 56.6% (crease-aware 44.2%), where a consistent reference (kitten.xyz, ScanWithGivenNormals) comes
  // back whole.
  const std::string path = dataPath ("models/building.ply");
  if (path.empty ()) GTEST_SKIP () << noData ("models/building.ply");
  std::vector<float> pts, truth;
  std::vector<int> segment;
  ASSERT_TRUE (pcl_multigpu_examples::readScanWithNormals (path, pts, truth, &segment));
  ASSERT_EQ (segment.size (), pts.size () / 3);
  const double bound = pcl_multigpu_examples::planarSignBound (truth, segment);
  std::printf ("[ info     ] building.ply: at most %.2f%% for an orientation constant over each planar segment\n", 100 * bound);
  EXPECT_LT (bound, 0.99);
  EXPECT_GT (bound, 0.95);
  std::vector<float> axes = truth;
  mg::orientNormals (pool_, pts.data (), pts.size () / 3, axes.data ());
  const double back = pcl_multigpu_examples::signAgreement (axes, truth);
  std::printf ("[ info     ] building.ply: its own normals oriented: %.2f%% in sign with them\n", 100 * back);
  EXPECT_LT (std::max (back, 1.0 - back), 0.9);
}

INSTANTIATE_TEST_SUITE_P (Backends, OrientBackend, testing::ValuesIn (backendSpecs ()), specName);

} // namespace
