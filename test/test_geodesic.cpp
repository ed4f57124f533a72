// Geodesic distances over the elliptic Gabriel graph: against Boost Graph's Dijkstra on the same graph,
// against great circles on a sphere, round a hole in a plane, and on bad input.
#include <boost/graph/adjacency_list.hpp>
#include <boost/graph/dijkstra_shortest_paths.hpp>

#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <limits>
#include <memory>
#include <random>
#include <vector>

#include "pcl/multigpu/geodesic_distance.h"
#include "pcl_multigpu/geodesic/geodesic_distance.h"
#include "test_common.h"
#include "../examples/scan_normals.h"

using namespace pcl_multigpu_test;
namespace mg = pcl::multigpu;

namespace {

Cloud
sphere (std::size_t n, float noise, std::uint32_t seed)
{
  std::mt19937 rng (seed);
  std::normal_distribution<float> g (0.f, 1.f);
  Cloud c (3 * n);
  for (std::size_t i = 0; i < n; ++i) {
    float v[3] = {g (rng), g (rng), g (rng)};
    const float l = std::sqrt (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    for (int a = 0; a < 3; ++a) c[3 * i + a] = v[a] / l + noise * g (rng);
  }
  return c;
}

class Geodesic : public BackendTest
{};

} // namespace

TEST_P (Geodesic, SameDistancesAsBoostDijkstra)
{
  Cloud c = sphere (5000, 0.005f, 3);
  for (std::size_t i = 0; i < 10; ++i) c[3 * (97 * i + 1)] = NAN;
  const mg::GeodesicGraph g = mg::gabrielGraph (pool_, c.data (), size (c), 12, 20, 0.65f);
  ASSERT_EQ (g.offsets.size (), size (c) + 1);
  // Symmetric, no self loops, NaN points isolated.
  for (std::size_t i = 0; i < g.n; ++i)
    for (std::int64_t e = g.offsets[i]; e < g.offsets[i + 1]; ++e) {
      const std::int32_t j = g.nbr[static_cast<std::size_t> (e)];
      ASSERT_NE (static_cast<std::size_t> (j), i);
      ASSERT_TRUE (std::binary_search (g.nbr.begin () + g.offsets[static_cast<std::size_t> (j)], g.nbr.begin () + g.offsets[static_cast<std::size_t> (j) + 1],
                                       static_cast<std::int32_t> (i)));
    }
  for (std::size_t i = 0; i < 10; ++i) EXPECT_EQ (g.offsets[97 * i + 2], g.offsets[97 * i + 1]);

  using BG = boost::adjacency_list<boost::vecS, boost::vecS, boost::undirectedS, boost::no_property, boost::property<boost::edge_weight_t, double>>;
  BG bg (g.n);
  for (std::size_t i = 0; i < g.n; ++i)
    for (std::int64_t e = g.offsets[i]; e < g.offsets[i + 1]; ++e)
      if (static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]) > i)
        boost::add_edge (i, static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]), double (g.length[static_cast<std::size_t> (e)]), bg);
  const std::vector<std::int32_t> sources = {0, 1234, 4321};
  mg::GeodesicField f;
  mg::geodesicDistances (g, sources.data (), sources.size (), f);
  std::vector<std::vector<double>> ref (sources.size (), std::vector<double> (g.n));
  for (std::size_t s = 0; s < sources.size (); ++s)
    boost::dijkstra_shortest_paths (bg, static_cast<std::size_t> (sources[s]), boost::distance_map (ref[s].data ()));
  std::size_t unreachable = 0;
  for (std::size_t v = 0; v < g.n; ++v) {
    double best = std::numeric_limits<double>::max ();
    int arg = -1;
    for (std::size_t s = 0; s < sources.size (); ++s)
      if (ref[s][v] < best) {
        best = ref[s][v];
        arg = static_cast<int> (s);
      }
    if (best == std::numeric_limits<double>::max ()) { // Boost's "infinity"
      ++unreachable;
      EXPECT_TRUE (std::isinf (f.distance[v]));
      EXPECT_EQ (f.source[v], -1);
      continue;
    }
    ASSERT_NEAR (f.distance[v], best, 1e-9 * (1 + best)) << v;
    EXPECT_EQ (f.source[v], arg) << v;
    if (f.predecessor[v] >= 0) { // the forest is a shortest-path forest
      const std::size_t u = static_cast<std::size_t> (f.predecessor[v]);
      const auto it = std::find (g.nbr.begin () + g.offsets[v], g.nbr.begin () + g.offsets[v + 1], static_cast<std::int32_t> (u));
      ASSERT_NE (it, g.nbr.begin () + g.offsets[v + 1]);
      EXPECT_NEAR (f.distance[v], f.distance[u] + g.length[static_cast<std::size_t> (it - g.nbr.begin ())], 1e-12 * (1 + best));
    } else {
      EXPECT_EQ (f.distance[v], 0.0);
    }
  }
  EXPECT_EQ (unreachable, 10u); // the NaN points
  const std::vector<std::int32_t> path = mg::shortestPath (f, 2500);
  ASSERT_FALSE (path.empty ());
  EXPECT_EQ (path.back (), 2500);
  EXPECT_EQ (path.front (), sources[static_cast<std::size_t> (f.source[2500])]);
}

TEST_P (Geodesic, SphereDistancesFollowGreatCircles)
{
  // Graph distances on a 20k-point unit sphere against great-circle arcs: never shorter than the chord,
  // and within the graph's metrication error of the arc (measured, k = 30, alpha = 0.65: mean 4.3%, worst
  // 11.5% longer; the path refinement of the geodesic issue is what brings lengths to 0.5%).
  const Cloud c = sphere (20000, 0.f, 5);
  const mg::GeodesicGraph g = mg::gabrielGraph (pool_, c.data (), size (c), 12, 30, 0.65f);
  const std::int32_t src = 0;
  mg::GeodesicField f;
  mg::geodesicDistances (g, &src, 1, f);
  double worst = 0, sum = 0;
  std::size_t m = 0;
  for (std::size_t v = 1; v < size (c); ++v) {
    const double dot = c[0] * c[3 * v] + c[1] * c[3 * v + 1] + c[2] * c[3 * v + 2];
    const double arc = std::acos (std::max (-1.0, std::min (1.0, dot)));
    if (arc < 0.3) continue; // relative error of very short paths is dominated by the spacing
    ASSERT_TRUE (std::isfinite (f.distance[v]));
    const double rel = f.distance[v] / arc - 1.0;
    EXPECT_GE (f.distance[v], 2 * std::sin (arc / 2) - 1e-6); // at least the chord
    worst = std::max (worst, rel);
    sum += rel;
    ++m;
  }
  std::printf ("[ info     ] graph distance / great circle - 1: mean %.4f, worst %.4f\n", sum / m, worst);
  EXPECT_LT (sum / m, 0.06);
  EXPECT_LT (worst, 0.15);
}

TEST_P (Geodesic, PathsGoRoundAHole)
{
  // A plane [-1, 1]^2 with a hole of radius 0.3 at the origin: from (-0.8, 0) to (0.8, 0) the path goes
  // round, at least as long as the half circle route's lower bound, and never through the hole.
  std::mt19937 rng (7);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  cloud->push_back (pcl::PointXYZ (-0.8f, 0.f, 0.f));
  cloud->push_back (pcl::PointXYZ (0.8f, 0.f, 0.f));
  while (cloud->size () < 20000) {
    const float x = u (rng), y = u (rng);
    if (x * x + y * y < 0.09f) continue;
    cloud->push_back (pcl::PointXYZ (x, y, 0.f));
  }
  mg::GeodesicDistance<pcl::PointXYZ> gd;
  gd.setDevicePool (pool_);
  gd.setInputCloud (cloud);
  mg::GeodesicField f;
  ASSERT_TRUE (gd.compute (pcl::Indices{0}, f));
  const std::vector<std::int32_t> path = mg::shortestPath (f, 1);
  ASSERT_GE (path.size (), 3u);
  for (std::int32_t v : path) {
    const auto& p = (*cloud)[static_cast<std::size_t> (v)];
    EXPECT_GE (p.x * p.x + p.y * p.y, 0.09f - 1e-6f);
  }
  // The shortest way round: tangents from the endpoints to the circle and the arc between them.
  const double r = 0.3, a = 0.8, tangent = std::sqrt (a * a - r * r), arc = r * (M_PI - 2 * std::acos (r / a));
  const double exact = 2 * tangent + arc;
  std::printf ("[ info     ] round the hole: graph %.4f, exact %.4f (straight line 1.6)\n", f.distance[1], exact);
  EXPECT_GT (f.distance[1], exact * (1 - 1e-6));
  EXPECT_LT (f.distance[1], exact * 1.08);
  // Bad sources: an error, not a crash.
  EXPECT_FALSE (gd.compute (pcl::Indices{-1}, f));
  EXPECT_FALSE (gd.compute (pcl::Indices{0, 0}, f));
}

namespace {

/** \brief Field equality: distances bit for bit, sources and predecessors. */
void
expectSameField (const mg::GeodesicField& a, const mg::GeodesicField& b, const char* what)
{
  ASSERT_EQ (a.distance.size (), b.distance.size ()) << what;
  std::size_t bad_d = 0, bad_s = 0, bad_p = 0;
  for (std::size_t i = 0; i < a.distance.size (); ++i) {
    bad_d += !(a.distance[i] == b.distance[i] || (std::isinf (a.distance[i]) && std::isinf (b.distance[i])));
    bad_s += a.source[i] != b.source[i];
    bad_p += a.predecessor[i] != b.predecessor[i];
  }
  EXPECT_EQ (bad_d, 0u) << what << ": distances differ";
  EXPECT_EQ (bad_s, 0u) << what << ": sources differ";
  EXPECT_EQ (bad_p, 0u) << what << ": predecessors differ";
}

} // namespace

TEST_P (Geodesic, SearchOnThePoolIsTheHostDijkstra)
{
  // GeodesicSearch on the pool (near-far rounds on CUDA) against the host Dijkstra / A* on the same graph:
  // the same distances bit for bit, the same sources and predecessors, the same A* paths, with the early
  // stops (points not settled: +inf or above the bound). Two clouds: a noisy sphere with NaN points and
  // a far second component, and a regular lattice (many equally short paths: the tie rules). On CPU
  // devices GeodesicSearch is the host code itself, so there the equalities hold by construction and what
  // the test checks is the bounded and stopped searches against the full one, the batches and bad input;
  // the CUDA instances are the real comparison.
  Cloud c = sphere (30000, 0.004f, 21);
  for (std::size_t i = 0; i < 8; ++i) c[3 * (331 * i + 5)] = NAN;
  for (int i = 0; i < 400; ++i) { // a small far blob: another component
    const float t = 0.05f * static_cast<float> (i % 20), u = 0.05f * static_cast<float> (i / 20);
    c.insert (c.end (), {10.f + t, 10.f + u, 0.f});
  }
  Cloud lattice;
  for (int y = 0; y < 120; ++y)
    for (int x = 0; x < 120; ++x) lattice.insert (lattice.end (), {0.01f * x, 0.01f * y, 0.f});
  for (const Cloud* cloud : {&c, &lattice}) {
    const std::size_t n = size (*cloud);
    auto g = std::make_shared<const mg::GeodesicGraph> (mg::gabrielGraph (pool_, cloud->data (), n, 12, 20, 0.65f));
    mg::GeodesicSearch search (pool_, g, cloud->data ());
    std::mt19937 rng (17);
    const std::vector<std::int32_t> one = {static_cast<std::int32_t> (rng () % n)};
    std::vector<std::int32_t> many;
    for (int s = 0; s < 40; ++s) {
      const std::int32_t v = static_cast<std::int32_t> (rng () % n);
      if (std::find (many.begin (), many.end (), v) == many.end ()) many.push_back (v);
    }
    if (cloud == &lattice) many.insert (many.end (), {0, 119, 14280, 14399}); // the corners: symmetric ties
    for (const std::vector<std::int32_t>* sources : std::initializer_list<const std::vector<std::int32_t>*>{&one, &many}) {
      mg::GeodesicField host, dev;
      mg::geodesicDistances (*g, sources->data (), sources->size (), host);
      search.distances (sources->data (), sources->size (), dev);
      expectSameField (host, dev, sources == &one ? "one source" : "many sources");
      // Bounded and stopped searches: exact wherever the host's full field is within reach.
      const double bound = 0.3;
      mg::GeodesicField near, stopped;
      search.distances (sources->data (), sources->size (), near, -1, bound);
      const std::int32_t target = static_cast<std::int32_t> (rng () % n);
      search.distances (sources->data (), sources->size (), stopped, target);
      std::size_t inside = 0;
      for (std::size_t i = 0; i < n; ++i) {
        if (host.distance[i] <= bound) {
          ++inside;
          ASSERT_EQ (near.distance[i], host.distance[i]) << i;
          ASSERT_EQ (near.source[i], host.source[i]) << i;
        } else {
          ASSERT_GT (near.distance[i], bound) << i;
        }
        if (host.distance[i] <= host.distance[static_cast<std::size_t> (target)]) ASSERT_EQ (stopped.distance[i], host.distance[i]) << i;
      }
      EXPECT_GT (inside, 0u);
    }
    // A* paths, one at a time and in a batch (split over the logical devices), unreachable ones included.
    std::vector<std::pair<std::int32_t, std::int32_t>> pairs;
    for (int t = 0; t < 12; ++t) pairs.emplace_back (static_cast<std::int32_t> (rng () % n), static_cast<std::int32_t> (rng () % n));
    pairs.emplace_back (0, 0);
    if (cloud == &c) pairs.emplace_back (3, static_cast<std::int32_t> (n - 1)); // to the far blob
    std::vector<std::vector<std::int32_t>> batch;
    std::vector<double> batch_len;
    search.paths (pairs, batch, batch_len);
    ASSERT_EQ (batch.size (), pairs.size ());
    for (std::size_t t = 0; t < pairs.size (); ++t) {
      double hl = 0, dl = 0;
      const std::vector<std::int32_t> hp = mg::shortestPathAStar (*g, cloud->data (), pairs[t].first, pairs[t].second, hl);
      const std::vector<std::int32_t> dp = search.path (pairs[t].first, pairs[t].second, dl);
      EXPECT_EQ (hp, dp) << t;
      EXPECT_EQ (hp, batch[t]) << t;
      if (hp.empty ()) {
        EXPECT_TRUE (std::isinf (dl) && std::isinf (batch_len[t])) << t;
      } else {
        EXPECT_EQ (hl, dl) << t;
        EXPECT_EQ (hl, batch_len[t]) << t;
      }
    }
    {
      // The device batch with its blocks reused (3 blocks for 5 x the pairs: each block's arrays put back
      // to rest between its searches) and a first pool of 40 entries (most paths do not fit: they run
      // again into a larger one); two calls. The same paths.
      const std::int32_t bad_target[1] = {static_cast<std::int32_t> (n)};
      mg::GeodesicSearch small (pool_, g, cloud->data ());
      mg::SsspOptions few;
      few.max_batch_blocks = 3;
      few.first_path_pool = 40;
      small.setOptions (few);
      std::vector<std::pair<std::int32_t, std::int32_t>> many_pairs;
      for (int r = 0; r < 5; ++r)
        for (const auto& p : pairs) many_pairs.push_back (r % 2 ? std::make_pair (p.second, p.first) : p);
      for (int call = 0; call < 2; ++call) {
        std::vector<std::vector<std::int32_t>> ids;
        std::vector<double> len;
        small.paths (many_pairs, ids, len);
        ASSERT_EQ (ids.size (), many_pairs.size ());
        for (std::size_t t = 0; t < many_pairs.size (); ++t) {
          double hl = 0;
          EXPECT_EQ (mg::shortestPathAStar (*g, cloud->data (), many_pairs[t].first, many_pairs[t].second, hl), ids[t]) << call << " " << t;
          EXPECT_TRUE (hl == len[t] || (std::isinf (hl) && std::isinf (len[t]))) << call << " " << t;
        }
      }
      // Many-to-many distances on the same engine (blocks reused): geodesicDistancesTo's, bit for bit,
      // unreachable targets (the far blob, a NaN point) +inf, a target given twice, a source among them.
      std::vector<std::int32_t> targets;
      for (int j = 0; j < 25; ++j) targets.push_back (static_cast<std::int32_t> (rng () % n));
      targets.push_back (targets[3]);
      targets.push_back (many[0]);
      if (cloud == &c) targets.insert (targets.end (), {static_cast<std::int32_t> (n - 1), 5});
      for (int call = 0; call < 2; ++call) {
        std::vector<double> dm;
        small.distancesBetween (many.data (), many.size (), targets.data (), targets.size (), dm);
        ASSERT_EQ (dm.size (), many.size () * targets.size ());
        for (std::size_t s = 0; s < many.size (); ++s) {
          const std::vector<double> ref = mg::geodesicDistancesTo (*g, many[s], targets);
          for (std::size_t j = 0; j < targets.size (); ++j)
            EXPECT_TRUE (ref[j] == dm[s * targets.size () + j] || (std::isinf (ref[j]) && std::isinf (dm[s * targets.size () + j])))
                << call << " " << s << " " << j << ": " << ref[j] << " vs " << dm[s * targets.size () + j];
        }
      }
      // The pairwise distances of one list (upper): source s wants only the entries after it, the
      // others +inf; the last entry is no source (m = t - 1), and a point given twice is its own pair.
      {
        std::vector<double> du;
        small.distancesBetween (targets.data (), targets.size () - 1, targets.data (), targets.size (), du, true);
        ASSERT_EQ (du.size (), (targets.size () - 1) * targets.size ());
        for (std::size_t s = 0; s + 1 < targets.size (); ++s) {
          const std::vector<double> ref = mg::geodesicDistancesTo (*g, targets[s], targets);
          for (std::size_t j = 0; j < targets.size (); ++j) {
            const double v = du[s * targets.size () + j];
            if (j <= s) EXPECT_TRUE (std::isinf (v)) << s << " " << j;
            else EXPECT_TRUE (ref[j] == v || (std::isinf (ref[j]) && std::isinf (v))) << s << " " << j << ": " << ref[j] << " vs " << v;
          }
        }
        // Every entry a source (m = t): the last one wants nothing, its row all +inf; the others as above.
        std::vector<double> dt;
        small.distancesBetween (targets.data (), targets.size (), targets.data (), targets.size (), dt, true);
        ASSERT_EQ (dt.size (), targets.size () * targets.size ());
        for (std::size_t j = 0; j < targets.size (); ++j) EXPECT_TRUE (std::isinf (dt[(targets.size () - 1) * targets.size () + j])) << j;
        for (std::size_t k = 0; k < du.size (); ++k) EXPECT_TRUE (du[k] == dt[k] || (std::isinf (du[k]) && std::isinf (dt[k]))) << k;
        EXPECT_THROW (small.distancesBetween (targets.data (), targets.size (), targets.data (), 2, du, true), mg::InvalidArgument);
        // More sources than one device call takes (chunks of 2^25 / t = 5592 sources at t = 6000): each
        // chunk's searches know their entry by the chunk's base. CUDA only (the host rows have no chunks,
        // and 6000 host searches would cost the CPU suite seconds); points of the sphere only (a row
        // waiting for an unreachable point searches its whole component), on the default engine.
        if (pool_->device (0).isCuda () && cloud == &c) {
          const std::size_t t = 6000;
          std::vector<std::int32_t> list;
          while (list.size () < t) {
            const std::int32_t v = static_cast<std::int32_t> (rng () % 30000);
            if (!std::isnan (c[3 * static_cast<std::size_t> (v)])) list.push_back (v);
          }
          std::vector<double> dl;
          search.distancesBetween (list.data (), t, list.data (), t, dl, true);
          for (std::size_t s : {std::size_t (0), std::size_t (1), std::size_t (5591), std::size_t (5592), std::size_t (5593), t - 2, t - 1}) {
            const std::vector<double> ref = mg::geodesicDistancesTo (*g, list[s], list);
            std::size_t bad = 0;
            for (std::size_t j = 0; j < t; ++j) {
              const double v = dl[s * t + j];
              bad += j <= s ? !std::isinf (v) : !(ref[j] == v || (std::isinf (ref[j]) && std::isinf (v)));
            }
            EXPECT_EQ (bad, 0u) << "row " << s;
          }
        }
      }
      std::vector<double> none;
      small.distancesBetween (many.data (), 0, targets.data (), targets.size (), none);
      EXPECT_TRUE (none.empty ());
      EXPECT_THROW (small.distancesBetween (many.data (), 1, bad_target, 1, none), mg::InvalidArgument);
    }
    if (cloud == &c) {
      double l = 0;
      EXPECT_TRUE (search.path (3, static_cast<std::int32_t> (n - 1), l).empty ());
      EXPECT_TRUE (std::isinf (l));
      EXPECT_TRUE (search.path (3, 5, l).empty ()); // 5 is a NaN point
    }
    // Bad input: an error.
    mg::GeodesicField f;
    const std::int32_t bad[2] = {-1, static_cast<std::int32_t> (n)};
    EXPECT_THROW (search.distances (bad, 1, f), mg::InvalidArgument);
    EXPECT_THROW (search.distances (bad + 1, 1, f), mg::InvalidArgument);
    const std::int32_t twice[2] = {3, 3};
    EXPECT_THROW (search.distances (twice, 2, f), mg::InvalidArgument);
    double l = 0;
    EXPECT_THROW (search.path (0, static_cast<std::int32_t> (n), l), mg::InvalidArgument);
  }
}

INSTANTIATE_TEST_SUITE_P (Backends, Geodesic, testing::Values ("cpu", "cpu:3", "cuda:0", "cuda:0x2"), specName);

#include "pcl_multigpu/geodesic/geodesic_path.h"

TEST_P (Geodesic, ReusedNeighbourhoodsGiveTheSamePaths)
{
  // The refinement's neighbour lists reused from one iteration to the next (NeighbourCache) against a grid
  // query every time: the same points and lengths bit for bit, on a noisy sphere with uneven sampling
  // (a denser cap) and on a small cloud where fewer than 64 neighbours exist near the ends.
  Cloud c = sphere (60000, 0.004f, 31);
  Cloud cap = sphere (20000, 0.004f, 32);
  for (std::size_t i = 0; i < size (cap); ++i)
    if (cap[3 * i + 2] > 0.6f) c.insert (c.end (), &cap[3 * i], &cap[3 * i] + 3);
  Cloud tiny = sphere (300, 0.f, 33);
  for (const Cloud* cloud : {&c, &tiny}) {
    mg::GeodesicPathSolver solver (pool_, cloud->data (), size (*cloud), 12);
    std::mt19937 rng (5);
    std::vector<std::pair<std::int32_t, std::int32_t>> pairs;
    for (int t = 0; t < 12; ++t) pairs.emplace_back (static_cast<std::int32_t> (rng () % size (*cloud)), static_cast<std::int32_t> (rng () % size (*cloud)));
    std::vector<mg::GeodesicPathResult> with, without;
    with.resize (pairs.size ());
    without.resize (pairs.size ());
    solver.paths (pairs, 0, pairs.size (), with, 100, 2);
    solver.setNeighbourReuse (false);
    solver.paths (pairs, 0, pairs.size (), without, 100, 2);
    solver.setNeighbourReuse (true);
    std::size_t refined = 0;
    for (std::size_t t = 0; t < pairs.size (); ++t) {
      EXPECT_EQ (with[t].points, without[t].points) << t;
      EXPECT_EQ (with[t].length, without[t].length) << t;
      EXPECT_EQ (with[t].iterations, without[t].iterations) << t;
      refined += with[t].iterations > 0;
    }
    if (cloud == &c) EXPECT_GT (refined, 8u); // the comparison is of refined paths, not of trivial ones
  }
}

TEST_P (Geodesic, PathsOnASphereAndAPlaneApproachTheExactGeodesic)
{
  // 100k points on the unit sphere, endpoints 90 degrees apart on a great circle: exact length pi / 2.
  Cloud c = sphere (100000, 0.f, 9);
  const float a[3] = {1.f, 0.f, 0.f}, b[3] = {0.f, 1.f, 0.f};
  c.insert (c.end (), a, a + 3);
  c.insert (c.end (), b, b + 3);
  const std::int32_t ia = static_cast<std::int32_t> (size (c) - 2), ib = static_cast<std::int32_t> (size (c) - 1);
  mg::GeodesicPathSolver solver (pool_, c.data (), size (c), 12);
  const mg::GeodesicPathResult r = solver.path (ia, ib);
  ASSERT_TRUE (r.reachable);
  const double exact = M_PI / 2;
  std::printf ("[ info     ] sphere: Dijkstra %.5f, refined %.5f, exact %.5f (%.3f%%); curvature %.4f -> %.4f (%.1fx), %d iterations, "
               "%zu points\n",
               r.dijkstra_length, r.length, exact, 100 * (r.length / exact - 1), r.dijkstra_mean_curvature, r.mean_curvature,
               r.dijkstra_mean_curvature / r.mean_curvature, r.iterations, r.points.size () / 3);
  EXPECT_LT (std::abs (r.length / exact - 1), 0.005);
  EXPECT_LT (r.mean_curvature * 20, r.dijkstra_mean_curvature);
  // Endpoints exactly kept; every point on the sphere (the cloud has no noise: within a fraction of the spacing).
  for (int k = 0; k < 3; ++k) {
    EXPECT_EQ (r.points[k], a[k]);
    EXPECT_EQ (r.points[r.points.size () - 3 + k], b[k]);
  }
  double worst = 0;
  for (std::size_t i = 0; i < r.points.size () / 3; ++i) {
    const double rad = std::sqrt (double (r.points[3 * i]) * r.points[3 * i] + double (r.points[3 * i + 1]) * r.points[3 * i + 1] +
                                  double (r.points[3 * i + 2]) * r.points[3 * i + 2]);
    worst = std::max (worst, std::abs (rad - 1.0));
  }
  EXPECT_LT (worst, 0.2 * solver.spacing ());

  // A plane: the straight segment.
  std::mt19937 rng (3);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  Cloud plane;
  const float pa[3] = {-0.7f, -0.5f, 0.f}, pb[3] = {0.8f, 0.6f, 0.f};
  plane.insert (plane.end (), pa, pa + 3);
  plane.insert (plane.end (), pb, pb + 3);
  for (int i = 0; i < 40000; ++i) {
    const float p[3] = {u (rng), u (rng), 0.f};
    plane.insert (plane.end (), p, p + 3);
  }
  mg::GeodesicPathSolver ps (pool_, plane.data (), size (plane), 12);
  const mg::GeodesicPathResult q = ps.path (0, 1);
  const double straight = std::sqrt (1.5 * 1.5 + 1.1 * 1.1);
  std::printf ("[ info     ] plane: Dijkstra %.5f, refined %.5f, exact %.5f (%.3f%%)\n", q.dijkstra_length, q.length, straight,
               100 * (q.length / straight - 1));
  EXPECT_LT (std::abs (q.length / straight - 1), 0.005);
}

#include "pcl/multigpu/geodesic_path.h"

TEST_P (Geodesic, RefinedPathNeverLongerThanTheGraphPath)
{
  // building.ply, 0 -> 100: the refinement does not converge across the roof's sharp creases and came out
  // longer than the graph path (8.36 against 7.84); the graph path is returned then, flagged.
  const std::string path = dataPath ("models/building.ply");
  if (path.empty ()) GTEST_SKIP () << noData ("models/building.ply");
  std::vector<float> pts, given;
  ASSERT_TRUE (pcl_multigpu_examples::readScanWithNormals (path, pts, given));
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  for (std::size_t i = 0; i < pts.size () / 3; ++i) cloud->push_back (pcl::PointXYZ (pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]));
  pcl::multigpu::GeodesicPath<pcl::PointXYZ> gp;
  gp.setDevicePool (pool_);
  gp.setInputCloud (cloud);
  std::vector<mg::GeodesicPathResult> out;
  ASSERT_TRUE (gp.compute ({{0, 100}, {5, 20000}, {777, 54321}}, out));
  std::size_t kept = 0;
  for (const auto& r : out) {
    ASSERT_TRUE (r.reachable);
    EXPECT_LE (r.length, r.dijkstra_length * (1 + 1e-12));
    EXPECT_GE (r.points.size (), 6u);
    kept += !r.refined;
  }
  EXPECT_FALSE (out[0].refined); // the case that came out longer
  EXPECT_LT (kept, out.size ());  // the others refine as usual
}

TEST_P (Geodesic, GivenNormalsAreUsed)
{
  // 50k points on a unit sphere with 0.2% noise, a 90-degree arc: with the exact (radial) normals given
  // through the point type or setInputNormals the path is as good as with estimated ones; given wrong
  // normals (tangent), it is not (they are used); a normals cloud of the wrong size is an error.
  std::mt19937 rng (31);
  std::normal_distribution<float> g (0.f, 1.f);
  pcl::PointCloud<pcl::PointNormal>::Ptr cloud (new pcl::PointCloud<pcl::PointNormal>);
  pcl::PointCloud<pcl::PointXYZ>::Ptr plain (new pcl::PointCloud<pcl::PointXYZ>);
  pcl::PointCloud<pcl::Normal>::Ptr wrong (new pcl::PointCloud<pcl::Normal>);
  auto add = [&] (float x, float y, float z) {
    pcl::PointNormal p;
    p.x = x;
    p.y = y;
    p.z = z;
    const float l = std::sqrt (x * x + y * y + z * z);
    p.normal_x = x / l;
    p.normal_y = y / l;
    p.normal_z = z / l;
    cloud->push_back (p);
    plain->push_back (pcl::PointXYZ (x, y, z));
    // A tangent direction: the normal turned by 90 degrees.
    const float tx = -p.normal_y, ty = p.normal_x, tn = std::sqrt (tx * tx + ty * ty);
    wrong->push_back (tn > 0 ? pcl::Normal (tx / tn, ty / tn, 0.f) : pcl::Normal (1.f, 0.f, 0.f));
  };
  add (1.f, 0.f, 0.f);
  add (0.f, 1.f, 0.f);
  while (cloud->size () < 50000) {
    float v[3] = {g (rng), g (rng), g (rng)};
    const float l = std::sqrt (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    const float r = 1.f + 0.004f * g (rng);
    add (r * v[0] / l, r * v[1] / l, r * v[2] / l);
  }
  const double exact = M_PI / 2;
  mg::GeodesicPathResult own, estimated, given, bad;
  mg::GeodesicPath<pcl::PointNormal> gp; // the point type's own normals
  gp.setDevicePool (pool_);
  gp.setInputCloud (cloud);
  ASSERT_TRUE (gp.compute (0, 1, own));
  mg::GeodesicPath<pcl::PointXYZ> ge; // estimated
  ge.setDevicePool (pool_);
  ge.setInputCloud (plain);
  ASSERT_TRUE (ge.compute (0, 1, estimated));
  pcl::PointCloud<pcl::Normal>::Ptr radial (new pcl::PointCloud<pcl::Normal>);
  for (const auto& p : *cloud) radial->push_back (pcl::Normal (-p.normal_x, -p.normal_y, -p.normal_z)); // signs free
  ge.setInputNormals (radial);
  ASSERT_TRUE (ge.compute (0, 1, given));
  ge.setInputNormals (wrong);
  ASSERT_TRUE (ge.compute (0, 1, bad));
  std::printf ("[ info     ] 90-degree arc: own normals %.3f%%, estimated %.3f%%, given %.3f%%, tangent normals %.3f%%\n",
               100 * (own.length / exact - 1), 100 * (estimated.length / exact - 1), 100 * (given.length / exact - 1), 100 * (bad.length / exact - 1));
  EXPECT_LT (std::abs (own.length / exact - 1), 0.005);
  EXPECT_LT (std::abs (given.length / exact - 1), 0.005);
  EXPECT_LT (std::abs (estimated.length / exact - 1), 0.005);
  EXPECT_EQ (own.length, given.length); // the same normals up to sign: the same path
  EXPECT_GT (std::abs (bad.length / exact - 1), 2 * std::abs (given.length / exact - 1));
  pcl::PointCloud<pcl::Normal>::Ptr short_one (new pcl::PointCloud<pcl::Normal> (10, 1));
  ge.setInputNormals (short_one);
  EXPECT_FALSE (ge.compute (0, 1, bad));
}

TEST_P (Geodesic, NoisyAndUnevenSpheresAndTheBatchApi)
{
  // 100k points, 0.5% noise (of the diameter) and a second cloud with density varying 1:4 across the
  // sphere: lengths within 1.5% of the great circle; a batch of pairs equals the single calls.
  for (int variant = 0; variant < 2; ++variant) {
    std::mt19937 rng (21 + variant);
    std::normal_distribution<float> g (0.f, 1.f);
    std::uniform_real_distribution<float> u (0.f, 1.f);
    pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
    const float noise = variant == 0 ? 0.01f : 0.f;
    while (cloud->size () < 100000) {
      float v[3] = {g (rng), g (rng), g (rng)};
      const float l = std::sqrt (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
      for (float& x : v) x /= l;
      if (variant == 1 && u (rng) > 0.25f + 0.75f * 0.5f * (1.f + v[2])) continue; // 4x denser at +z
      cloud->push_back (pcl::PointXYZ (v[0] + noise * g (rng), v[1] + noise * g (rng), v[2] + noise * g (rng)));
    }
    mg::GeodesicPath<pcl::PointXYZ> gp;
    gp.setDevicePool (pool_);
    gp.setInputCloud (cloud);
    // Pairs: points nearest (1,0,0) -> (0,1,0), (0,0,1) -> (0,0,-1) (half a great circle through the sparse side), and (1,0,0) -> (0,0,-1).
    const pcl::PointXYZ ends[4] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}, {0, 0, -1}};
    std::vector<std::pair<int, int>> pairs;
    int id[4];
    for (int e = 0; e < 4; ++e) {
      mg::GeodesicPathResult tmp;
      ASSERT_TRUE (gp.compute (ends[e], ends[e], tmp));
      // the snapped endpoint: the first path point
      float best = 1e9f;
      for (std::size_t i = 0; i < cloud->size (); ++i) {
        const auto& p = (*cloud)[i];
        const float d = (p.x - ends[e].x) * (p.x - ends[e].x) + (p.y - ends[e].y) * (p.y - ends[e].y) + (p.z - ends[e].z) * (p.z - ends[e].z);
        if (d < best) {
          best = d;
          id[e] = static_cast<int> (i);
        }
      }
    }
    pairs = {{id[0], id[1]}, {id[2], id[3]}, {id[0], id[3]}};
    std::vector<mg::GeodesicPathResult> batch;
    ASSERT_TRUE (gp.compute (pairs, batch));
    ASSERT_EQ (batch.size (), 3u);
    for (std::size_t k = 0; k < pairs.size (); ++k) {
      const auto& pa = (*cloud)[static_cast<std::size_t> (pairs[k].first)];
      const auto& pb = (*cloud)[static_cast<std::size_t> (pairs[k].second)];
      const double la = std::sqrt (double (pa.x) * pa.x + double (pa.y) * pa.y + double (pa.z) * pa.z);
      const double lb = std::sqrt (double (pb.x) * pb.x + double (pb.y) * pb.y + double (pb.z) * pb.z);
      const double cosang = (double (pa.x) * pb.x + double (pa.y) * pb.y + double (pa.z) * pb.z) / (la * lb);
      const double exact = std::acos (std::max (-1.0, std::min (1.0, cosang))) * 0.5 * (la + lb);
      std::printf ("[ info     ] %s pair %zu: Dijkstra %.4f, refined %.4f, great circle %.4f (%.3f%%), curvature %.2f -> %.3f\n",
                   variant ? "uneven" : "noisy", k, batch[k].dijkstra_length, batch[k].length, exact, 100 * (batch[k].length / exact - 1),
                   batch[k].dijkstra_mean_curvature, batch[k].mean_curvature);
      EXPECT_LT (std::abs (batch[k].length / exact - 1), 0.015) << variant << " pair " << k;
      mg::GeodesicPathResult one;
      ASSERT_TRUE (gp.compute (pairs[k].first, pairs[k].second, one));
      EXPECT_EQ (one.points, batch[k].points);
    }
  }
}

TEST_P (Geodesic, CylinderHelixAndConeUnrolledLine)
{
  // 100k points, uniform, no noise. A cylinder (r = 1): the geodesic is a helix of length
  // sqrt((r dtheta)^2 + dz^2). A cone (half-angle 30 degrees, slant 0.5..2.5): unrolled, the geodesic is a
  // straight line, length sqrt(s1^2 + s2^2 - 2 s1 s2 cos(dtheta sin 30)).
  for (int shape = 0; shape < 2; ++shape) {
    std::mt19937 rng (41 + shape);
    std::uniform_real_distribution<double> u (0.0, 1.0);
    const double beta = M_PI / 6;
    auto point = [&] (double a, double b, float* out) { // cylinder: (theta, z); cone: (theta, slant)
      if (shape == 0) {
        out[0] = static_cast<float> (std::cos (a));
        out[1] = static_cast<float> (std::sin (a));
        out[2] = static_cast<float> (b);
      } else {
        out[0] = static_cast<float> (b * std::sin (beta) * std::cos (a));
        out[1] = static_cast<float> (b * std::sin (beta) * std::sin (a));
        out[2] = static_cast<float> (b * std::cos (beta));
      }
    };
    Cloud c (3 * 100002);
    const double a0 = 0.0, a1 = shape == 0 ? 2.0 : 2.5, b0 = shape == 0 ? -1.0 : 1.0, b1 = shape == 0 ? 1.0 : 2.0;
    point (a0, b0, &c[0]);
    point (a1, b1, &c[3]);
    for (std::size_t i = 2; i < 100002; ++i) {
      const double a = 2 * M_PI * u (rng);
      const double b = shape == 0 ? -2.0 + 4.0 * u (rng) : std::sqrt (0.25 + u (rng) * (6.25 - 0.25)); // area-uniform
      point (a, b, &c[3 * i]);
    }
    const double exact = shape == 0 ? std::sqrt ((a1 - a0) * (a1 - a0) + (b1 - b0) * (b1 - b0))
                                    : std::sqrt (b0 * b0 + b1 * b1 - 2 * b0 * b1 * std::cos ((a1 - a0) * std::sin (beta)));
    mg::GeodesicPathSolver solver (pool_, c.data (), size (c), 12);
    const mg::GeodesicPathResult r = solver.path (0, 1);
    ASSERT_TRUE (r.reachable);
    std::printf ("[ info     ] %s: Dijkstra %.5f, refined %.5f, exact %.5f (%.3f%%); curvature %.3f -> %.4f (%.0fx)\n", shape ? "cone" : "cylinder",
                 r.dijkstra_length, r.length, exact, 100 * (r.length / exact - 1), r.dijkstra_mean_curvature, r.mean_curvature,
                 r.dijkstra_mean_curvature / r.mean_curvature);
    EXPECT_LT (std::abs (r.length / exact - 1), 0.005) << (shape ? "cone" : "cylinder");
    EXPECT_LT (r.mean_curvature * 20, r.dijkstra_mean_curvature) << (shape ? "cone" : "cylinder");
  }
}

TEST_P (Geodesic, TorusEquatorAndMeridianArcs)
{
  // A torus (R = 1, r = 0.35), 100k area-uniform points. Two of its geodesics are known in closed form:
  // the outer equator (an arc of 1.2 rad, shorter than its first conjugate point at pi sqrt(r (R + r)) =
  // 2.16, so locally shortest: length 1.2 (R + r)) and a meridian (a quarter circle over the top: pi r / 2).
  const double R = 1.0, r = 0.35;
  std::mt19937 rng (43);
  std::uniform_real_distribution<double> u (0.0, 1.0);
  auto point = [&] (double a, double b, float* out) {
    out[0] = static_cast<float> ((R + r * std::cos (b)) * std::cos (a));
    out[1] = static_cast<float> ((R + r * std::cos (b)) * std::sin (a));
    out[2] = static_cast<float> (r * std::sin (b));
  };
  Cloud c (3 * 4);
  point (0.0, 0.0, &c[0]);
  point (1.2, 0.0, &c[3]);
  point (2.5, 0.0, &c[6]);
  point (2.5, M_PI / 2, &c[9]);
  while (size (c) < 100004) {
    const double a = 2 * M_PI * u (rng), b = 2 * M_PI * u (rng);
    if (u (rng) * (R + r) > R + r * std::cos (b)) continue;
    float p[3];
    point (a, b, p);
    c.insert (c.end (), p, p + 3);
  }
  mg::GeodesicPathSolver solver (pool_, c.data (), size (c), 12);
  const struct
  {
    int from, to;
    double exact;
    const char* name;
  } cases[] = {{0, 1, 1.2 * (R + r), "outer equator"}, {2, 3, M_PI * r / 2, "meridian"}};
  for (const auto& k : cases) {
    const mg::GeodesicPathResult res = solver.path (k.from, k.to);
    ASSERT_TRUE (res.reachable);
    std::printf ("[ info     ] torus %s: Dijkstra %.5f, refined %.5f, exact %.5f (%.3f%%); curvature %.3f -> %.4f\n", k.name, res.dijkstra_length,
                 res.length, k.exact, 100 * (res.length / k.exact - 1), res.dijkstra_mean_curvature, res.mean_curvature);
    EXPECT_LT (std::abs (res.length / k.exact - 1), 0.005) << k.name;
    EXPECT_LT (res.mean_curvature * 20, res.dijkstra_mean_curvature) << k.name;
  }
}

TEST_P (Geodesic, AStarFindsDijkstrasDistance)
{
  const Cloud c = sphere (20000, 0.003f, 13);
  const mg::GeodesicGraph g = mg::gabrielGraph (pool_, c.data (), size (c), 12, 20, 0.65f);
  std::mt19937 rng (2);
  for (int trial = 0; trial < 20; ++trial) {
    const std::int32_t a = static_cast<std::int32_t> (rng () % size (c)), b = static_cast<std::int32_t> (rng () % size (c));
    mg::GeodesicField f;
    mg::geodesicDistances (g, &a, 1, f);
    double len = 0;
    const std::vector<std::int32_t> path = mg::shortestPathAStar (g, c.data (), a, b, len);
    ASSERT_FALSE (path.empty ());
    EXPECT_EQ (path.front (), a);
    EXPECT_EQ (path.back (), b);
    EXPECT_NEAR (len, f.distance[static_cast<std::size_t> (b)], 1e-9 * (1 + len)) << trial;
    // The early-stopped search to a few targets gives the full field's values there, exactly.
    const std::vector<std::int32_t> targets = {b, static_cast<std::int32_t> (rng () % size (c)), a};
    const std::vector<double> to = mg::geodesicDistancesTo (g, a, targets);
    for (std::size_t t = 0; t < targets.size (); ++t) EXPECT_EQ (to[t], f.distance[static_cast<std::size_t> (targets[t])]) << trial;
    // Bounded: exact within the bound, nothing beyond it below the bound.
    mg::GeodesicField near;
    const double bound = 0.5 * f.distance[static_cast<std::size_t> (b)];
    mg::geodesicDistances (g, &a, 1, near, -1, bound);
    std::size_t inside = 0;
    for (std::size_t i = 0; i < size (c); ++i) {
      if (f.distance[i] <= bound) {
        EXPECT_EQ (near.distance[i], f.distance[i]) << trial;
        ++inside;
      } else {
        EXPECT_GT (near.distance[i], bound) << trial;
      }
    }
    EXPECT_GT (inside, 0u);
  }
}

TEST_P (Geodesic, LandmarksGiveTheSamePathsFaster)
{
  // A* with landmarks (ALT) against the plain A*: the same lengths bit for bit and the same point lists,
  // on a noisy sphere with NaN points, a far second component (unreachable pairs, landmarks that reach
  // only one side) and duplicated points (zero-length edges); fewer points settled.
  Cloud c = sphere (20000, 0.003f, 5);
  for (std::size_t i = 0; i < 6; ++i) c[3 * (997 * i + 3)] = NAN;
  for (std::size_t i = 0; i < 30; ++i) c.insert (c.end (), {c[3 * (101 * i + 7)], c[3 * (101 * i + 7) + 1], c[3 * (101 * i + 7) + 2]});
  for (int i = 0; i < 300; ++i) c.insert (c.end (), {10.f + 0.05f * (i % 15), 10.f + 0.05f * (i / 15), 0.f});
  const std::size_t n = size (c);
  auto g = std::make_shared<const mg::GeodesicGraph> (mg::gabrielGraph (pool_, c.data (), n, 12, 20, 0.65f));
  mg::GeodesicSearch search (pool_, g, c.data ());
  const mg::GeodesicLandmarks lm = mg::makeLandmarks (*g, c.data (), 24, &search);
  ASSERT_EQ (lm.count, 24u);
  ASSERT_EQ (lm.table.size (), n * 24);
  EXPECT_GT (lm.unit, 0.0);
  // The landmarks' distances are their fields' (in units, rounded down; unreachable marked), and the bound
  // is one: below the distance for every pair tried.
  mg::GeodesicField f;
  mg::geodesicDistances (*g, &lm.points[3], 1, f);
  for (std::size_t v = 0; v < n; v += 97) {
    if (std::isinf (f.distance[v])) {
      EXPECT_EQ (lm.table[v * 24 + 3], mg::GeodesicLandmarks::kUnreachable) << v;
    } else {
      EXPECT_LE (lm.table[v * 24 + 3] * lm.unit, f.distance[v]) << v;
      EXPECT_GT ((lm.table[v * 24 + 3] + 1) * lm.unit, f.distance[v]) << v;
    }
    EXPECT_LE (lm.bound (static_cast<std::size_t> (lm.points[3]), v), f.distance[v]) << v;
  }
  std::mt19937 rng (8);
  std::vector<std::pair<std::int32_t, std::int32_t>> pairs;
  for (int i = 0; i < 60; ++i) pairs.emplace_back (static_cast<std::int32_t> (rng () % n), static_cast<std::int32_t> (rng () % n));
  pairs.emplace_back (5, static_cast<std::int32_t> (n - 1));         // unreachable: the far blob
  pairs.emplace_back (static_cast<std::int32_t> (20000 + 7), 7);      // a duplicate and its original
  pairs.emplace_back (static_cast<std::int32_t> (n - 300), static_cast<std::int32_t> (n - 1)); // inside the blob
  std::int64_t plain = 0, alt = 0;
  for (std::size_t i = 0; i < pairs.size (); ++i) {
    double a = 0, b = 0;
    std::int64_t sa = 0, sb = 0;
    const auto pa = mg::shortestPathAStar (*g, c.data (), pairs[i].first, pairs[i].second, a, nullptr, &sa);
    const auto pb = mg::shortestPathAStar (*g, c.data (), pairs[i].first, pairs[i].second, b, &lm, &sb);
    EXPECT_TRUE (a == b || (std::isinf (a) && std::isinf (b))) << i << ": " << a << " vs " << b;
    EXPECT_EQ (pa, pb) << i;
    plain += sa;
    alt += sb;
  }
  std::printf ("[ info     ] points settled: %lld plain A*, %lld with landmarks\n", static_cast<long long> (plain), static_cast<long long> (alt));
  EXPECT_LT (2 * alt, plain);
  // Through GeodesicSearch: the batch with landmarks equals the batch without, whatever the pool (on
  // CUDA: the device batches with the table on the device, and single device paths).
  std::vector<std::vector<std::int32_t>> ids, ids_alt;
  std::vector<double> len, len_alt;
  search.paths (pairs, ids, len);
  search.useLandmarks (24);
  ASSERT_NE (search.landmarks (), nullptr);
  search.paths (pairs, ids_alt, len_alt);
  if (!pool_->allCuda ()) EXPECT_GT (search.lastSettled (), 0); // the host searches count
  for (std::size_t i = 0; i < pairs.size (); ++i) {
    EXPECT_TRUE (len[i] == len_alt[i] || (std::isinf (len[i]) && std::isinf (len_alt[i]))) << i;
    EXPECT_EQ (ids[i], ids_alt[i]) << i;
  }
  for (std::size_t i = 0; i < 5; ++i) {
    double one = 0;
    EXPECT_EQ (search.path (pairs[i].first, pairs[i].second, one), ids[i]) << i;
    EXPECT_TRUE (one == len[i] || (std::isinf (one) && std::isinf (len[i]))) << i;
  }
  search.useLandmarks (0);
  EXPECT_EQ (search.landmarks (), nullptr);
  // Degenerate input: no points with edges, no landmarks; more landmarks asked than points: all of them.
  mg::GeodesicGraph empty;
  empty.n = 3;
  empty.offsets.assign (4, 0);
  const float three[9] = {0, 0, 0, 1, 0, 0, 0, 1, 0};
  EXPECT_EQ (mg::makeLandmarks (empty, three, 8).count, 0u);
  const Cloud tiny = {0.f, 0.f, 0.f, 0.01f, 0.f, 0.f, 0.02f, 0.f, 0.f, 0.03f, 0.f, 0.f};
  const mg::GeodesicGraph tg = mg::gabrielGraph (pool_, tiny.data (), 4, 12, 3, 0.65f);
  EXPECT_EQ (mg::makeLandmarks (tg, tiny.data (), 10).count, 4u);
}

TEST_P (Geodesic, PathsOnAScanFarFromTheOriginJoinTheirEnds)
{
  // A wavy scan about 10 km from the origin with mm spacing (the coordinates' own float spacing there is
  // 0.49 mm), and the same float points moved to the origin (exactly: a float there minus a whole number
  // is exact). The adapters recentre the far one (as ICP does): its path joins the two cloud points bit
  // for bit, has the origin path's graph path, length and points (to half the float spacing at 10 km,
  // the precision its coordinates have), and GeodesicDistance gives the same distances.
  const double off[3] = {5000.0, -7000.0, 5000.0};
  std::mt19937 rng (21);
  std::uniform_real_distribution<double> jitter (-0.3, 0.3);
  pcl::PointCloud<pcl::PointXYZ>::Ptr far (new pcl::PointCloud<pcl::PointXYZ>), near (new pcl::PointCloud<pcl::PointXYZ>);
  const int nx = 300, ny = 200;
  for (int i = 0; i < nx; ++i)
    for (int j = 0; j < ny; ++j) {
      const double x = 0.001 * (i + jitter (rng)), y = 0.001 * (j + jitter (rng));
      const double z = 0.01 * std::sin (x / 0.03) * std::cos (y / 0.04);
      far->push_back (pcl::PointXYZ (static_cast<float> (off[0] + x), static_cast<float> (off[1] + y), static_cast<float> (off[2] + z)));
    }
  for (const auto& p : *far)
    near->push_back (pcl::PointXYZ (static_cast<float> (double (p.x) - off[0]), static_cast<float> (double (p.y) - off[1]),
                                    static_cast<float> (double (p.z) - off[2])));
  const int a = 10 * ny + 10, b = (nx - 10) * ny + ny - 10;
  auto run = [&] (const pcl::PointCloud<pcl::PointXYZ>::Ptr& c, std::array<double, 3>& centre) {
    mg::GeodesicPath<pcl::PointXYZ> gp;
    gp.setDevicePool (pool_);
    gp.setInputCloud (c);
    mg::GeodesicPathResult r;
    EXPECT_TRUE (gp.compute (a, b, r));
    centre = gp.getCentre ();
    return r;
  };
  std::array<double, 3> c_near, c_far;
  const mg::GeodesicPathResult rn = run (near, c_near), rf = run (far, c_far);
  EXPECT_FALSE (mg::detail::shifts (c_near)); // a cloud at the origin is left as it is
  EXPECT_TRUE (mg::detail::shifts (c_far));
  ASSERT_TRUE (rn.reachable && rf.reachable);
  EXPECT_TRUE (rn.refined && rf.refined);
  ASSERT_GE (rf.points.size (), 6u);
  for (int k = 0; k < 3; ++k) {
    EXPECT_EQ (rf.points[k], (*far)[a].data[k]) << k;
    EXPECT_EQ (rf.points[rf.points.size () - 3 + k], (*far)[b].data[k]) << k;
  }
  EXPECT_NEAR (rf.dijkstra_length, rn.dijkstra_length, 1e-9 * rn.dijkstra_length);
  EXPECT_NEAR (rf.length, rn.length, 1e-6 * rn.length);
  ASSERT_EQ (rf.points.size (), rn.points.size ());
  double worst = 0, spacing = 0; // the farthest coordinate from the origin's path, in float spacings at 10 km
  for (std::size_t i = 0; i < rf.points.size (); ++i) {
    const double at = off[i % 3] + rn.points[i];
    const double ulp = std::nextafter (static_cast<float> (std::abs (at)), INFINITY) - static_cast<float> (std::abs (at));
    worst = std::max (worst, std::abs (double (rf.points[i]) - at) / ulp);
    spacing = std::max (spacing, ulp);
  }
  std::printf ("[ info     ] %s: scan at 10 km, %zu points, path of %zu points, length %.6f (at the origin %.6f), %d iterations; "
               "points within %.3f float spacings (%.2g m) of the origin path's\n",
               GetParam ().c_str (), far->size (), rf.points.size () / 3, rf.length, rn.length, rf.iterations, worst, spacing);
  EXPECT_LE (worst, 0.5 + 1e-3);

  mg::GeodesicDistance<pcl::PointXYZ> dn, df;
  mg::GeodesicField fn, ff;
  for (auto* d : {&dn, &df}) d->setDevicePool (pool_);
  dn.setInputCloud (near);
  df.setInputCloud (far);
  ASSERT_TRUE (dn.compute (pcl::Indices{a}, fn));
  ASSERT_TRUE (df.compute (pcl::Indices{a}, ff));
  ASSERT_EQ (ff.distance.size (), fn.distance.size ());
  std::size_t differ = 0;
  for (std::size_t i = 0; i < fn.distance.size (); ++i) differ += std::abs (ff.distance[i] - fn.distance[i]) > 1e-6 * fn.distance[i] ? 1 : 0;
  EXPECT_EQ (differ, 0u);
}

#include "pcl/multigpu/protrusion_segmentation.h"
#include "../examples/synthetic_figure.h"
#include "pcl_multigpu/segmentation/boundary_cut.h"
#include "pcl_multigpu/segmentation/protrusion.h"

namespace {

/** \brief The built-in figure (about n points, seeded): its primitives' labels, its coordinates and its
 *  elliptic Gabriel graph (k 20, alpha 0.65) on the pool. */
struct FigureGraph
{
  std::vector<std::int32_t> truth;
  std::vector<float> xyz;
  mg::GeodesicGraph g;
};

FigureGraph
figureGraph (const mg::DevicePool::Ptr& pool, std::size_t n, std::uint32_t seed)
{
  FigureGraph f;
  const pcl::PointCloud<pcl::PointXYZ>::Ptr cloud = pcl_multigpu_examples::syntheticFigure (n, seed, f.truth);
  for (const auto& p : *cloud) f.xyz.insert (f.xyz.end (), {p.x, p.y, p.z});
  f.g = mg::gabrielGraph (pool, f.xyz.data (), cloud->size (), 3 * sizeof (float), 20, 0.65f);
  return f;
}

} // namespace

TEST_P (Geodesic, FigureSegmentsIntoItsPrimitives)
{
  // The demo's figure (a torso, a head, two arms, two legs): six parts, Rand index >= 0.9 against the
  // primitives the points were sampled from, and the same labels on every backend (compared with cpu).
  std::vector<std::int32_t> truth;
  const pcl::PointCloud<pcl::PointXYZ>::Ptr cloud = pcl_multigpu_examples::syntheticFigure (40000, 7, truth);
  auto run = [&] (const mg::DevicePool::Ptr& pool) {
    pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ> seg;
    seg.setDevicePool (pool);
    seg.setInputCloud (cloud);
    std::vector<pcl::PointIndices> parts;
    seg.segment (parts);
    EXPECT_EQ (parts.size (), 6u);
    return seg.getLabels ();
  };
  const std::vector<std::int32_t> labels = run (pool_);
  const double ri = mg::randIndex (labels, truth);
  {
    pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ> plain;
    plain.setDevicePool (pool_);
    plain.setInputCloud (cloud);
    plain.setBoundaryRefinement (false);
    std::vector<pcl::PointIndices> parts;
    plain.segment (parts);
    const double ri_plain = mg::randIndex (plain.getLabels (), truth);
    std::printf ("[ info     ] without the minimum-cut refinement: Rand index %.4f\n", ri_plain);
    EXPECT_GT (ri, ri_plain); // the cut snaps the boundaries to the saddles where the limbs meet the torso
  }
  const mg::ConsistencyError ce = mg::consistencyError (labels, truth);
  std::printf ("[ info     ] figure of %zu points: Rand index %.4f, GCE %.4f, LCE %.4f\n", cloud->size (), ri, ce.gce, ce.lce);
  EXPECT_GE (ri, 0.9);
  EXPECT_EQ (labels, run (mg::DevicePool::create ("cpu")));
  // The hierarchical extension: every part segmented again; more parts, each inside one part of the flat
  // result, still >= 0.9 against the primitives.
  pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ> deep;
  deep.setDevicePool (pool_);
  deep.setInputCloud (cloud);
  deep.setLevels (2);
  deep.setJump (1.5);
  std::vector<pcl::PointIndices> deep_parts;
  deep.segment (deep_parts);
  const double ri_deep = mg::randIndex (deep.getLabels (), truth);
  std::printf ("[ info     ] two levels: %zu parts, Rand index %.4f\n", deep_parts.size (), ri_deep);
  EXPECT_GT (deep_parts.size (), 6u);
  EXPECT_GE (ri_deep, 0.9);
  EXPECT_EQ (deep.getRepresentatives ().size () + 1, deep_parts.size ());
  // Pre-smoothing (for noisy scans): the figure displaced by up to 1% of its diagonal, smoothed first, keeps
  // its six parts and a Rand index >= 0.9; labels are the input points'.
  pcl::PointCloud<pcl::PointXYZ>::Ptr noisy (new pcl::PointCloud<pcl::PointXYZ> (*cloud));
  std::mt19937 rng (9);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  const float r = 0.01f * 4.5f / std::sqrt (3.f); // the figure's diagonal is about 4.5
  for (auto& p : *noisy) {
    p.x += r * u (rng);
    p.y += r * u (rng);
    p.z += r * u (rng);
  }
  pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ> smooth_first;
  smooth_first.setDevicePool (pool_);
  smooth_first.setInputCloud (noisy);
  smooth_first.setPreSmoothing (5);
  std::vector<pcl::PointIndices> noisy_parts;
  smooth_first.segment (noisy_parts);
  const double ri_noisy = mg::randIndex (smooth_first.getLabels (), truth);
  std::printf ("[ info     ] displaced by up to 1%%, 5 smoothing iterations first: %zu parts, Rand index %.4f\n", noisy_parts.size (), ri_noisy);
  EXPECT_EQ (smooth_first.getLabels ().size (), noisy->size ());
  EXPECT_GE (ri_noisy, 0.9);
}

TEST_P (Geodesic, LargeFigureLabelsAreTheCpus)
{
  // Above the size where the segmentation's fields, salient rows and bands go to the devices (100k
  // points), two levels and the merge step: the same labels and representatives as on the CPU, point for
  // point. CUDA instances only (on CPU devices it is the same code; the CPU run costs seconds: cpu:3
  // against cpu took 6.2 s on the 2-core machine, and passed).
  if (!pool_->device (0).isCuda ()) GTEST_SKIP () << "the device paths are the CUDA ones";
  std::vector<std::int32_t> truth;
  const pcl::PointCloud<pcl::PointXYZ>::Ptr cloud = pcl_multigpu_examples::syntheticFigure (130000, 3, truth);
  auto run = [&] (const mg::DevicePool::Ptr& pool, std::vector<std::int32_t>& reps) {
    pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ> seg;
    seg.setDevicePool (pool);
    seg.setInputCloud (cloud);
    seg.setLevels (2);
    std::vector<pcl::PointIndices> parts;
    seg.segment (parts);
    reps = seg.getRepresentatives ();
    return seg.getLabels ();
  };
  std::vector<std::int32_t> reps_dev, reps_cpu;
  const std::vector<std::int32_t> dev = run (pool_, reps_dev);
  const std::vector<std::int32_t> cpu = run (mg::DevicePool::create ("cpu"), reps_cpu);
  ASSERT_EQ (dev.size (), cpu.size ());
  std::size_t differ = 0;
  for (std::size_t i = 0; i < dev.size (); ++i) differ += dev[i] != cpu[i] ? 1 : 0;
  EXPECT_EQ (differ, 0u) << "of " << dev.size () << " points";
  EXPECT_EQ (reps_dev, reps_cpu);
  EXPECT_GE (mg::randIndex (dev, truth), 0.85);
}

TEST_P (Geodesic, BlobsAndDegenerateInputHaveNoProtrusions)
{
  // A sphere has no protrusions (its function's relief is ~0.23, below the 0.4 where parts begin): one part
  // with every point; an empty cloud has no parts; identical points have no edges and no parts.
  pcl::PointCloud<pcl::PointXYZ>::Ptr ball (new pcl::PointCloud<pcl::PointXYZ>);
  for (int i = 0; i < 20000; ++i) {
    const float a = i * 2.399963f, z = 1 - 2 * (i + 0.5f) / 20000.f, r = std::sqrt (1 - z * z);
    ball->push_back (pcl::PointXYZ (r * std::cos (a), r * std::sin (a), z));
  }
  auto segment = [&] (const pcl::PointCloud<pcl::PointXYZ>::Ptr& c, std::vector<pcl::PointIndices>& parts) {
    pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ> seg;
    seg.setDevicePool (pool_);
    seg.setInputCloud (c);
    seg.segment (parts);
    return seg.getRelief ();
  };
  std::vector<pcl::PointIndices> parts;
  const double relief = segment (ball, parts);
  std::printf ("[ info     ] sphere: relief %.3f, %zu part(s)\n", relief, parts.size ());
  EXPECT_LT (relief, 0.4);
  ASSERT_EQ (parts.size (), 1u);
  EXPECT_EQ (parts[0].indices.size (), ball->size ());
  pcl::PointCloud<pcl::PointXYZ>::Ptr empty (new pcl::PointCloud<pcl::PointXYZ>), same (new pcl::PointCloud<pcl::PointXYZ>);
  for (int i = 0; i < 50; ++i) same->push_back (pcl::PointXYZ (1.f, 2.f, 3.f));
  segment (empty, parts);
  EXPECT_TRUE (parts.empty ());
  segment (same, parts);
  EXPECT_TRUE (parts.empty ());
  // 200k identical points (and NaNs among them): the same answer at once, not after a kNN that scans every
  // point for every point (tens of seconds).
  pcl::PointCloud<pcl::PointXYZ>::Ptr many (new pcl::PointCloud<pcl::PointXYZ>);
  for (int i = 0; i < 200000; ++i) many->push_back (i % 1000 == 7 ? pcl::PointXYZ (NAN, 0.f, 0.f) : pcl::PointXYZ (1.f, 2.f, 3.f));
  const auto t0 = std::chrono::steady_clock::now ();
  segment (many, parts);
  EXPECT_TRUE (parts.empty ());
  EXPECT_LT (std::chrono::duration<double> (std::chrono::steady_clock::now () - t0).count (), 2.0);
}

TEST_P (Geodesic, CollinearAndCoplanarInputFinishLikeAnOrdinaryCloud)
{
  // Degenerate input of 200k points, against the figure of that size (an ordinary cloud): 200k collinear
  // points (along a line to their coordinates' precision) and a 450 x 450 grid on a plane (every
  // distance tied) each finish within twice the figure's time and a second. Sorting each band's prefix
  // again (the cut's median, ProtrusionCut) made the line quadratic: its bands are as many as its points.
  // A line (exact, noisy, or a strip two points wide) is a curve, not a surface: one part, every point.
  auto timed = [&] (const pcl::PointCloud<pcl::PointXYZ>::Ptr& c, std::vector<pcl::PointIndices>& parts) {
    const auto t0 = std::chrono::steady_clock::now ();
    pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ> seg;
    seg.setDevicePool (pool_);
    seg.setInputCloud (c);
    seg.segment (parts);
    return std::chrono::duration<double> (std::chrono::steady_clock::now () - t0).count ();
  };
  std::vector<std::int32_t> truth;
  std::vector<pcl::PointIndices> parts;
  const pcl::PointCloud<pcl::PointXYZ>::Ptr figure = pcl_multigpu_examples::syntheticFigure (200000, 5, truth);
  const double t_figure = timed (figure, parts);
  EXPECT_GT (parts.size (), 1u);
  pcl::PointCloud<pcl::PointXYZ>::Ptr line (new pcl::PointCloud<pcl::PointXYZ>), plane (new pcl::PointCloud<pcl::PointXYZ>);
  for (int i = 0; i < 200000; ++i) {
    const float x = 0.001f * static_cast<float> (i);
    line->push_back (pcl::PointXYZ (x, 2.f * x, 0.5f - x));
  }
  for (int i = 0; i < 450 * 450; ++i) plane->push_back (pcl::PointXYZ (0.001f * static_cast<float> (i % 450), 0.001f * static_cast<float> (i / 450), 0.f));
  const double t_line = timed (line, parts);
  ASSERT_EQ (parts.size (), 1u);
  EXPECT_EQ (parts[0].indices.size (), line->size ());
  pcl::PointCloud<pcl::PointXYZ>::Ptr noisy (new pcl::PointCloud<pcl::PointXYZ>), strip (new pcl::PointCloud<pcl::PointXYZ>);
  std::mt19937 rng (4);
  std::normal_distribution<float> g (0.f, 1e-5f);
  for (int i = 0; i < 50000; ++i) {
    noisy->push_back (pcl::PointXYZ (0.001f * static_cast<float> (i) + g (rng), g (rng), g (rng)));
    strip->push_back (pcl::PointXYZ (0.001f * static_cast<float> (i / 2), 0.001f * static_cast<float> (i % 2), 0.f));
  }
  for (const auto& c : {noisy, strip}) {
    timed (c, parts);
    ASSERT_EQ (parts.size (), 1u) << (c == noisy ? "noisy line" : "strip");
    EXPECT_EQ (parts[0].indices.size (), c->size ());
  }
  const double t_plane = timed (plane, parts);
  EXPECT_GE (parts.size (), 1u);
  std::printf ("[ info     ] %s: 200k points: the figure %.2f s, collinear %.2f s, a plane grid %.2f s\n", GetParam ().c_str (), t_figure, t_line,
               t_plane);
  EXPECT_LT (t_line, 2 * t_figure + 1.0);
  EXPECT_LT (t_plane, 2 * t_figure + 1.0);
}

TEST (Segmentation, InducedSubgraphKeepsTheEdgesInside)
{
  // A path 0-1-2-3-4 with a chord 0-4; the subgraph on {4, 0, 2}: 4-0 only (as local 0-1), 2 alone.
  mg::GeodesicGraph g;
  g.n = 5;
  g.offsets = {0, 2, 4, 6, 8, 10};
  g.nbr = {1, 4, 0, 2, 1, 3, 2, 4, 0, 3};
  g.length = {1, 5, 1, 1, 1, 1, 1, 1, 5, 1};
  const mg::GeodesicGraph s = mg::inducedSubgraph (g, {4, 0, 2});
  ASSERT_EQ (s.n, 3u);
  EXPECT_EQ (s.offsets, (std::vector<std::int64_t>{0, 1, 2, 2}));
  EXPECT_EQ (s.nbr, (std::vector<std::int32_t>{1, 0}));
  EXPECT_EQ (s.length, (std::vector<float>{5, 5}));
}

TEST_P (Geodesic, JetCurvatureOfSphereSaddleAndPlane)
{
  // Gaussian curvature by jet fitting: 1 / R^2 on a sphere, 0 on a plane, -4 at the saddle z = x^2 - y^2's
  // centre (K = (f_xx f_yy - f_xy^2) / (1 + |grad f|^2)^2 = -4).
  std::mt19937 rng (5);
  std::normal_distribution<float> g (0.f, 1.f);
  std::uniform_real_distribution<float> u (-1.f, 1.f);
  const float R = 2.f;
  Cloud sphere, plane, saddle;
  for (int i = 0; i < 20000; ++i) {
    float v[3] = {g (rng), g (rng), g (rng)};
    const float l = std::sqrt (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    sphere.insert (sphere.end (), {R * v[0] / l, R * v[1] / l, R * v[2] / l});
    const float x = u (rng), y = u (rng);
    plane.insert (plane.end (), {x, y, 0.3f * x - 0.2f * y});
    const float sx = 0.5f * u (rng), sy = 0.5f * u (rng);
    saddle.insert (saddle.end (), {sx, sy, sx * sx - sy * sy});
  }
  auto curvature = [&] (const Cloud& c) {
    const mg::GeodesicGraph graph = mg::gabrielGraph (pool_, c.data (), size (c), 12, 20, 0.65f);
    return mg::jetGaussianCurvature (graph, c.data ());
  };
  auto median = [] (std::vector<double> v) {
    std::nth_element (v.begin (), v.begin () + static_cast<std::ptrdiff_t> (v.size () / 2), v.end ());
    return v[v.size () / 2];
  };
  const double ks = median (curvature (sphere));
  const std::vector<double> kp = curvature (plane), kd = curvature (saddle);
  std::vector<double> abs_p, centre;
  for (double k : kp) abs_p.push_back (std::abs (k));
  for (std::size_t i = 0; i < size (saddle); ++i)
    if (saddle[3 * i] * saddle[3 * i] + saddle[3 * i + 1] * saddle[3 * i + 1] < 0.05f * 0.05f) centre.push_back (kd[i]);
  ASSERT_FALSE (centre.empty ());
  std::printf ("[ info     ] sphere K %.4f (exact %.4f), plane |K| %.2e, saddle centre K %.3f (exact -4)\n", ks, 1.0 / (R * R), median (abs_p),
               median (centre));
  EXPECT_NEAR (ks, 1.0 / (R * R), 0.05 / (R * R));
  EXPECT_LT (median (abs_p), 1e-3);
  EXPECT_NEAR (median (centre), -4.0, 0.4);
}

TEST (Segmentation, ConsistencyErrorsByHand)
{
  // A refinement has no error either way; two crossing halvings of 4 points: every point loses half its part.
  const std::vector<std::int32_t> one = {0, 0, 0, 0, 0, 0}, three = {0, 0, 1, 1, 2, 2};
  EXPECT_DOUBLE_EQ (mg::consistencyError (one, three).gce, 0.0);
  EXPECT_DOUBLE_EQ (mg::consistencyError (three, one).lce, 0.0);
  const mg::ConsistencyError x = mg::consistencyError ({0, 0, 1, 1}, {0, 1, 0, 1});
  EXPECT_DOUBLE_EQ (x.gce, 0.5);
  EXPECT_DOUBLE_EQ (x.lce, 0.5);
  // S1 = {0,1,2 | 3}, S2 = {0,1 | 2,3}, by hand:
  // E(S1,S2): p0,p1: |{2}|/3 = 1/3; p2: |{0,1}|/3 = 2/3; p3: 0.  sum = 4/3.
  // E(S2,S1): p0,p1: 0; p2: |{3}|/2 = 1/2; p3: |{2}|/2 = 1/2.     sum = 1.
  // GCE = min(4/3, 1) / 4 = 1/4; LCE = (0 + 0 + 1/2 + 0) / 4 = 1/8. Negative labels are left out.
  const mg::ConsistencyError y = mg::consistencyError ({0, 0, 0, 1, 5}, {0, 0, 1, 1, -1});
  EXPECT_DOUBLE_EQ (y.gce, 0.25);
  EXPECT_DOUBLE_EQ (y.lce, 0.125);
  EXPECT_DOUBLE_EQ (mg::randIndex ({0, 0, 1, 1}, {7, 7, 3, 3}), 1.0);
}

TEST (Segmentation, HammingDistanceByHand)
{
  // Renamed labels: no distance. One boundary moved by a point (truth {0,1,2 | 3,4,5}, computed {0,1 |
  // 2,3,4,5}): truth's part 0 overlaps computed 0 in 2 of 3 (1 missing), part 1 all of computed 1 (0); computed
  // 1 overlaps truth 1 in 3 of 4 (1 false alarm): missing 1/6, false alarm 1/6, distance 1/6.
  const mg::HammingDistance same = mg::hammingDistance ({0, 0, 1, 1}, {7, 7, 3, 3});
  EXPECT_DOUBLE_EQ (same.distance, 0.0);
  const mg::HammingDistance moved = mg::hammingDistance ({0, 0, 1, 1, 1, 1}, {0, 0, 0, 1, 1, 1});
  EXPECT_DOUBLE_EQ (moved.missing, 1.0 / 6);
  EXPECT_DOUBLE_EQ (moved.false_alarm, 1.0 / 6);
  EXPECT_DOUBLE_EQ (moved.distance, 1.0 / 6);
  // One computed part where the truth has two misses their boundary: the computed part's largest truth
  // overlap is half of it (missing 2/4); every truth part lies inside it (no false alarm). Two computed
  // parts where the truth has one: the other way round.
  const mg::HammingDistance merged = mg::hammingDistance ({0, 0, 0, 0}, {0, 0, 1, 1});
  EXPECT_DOUBLE_EQ (merged.missing, 0.5);
  EXPECT_DOUBLE_EQ (merged.false_alarm, 0.0);
  EXPECT_DOUBLE_EQ (merged.distance, 0.25);
  const mg::HammingDistance split = mg::hammingDistance ({0, 0, 1, 1}, {0, 0, 0, 0});
  EXPECT_DOUBLE_EQ (split.missing, 0.0);
  EXPECT_DOUBLE_EQ (split.false_alarm, 0.5);
  // Negative labels are left out.
  EXPECT_DOUBLE_EQ (mg::hammingDistance ({0, 0, 1, -1}, {0, 0, 1, 0}).distance, 0.0);
}

TEST (Segmentation, CutDiscrepancyByHand)
{
  // Ten points on a line, unit spacing, each joined to the next. Labelling a cuts between 4 and 5 (cut
  // points 4, 5), b between 6 and 7 (6, 7): from a's cut points to b's 2 and 1, back 1 and 2; pooled mean
  // 1.5; the points' mean distance to their centroid (4.5) is 2.5: CD = 0.6, either way round.
  mg::GeodesicGraph g;
  g.n = 10;
  g.offsets.push_back (0);
  for (int i = 0; i < 10; ++i) {
    for (const int j : {i - 1, i + 1})
      if (j >= 0 && j < 10) {
        g.nbr.push_back (j);
        g.length.push_back (1.f);
      }
    g.offsets.push_back (static_cast<std::int64_t> (g.nbr.size ()));
  }
  std::vector<float> xyz;
  for (int i = 0; i < 10; ++i) xyz.insert (xyz.end (), {static_cast<float> (i), 0.f, 0.f});
  const std::vector<std::int32_t> a = {0, 0, 0, 0, 0, 1, 1, 1, 1, 1}, b = {3, 3, 3, 3, 3, 3, 3, 8, 8, 8};
  EXPECT_DOUBLE_EQ (mg::cutDiscrepancy (g, xyz.data (), a, b), 0.6);
  EXPECT_DOUBLE_EQ (mg::cutDiscrepancy (g, xyz.data (), b, a), 0.6);
  EXPECT_DOUBLE_EQ (mg::cutDiscrepancy (g, xyz.data (), a, {5, 5, 5, 5, 5, 2, 2, 2, 2, 2}), 0.0); // the same cut, renamed
  EXPECT_DOUBLE_EQ (mg::cutDiscrepancy (g, xyz.data (), a, std::vector<std::int32_t> (10, 0)), 0.0); // no cut: undefined, 0
  // Two cuts against one: a's cut points {4, 5} to c's {1, 2, 6, 7}: 2, 1; c's to a's: 3, 2, 1, 2. Pooled:
  // 11 / 6, over 2.5.
  const std::vector<std::int32_t> c = {0, 0, 1, 1, 1, 1, 1, 2, 2, 2};
  EXPECT_NEAR (mg::cutDiscrepancy (g, xyz.data (), a, c), 11.0 / 6 / 2.5, 1e-12);
  // Unlabelled points are neither cut points nor counted: point 9 unlabelled moves the centroid to 4 and
  // the radius to 20 / 9.
  std::vector<std::int32_t> a9 = a, b9 = b;
  b9[9] = -1;
  EXPECT_NEAR (mg::cutDiscrepancy (g, xyz.data (), a9, b9), 1.5 / (20.0 / 9), 1e-12);
  EXPECT_THROW (mg::cutDiscrepancy (g, xyz.data (), a, {0, 1}), mg::InvalidArgument);
}

namespace {

/** \brief The protrusion function by the plain algorithm (the reference the engine's faster one must equal
 *  bit for bit): farthest-point sampling with m whole host fields one after another (the first of equal
 *  farthest points), the cells of the representatives, their one-ring areas, the sum over the fields
 *  (read as float, in the representatives' order) normalised to [0, 1] over the points with a cell. */
struct PlainProtrusion
{
  std::vector<std::int32_t> reps;
  mg::GeodesicField cells;
  std::vector<double> area, value; // value: NaN outside every cell
};

PlainProtrusion
plainProtrusion (const mg::GeodesicGraph& g, std::size_t m)
{
  PlainProtrusion out;
  const std::size_t n = g.n;
  auto farthest = [&] (const std::vector<double>& d) {
    std::int32_t best = -1;
    for (std::size_t i = 0; i < n; ++i)
      if (std::isfinite (d[i]) && (best < 0 || d[i] > d[static_cast<std::size_t> (best)])) best = static_cast<std::int32_t> (i);
    return best;
  };
  std::int32_t next = 0;
  while (g.offsets[static_cast<std::size_t> (next) + 1] == g.offsets[static_cast<std::size_t> (next)]) ++next;
  mg::GeodesicField f;
  mg::geodesicDistances (g, &next, 1, f);
  next = farthest (f.distance);
  std::vector<double> dmin (n, std::numeric_limits<double>::infinity ());
  std::vector<std::vector<double>> fields;
  while (out.reps.size () < m) {
    out.reps.push_back (next);
    mg::geodesicDistances (g, &next, 1, f);
    for (std::size_t i = 0; i < n; ++i) dmin[i] = std::min (dmin[i], f.distance[i]);
    fields.push_back (f.distance);
    next = farthest (dmin);
  }
  mg::geodesicDistances (g, out.reps.data (), out.reps.size (), out.cells);
  const std::vector<double> disk = mg::oneRingDiskAreas (g);
  out.area.assign (out.reps.size (), 0.0);
  std::vector<double> sum (n, 0.0);
  for (std::size_t i = 0; i < n; ++i)
    if (out.cells.source[i] >= 0) out.area[static_cast<std::size_t> (out.cells.source[i])] += disk[i];
  for (std::size_t k = 0; k < out.reps.size (); ++k)
    for (std::size_t i = 0; i < n; ++i)
      if (std::isfinite (fields[k][i])) sum[i] += static_cast<double> (static_cast<float> (fields[k][i])) * out.area[k];
  double lo = std::numeric_limits<double>::infinity (), hi = -lo;
  for (std::size_t i = 0; i < n; ++i)
    if (out.cells.source[i] >= 0) {
      lo = std::min (lo, sum[i]);
      hi = std::max (hi, sum[i]);
    }
  out.value.assign (n, std::numeric_limits<double>::quiet_NaN ());
  for (std::size_t i = 0; i < n; ++i)
    if (out.cells.source[i] >= 0) out.value[i] = (sum[i] - lo) / (hi - lo);
  return out;
}

/** \brief Points of a cell whose values differ (bit for bit). */
std::size_t
valuesDiffer (const PlainProtrusion& plain, const std::vector<double>& value)
{
  std::size_t differ = 0;
  for (std::size_t i = 0; i < value.size (); ++i)
    if (plain.cells.source[i] >= 0 && !(value[i] == plain.value[i])) ++differ;
  return differ;
}

} // namespace

TEST_P (Geodesic, ProtrusionFunctionPeaksAtTheLimbTips)
{
  // A "star": a unit sphere with five capsule limbs (radius 0.25, to 2.2 along +-x, +-y, +z), sampled on the
  // surface of the union. The salient points of f_prot are the five tips, one each.
  const float dirs[5][3] = {{1, 0, 0}, {-1, 0, 0}, {0, 1, 0}, {0, -1, 0}, {0, 0, 1}};
  const float L = 2.2f, rl = 0.25f;
  auto insideLimb = [&] (const float* p, int l) {
    const float t = std::max (0.f, std::min (L, p[0] * dirs[l][0] + p[1] * dirs[l][1] + p[2] * dirs[l][2]));
    const float q[3] = {p[0] - t * dirs[l][0], p[1] - t * dirs[l][1], p[2] - t * dirs[l][2]};
    return q[0] * q[0] + q[1] * q[1] + q[2] * q[2] < rl * rl * 0.999f;
  };
  std::mt19937 rng (61);
  std::normal_distribution<float> g (0.f, 1.f);
  std::uniform_real_distribution<float> u (0.f, 1.f);
  Cloud c;
  std::vector<std::int32_t> truth; // 0: the body, 1 + l: limb l
  auto keep = [&] (const float* p, int own) {
    if (own != -1 && p[0] * p[0] + p[1] * p[1] + p[2] * p[2] < 0.999f) return false;
    for (int l = 0; l < 5; ++l)
      if (l != own && insideLimb (p, l)) return false;
    c.insert (c.end (), p, p + 3);
    truth.push_back (own + 1);
    return true;
  };
  for (int i = 0; i < 12000; ++i) { // the body
    float v[3] = {g (rng), g (rng), g (rng)};
    const float len = std::sqrt (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    for (float& x : v) x /= len;
    keep (v, -1);
  }
  for (int l = 0; l < 5; ++l)
    for (int i = 0; i < 4000; ++i) { // each limb: a point on its capsule surface, area-uniform enough
      float w[3] = {g (rng), g (rng), g (rng)};
      const float d = w[0] * dirs[l][0] + w[1] * dirs[l][1] + w[2] * dirs[l][2];
      for (int a = 0; a < 3; ++a) w[a] -= d * dirs[l][a];
      const float wl = std::sqrt (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
      const float t = u (rng) * (L + rl);
      float p[3];
      if (t <= L) {
        for (int a = 0; a < 3; ++a) p[a] = t * dirs[l][a] + rl * w[a] / wl;
      } else { // the cap
        float s[3] = {g (rng), g (rng), g (rng)};
        const float sl = std::sqrt (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]);
        const float sd = (s[0] * dirs[l][0] + s[1] * dirs[l][1] + s[2] * dirs[l][2]) / sl;
        const float sign = sd < 0 ? -1.f : 1.f;
        for (int a = 0; a < 3; ++a) p[a] = L * dirs[l][a] + rl * sign * s[a] / sl;
      }
      keep (p, l);
    }
  const mg::GeodesicGraph graph = mg::gabrielGraph (pool_, c.data (), size (c), 12, 20, 0.65f);
  const mg::ProtrusionResult pr = mg::protrusionFunction (graph, 60);
  ASSERT_EQ (pr.representatives.size (), 60u);
  {
    // The plain algorithm gives the same, bit for bit (the sampling's pruned searches and the concurrent
    // fields change nothing): 60 whole fields one after another, the sum over them in their order.
    const PlainProtrusion plain = plainProtrusion (graph, 60);
    EXPECT_EQ (plain.reps, pr.representatives);
    EXPECT_EQ (valuesDiffer (plain, pr.value), 0u);
    // With a search on the pool (half of the threads' fields there, on CUDA; the host's otherwise): the same.
    const mg::GeodesicSearch search (pool_, std::make_shared<mg::GeodesicGraph> (graph));
    const mg::ProtrusionResult on_pool = mg::protrusionFunction (graph, 60, &search);
    EXPECT_EQ (on_pool.representatives, pr.representatives);
    EXPECT_EQ (valuesDiffer (plain, on_pool.value), 0u);
  }
  const std::vector<std::int32_t> salient = mg::salientPoints (graph, pr.value, 0.5, 4);
  ASSERT_GE (salient.size (), 5u);
  std::vector<int> hit (5, 0);
  for (std::size_t s = 0; s < 5; ++s) {
    const float* p = &c[3 * static_cast<std::size_t> (salient[s])];
    int best = -1;
    float bd = 1e9f;
    for (int l = 0; l < 5; ++l) {
      const float tip[3] = {(L + rl) * dirs[l][0], (L + rl) * dirs[l][1], (L + rl) * dirs[l][2]};
      const float d = std::sqrt ((p[0] - tip[0]) * (p[0] - tip[0]) + (p[1] - tip[1]) * (p[1] - tip[1]) + (p[2] - tip[2]) * (p[2] - tip[2]));
      if (d < bd) {
        bd = d;
        best = l;
      }
    }
    std::printf ("[ info     ] salient %zu: f_prot %.3f, %.3f from the tip of limb %d\n", s, pr.value[static_cast<std::size_t> (salient[s])], bd, best);
    EXPECT_LT (bd, 0.5f);
    ++hit[static_cast<std::size_t> (best)];
  }
  for (int l = 0; l < 5; ++l) EXPECT_EQ (hit[static_cast<std::size_t> (l)], 1) << "limb " << l;
  // The core is low: the body's points have the smallest values.
  double body = 0;
  std::size_t nb = 0;
  for (std::size_t i = 0; i < size (c); ++i)
    if (c[3 * i] * c[3 * i] + c[3 * i + 1] * c[3 * i + 1] + c[3 * i + 2] * c[3 * i + 2] < 1.01f) {
      body += pr.value[i];
      ++nb;
    }
  EXPECT_LT (body / nb, 0.3);
  // Step (iii): with a low threshold many salient points, grouped into exactly one per limb.
  const std::vector<std::int32_t> many = mg::salientPoints (graph, pr.value, 0.2, 1);
  const std::vector<std::int32_t> reps = mg::groupSalientPoints (graph, pr.value, many);
  std::printf ("[ info     ] %zu salient points at threshold 0.2 (1 ring), grouped into %zu protrusions\n", many.size (), reps.size ());
  EXPECT_GT (many.size (), 5u);
  ASSERT_EQ (reps.size (), 5u);
  std::vector<int> limb_hit (5, 0);
  for (std::int32_t rp : reps) {
    const float* p = &c[3 * static_cast<std::size_t> (rp)];
    for (int l = 0; l < 5; ++l)
      if (p[0] * dirs[l][0] + p[1] * dirs[l][1] + p[2] * dirs[l][2] > 1.5f) ++limb_hit[static_cast<std::size_t> (l)];
  }
  for (int l = 0; l < 5; ++l) EXPECT_EQ (limb_hit[static_cast<std::size_t> (l)], 1) << "limb " << l;
  // Step (iv): the core grown to hold half of the paths between the limbs holds the body, not the tips.
  const std::vector<std::uint8_t> core = mg::coreRegion (graph, c.data (), pr.value, reps, 0.5);
  std::size_t body_in = 0, body_all = 0, tips_in = 0, tips_all = 0;
  for (std::size_t i = 0; i < size (c); ++i) {
    const float* p = &c[3 * i];
    const float r2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
    if (r2 < 1.01f) {
      ++body_all;
      body_in += core[i];
    }
    if (r2 > 1.9f * 1.9f) {
      ++tips_all;
      tips_in += core[i];
    }
  }
  std::printf ("[ info     ] core: %.1f%% of the body, %.1f%% of the limbs beyond 1.9\n", 100.0 * body_in / body_all, 100.0 * tips_in / tips_all);
  EXPECT_GT (body_in, 0.95 * body_all);
  EXPECT_LT (tips_in, 0.05 * tips_all);
  // Parts: the core and one part per protrusion, against the primitives the points were sampled from.
  const std::vector<std::int32_t> labels = mg::protrusionLabels (graph, reps);
  const double ri = mg::randIndex (labels, truth);
  std::printf ("[ info     ] Rand index against the primitives: %.4f\n", ri);
  EXPECT_GE (ri, 0.9);
  EXPECT_DOUBLE_EQ (mg::randIndex (truth, truth), 1.0);
  const mg::ConsistencyError ce = mg::consistencyError (labels, truth);
  std::printf ("[ info     ] consistency errors against the primitives: GCE %.4f, LCE %.4f\n", ce.gce, ce.lce);
  EXPECT_LT (ce.gce, 0.15);
  EXPECT_LE (ce.lce, ce.gce);
  // The PCL class: the same parts, the core first, and the same labels on every run.
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  for (std::size_t i = 0; i < size (c); ++i) cloud->push_back (pcl::PointXYZ (c[3 * i], c[3 * i + 1], c[3 * i + 2]));
  pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ> seg;
  seg.setDevicePool (pool_);
  seg.setInputCloud (cloud);
  seg.setSalientThreshold (0.2); // as above
  std::vector<pcl::PointIndices> parts;
  seg.segment (parts);
  ASSERT_EQ (parts.size (), 6u);
  // The class refines the boundaries by a minimum cut after the steps above.
  const mg::GeodesicGraph& gg = graph;
  std::vector<std::int32_t> refined = labels;
  mg::refineProtrusionBoundaries (gg, mg::jetGaussianCurvature (gg, c.data ()), refined);
  EXPECT_EQ (seg.getLabels (), refined);
  const double ri_refined = mg::randIndex (refined, truth);
  std::printf ("[ info     ] after the minimum-cut refinement: Rand index %.4f\n", ri_refined);
  EXPECT_GE (ri_refined, 0.9);
  std::size_t total = 0;
  for (const auto& p : parts) total += p.indices.size ();
  EXPECT_EQ (total, size (c));
  EXPECT_EQ (seg.getColoredCloud ()->size (), size (c));
}

TEST (Segmentation, RenumberedHostSearchesKeepTheOriginalTies)
{
  // Two grids (600 x 510: past the size from which the host renumbers; 12 x 9) and a lone point, numbered
  // at random, every edge of length 1 but some
  // of length 0: ties everywhere (equal distances, a farthest point among many, cells' borders, equal
  // points joined by a zero edge). The host searches run on a breadth-first renumbering of the graph; the
  // results must be those of the plain algorithm on the original numbering, ties broken the same.
  std::mt19937 rng (5);
  std::vector<std::pair<std::int32_t, std::int32_t>> edges;
  std::size_t n = 0;
  for (const auto& wh : {std::make_pair (600, 510), std::make_pair (12, 9)}) {
    const std::int32_t base = static_cast<std::int32_t> (n);
    for (int y = 0; y < wh.second; ++y)
      for (int x = 0; x < wh.first; ++x) {
        const std::int32_t p = base + y * wh.first + x;
        if (x + 1 < wh.first) edges.emplace_back (p, p + 1);
        if (y + 1 < wh.second) edges.emplace_back (p, p + wh.first);
      }
    n += static_cast<std::size_t> (wh.first * wh.second);
  }
  ++n; // the lone point
  std::vector<std::int32_t> perm (n);
  for (std::size_t i = 0; i < n; ++i) perm[i] = static_cast<std::int32_t> (i);
  std::shuffle (perm.begin (), perm.end (), rng);
  std::vector<std::vector<std::pair<std::int32_t, float>>> rows (n);
  std::uniform_int_distribution<int> zero (0, 19);
  for (const auto& e : edges) {
    const float len = zero (rng) == 0 ? 0.f : 1.f;
    rows[static_cast<std::size_t> (perm[static_cast<std::size_t> (e.first)])].emplace_back (perm[static_cast<std::size_t> (e.second)], len);
    rows[static_cast<std::size_t> (perm[static_cast<std::size_t> (e.second)])].emplace_back (perm[static_cast<std::size_t> (e.first)], len);
  }
  mg::GeodesicGraph g;
  g.n = n;
  g.offsets.assign (1, 0);
  for (auto& row : rows) {
    std::sort (row.begin (), row.end ());
    for (const auto& e : row) {
      g.nbr.push_back (e.first);
      g.length.push_back (e.second);
    }
    g.offsets.push_back (static_cast<std::int64_t> (g.nbr.size ()));
  }
  const std::size_t m = 12;
  const mg::ProtrusionResult pr = mg::protrusionFunction (g, m);
  // The plain algorithm: whole fields one after another, the first of equal farthest points.
  const PlainProtrusion plain = plainProtrusion (g, m);
  EXPECT_EQ (plain.reps, pr.representatives);
  EXPECT_EQ (plain.cells.source, pr.region); // the cells' ties: the nearest source's index, then the predecessor
  EXPECT_EQ (plain.area, pr.area);
  EXPECT_EQ (valuesDiffer (plain, pr.value), 0u);
  mg::GeodesicField f;
  // The grouping's stopped searches: the pairwise distances of the plain fields.
  std::vector<std::int32_t> salient = mg::salientPoints (g, pr.value, 0.3, 1);
  ASSERT_GE (salient.size (), 3u);
  if (salient.size () > 8) salient.resize (8);
  std::vector<std::vector<double>> d (salient.size ());
  for (std::size_t s = 0; s < salient.size (); ++s) {
    mg::geodesicDistances (g, &salient[s], 1, f);
    d[s] = f.distance;
  }
  double total = 0;
  std::size_t pairs = 0;
  for (std::size_t a = 0; a < salient.size (); ++a)
    for (std::size_t b = a + 1; b < salient.size (); ++b) {
      total += d[a][static_cast<std::size_t> (salient[b])];
      ++pairs;
    }
  std::vector<std::size_t> kept;
  for (std::size_t s = 0; s < salient.size (); ++s) { // salientPoints() orders them as the grouping does
    bool joined = false;
    for (std::size_t r : kept) joined = joined || d[r][static_cast<std::size_t> (salient[s])] < total / static_cast<double> (pairs);
    if (!joined) kept.push_back (s);
  }
  std::vector<std::int32_t> grouped;
  for (std::size_t r : kept) grouped.push_back (salient[r]);
  EXPECT_EQ (grouped, mg::groupSalientPoints (g, pr.value, salient, 1.0));
  // The labels: a protrusion's points lie in its representative's cell, the plain field's.
  const std::vector<std::int32_t> labels = mg::protrusionLabels (g, grouped, 1.5);
  mg::geodesicDistances (g, grouped.data (), grouped.size (), f);
  std::size_t labelled = 0, differ = 0;
  for (std::size_t i = 0; i < n; ++i)
    if (labels[i] > 0) {
      ++labelled;
      differ += labels[i] - 1 == f.source[i] ? 0 : 1;
    }
  EXPECT_GT (labelled, 0u);
  EXPECT_EQ (differ, 0u);
}

TEST_P (Geodesic, GroupingByBoundsIsTheExactRule)
{
  // The grouping decided from landmarks' bounds (xyz given) against the rule from every pair (no xyz), on
  // the figure with many salient points (a low threshold, one ring), at several factors, with the pool's
  // search and without; then the figure twice over as two components (pairs across them: no distance).
  const FigureGraph fig = figureGraph (pool_, 40000, 5);
  const mg::ProtrusionResult pr = mg::protrusionFunction (fig.g, 60);
  const std::vector<std::int32_t> salient = mg::salientPoints (fig.g, pr.value, 0.05, 1);
  std::printf ("[ info     ] %zu salient points\n", salient.size ());
  ASSERT_GE (salient.size (), 64u);
  auto graph = std::make_shared<const mg::GeodesicGraph> (fig.g);
  mg::GeodesicSearch search (pool_, graph);
  std::size_t decided = 0, fell_back = 0;
  std::size_t past_33 = 0; // groupings that went on past the first 33 rows (106 salient points: 58 at most)
  for (double factor : {0.8, 1.0, 1.4}) { // by the bounds from 33 rows, from 58, then every pair (at 40k points, seed 5)
    const std::vector<std::int32_t> exact = mg::groupSalientPoints (fig.g, pr.value, salient, factor);
    for (const mg::GeodesicSearch* on : std::initializer_list<const mg::GeodesicSearch*> {nullptr, &search}) {
      mg::SalientGrouping st;
      EXPECT_EQ (mg::groupSalientPoints (fig.g, pr.value, salient, factor, on, fig.xyz.data (), &st), exact) << "factor " << factor;
      EXPECT_GE (st.landmarks, 1u);
      decided += st.by_bounds ? 1 : 0;
      fell_back += st.by_bounds ? 0 : 1;
      past_33 += st.landmarks > 33 ? 1 : 0;
      std::printf ("[ info     ] factor %.1f: %zu representatives, %zu landmarks, %s\n", factor, exact.size (), st.landmarks,
                   st.by_bounds ? "by the bounds" : "every pair");
    }
  }
  EXPECT_GT (decided, 0u) << "the bounds never decided: the test would not check them";
  EXPECT_GT (fell_back, 0u) << "every grouping decided by the bounds: the fallback (the landmarks' rows kept) is not checked";
  EXPECT_GT (past_33, 0u) << "no grouping went past 33 rows: the later rounds are not checked";
  // Two copies, the second one's points moved apart (another component of the graph).
  const std::size_t n = fig.g.n;
  mg::GeodesicGraph two = fig.g;
  for (std::size_t i = 0; i < n; ++i) two.offsets.push_back (fig.g.offsets[i + 1] + static_cast<std::int64_t> (fig.g.nbr.size ()));
  for (std::int32_t v : fig.g.nbr) two.nbr.push_back (v + static_cast<std::int32_t> (n));
  two.length.insert (two.length.end (), fig.g.length.begin (), fig.g.length.end ());
  two.n = 2 * n;
  std::vector<float> xyz2 (fig.xyz);
  for (std::size_t i = 0; i < n; ++i) xyz2.insert (xyz2.end (), {fig.xyz[3 * i] + 50.f, fig.xyz[3 * i + 1], fig.xyz[3 * i + 2]});
  std::vector<double> value2 (pr.value);
  for (std::size_t i = 0; i < n; ++i) value2.push_back (0.999 * pr.value[i]); // no ties with the first copy
  const std::vector<std::int32_t> salient2 = mg::salientPoints (two, value2, 0.1, 1); // 88, both copies
  ASSERT_GE (salient2.size (), 64u);
  ASSERT_TRUE (std::any_of (salient2.begin (), salient2.end (), [n] (std::int32_t v) { return static_cast<std::size_t> (v) < n; }));
  ASSERT_TRUE (std::any_of (salient2.begin (), salient2.end (), [n] (std::int32_t v) { return static_cast<std::size_t> (v) >= n; }));
  mg::GeodesicSearch search2 (pool_, std::make_shared<const mg::GeodesicGraph> (two));
  decided = 0;
  for (double factor : {1.0, 0.8}) { // by the bounds, then every pair
    const std::vector<std::int32_t> exact = mg::groupSalientPoints (two, value2, salient2, factor);
    for (const mg::GeodesicSearch* on : std::initializer_list<const mg::GeodesicSearch*> {nullptr, &search2}) {
      mg::SalientGrouping st;
      EXPECT_EQ (mg::groupSalientPoints (two, value2, salient2, factor, on, xyz2.data (), &st), exact) << "two copies, factor " << factor;
      std::printf ("[ info     ] two copies, factor %.1f: %zu representatives, %zu landmarks, %s\n", factor, exact.size (), st.landmarks,
                   st.by_bounds ? "by the bounds" : "every pair");
      decided += st.by_bounds ? 1 : 0;
    }
  }
  EXPECT_GT (decided, 0u) << "the bounds never decided across two components";
}

namespace {

struct GroupingCounts
{
  std::size_t decided = 0, fell_back = 0, calls = 0, past_80 = 0;
};

/** \brief The bounds against every pair on random clouds of one to four components (noisy elongated blobs
 *  of blob_min + [0, blob_span) points, far apart), random values, salient_min + [0, salient_span) salient
 *  points, factors from 0.02 to 1.6: the same representatives every time. */
GroupingCounts
randomGroupings (unsigned seed, int trials, std::size_t blob_min, std::size_t blob_span, std::size_t salient_min, std::size_t salient_span)
{
  const mg::DevicePool::Ptr pool = mg::DevicePool::create ("cpu");
  std::mt19937 rng (seed);
  std::normal_distribution<float> normal (0.f, 1.f);
  std::uniform_real_distribution<double> unit (0.0, 1.0);
  GroupingCounts c;
  for (int trial = 0; trial < trials; ++trial) {
    const int blobs = 1 + trial % 4;
    std::vector<float> xyz;
    for (int b = 0; b < blobs; ++b) {
      const std::size_t m = blob_min + rng () % blob_span;
      for (std::size_t i = 0; i < m; ++i) { // a noisy elongated blob (sigma 3 along x), centres 40 apart
        float p[3] = {3.f * normal (rng), normal (rng), 0.3f * normal (rng)};
        xyz.insert (xyz.end (), {p[0] + 40.f * static_cast<float> (b), p[1], p[2]});
      }
    }
    const std::size_t n = xyz.size () / 3;
    const mg::GeodesicGraph g = mg::gabrielGraph (pool, xyz.data (), n, 3 * sizeof (float), 10, 0.65f);
    std::vector<double> value (n);
    for (double& v : value) v = unit (rng);
    std::vector<std::int32_t> salient (n);
    for (std::size_t i = 0; i < n; ++i) salient[i] = static_cast<std::int32_t> (i);
    std::shuffle (salient.begin (), salient.end (), rng);
    salient.resize (std::min<std::size_t> (n, salient_min + rng () % salient_span));
    for (double factor : {0.02, 0.1, 0.3, 0.5, 0.7, 0.9, 1.1, 1.3, 1.6}) {
      mg::SalientGrouping st;
      EXPECT_EQ (mg::groupSalientPoints (g, value, salient, factor, nullptr, xyz.data (), &st), mg::groupSalientPoints (g, value, salient, factor))
          << "seed " << seed << ", trial " << trial << ", " << salient.size () << " salient points, factor " << factor;
      c.decided += st.by_bounds ? 1 : 0;
      c.fell_back += st.by_bounds ? 0 : 1;
      c.past_80 += st.landmarks >= 80 ? 1 : 0;
      ++c.calls;
    }
  }
  std::printf ("[ info     ] %zu groupings: %zu decided by the bounds, %zu from every pair, %zu from 80 rows or more\n", c.calls, c.decided,
               c.fell_back, c.past_80);
  return c;
}

} // namespace

TEST (Segmentation, GroupingByBoundsOnRandomGraphs)
{
  // 64-200 salient points (budgets of 35-110 rows): both outcomes (decided by the bounds, and every pair
  // after all, the landmarks' rows kept) seen.
  const GroupingCounts c = randomGroupings (41, 24, 150, 250, 64, 137);
  EXPECT_GT (c.decided, 0u);
  EXPECT_GT (c.fell_back, 0u);
}

TEST (Segmentation, GroupingByBoundsOnLargerRandomGraphs)
{
  // 240-639 salient points (budgets of 132-351 rows): the rounds of 1.4x (33 -> 80 -> 192) taken, groupings
  // decided and fallen back after them.
  const GroupingCounts c = randomGroupings (43, 8, 300, 500, 240, 400);
  EXPECT_GT (c.decided, 0u);
  EXPECT_GT (c.fell_back, 0u);
  EXPECT_GT (c.past_80, 0u) << "no grouping went on to 80 rows: the later rounds are not checked";
}

TEST_P (Geodesic, MergeStepFollowsItsDefinition)
{
  // mergeFlatBoundaries (which measures only the joinable pairs, and after a join only the joined part's)
  // against its definition written out with the public partBoundaries(): every pair measured again after
  // every join, the non-concave pair of least widening below the bound joined into the lower label. The
  // labels before the merge: the figure's segmentation with the merge step off (two levels: many parts,
  // concave and flat boundaries).
  const FigureGraph fig = figureGraph (pool_, 40000, 11);
  const mg::GeodesicGraph& g = fig.g;
  const std::vector<float>& xyz = fig.xyz;
  mg::ProtrusionParams off;
  off.merge_widening = 0;
  off.levels = 2;
  const mg::ProtrusionSegments before = mg::segmentProtrusions (g, xyz.data (), off, pool_);
  mg::ProtrusionParams prm;
  prm.levels = 2;
  const std::vector<double> K = mg::jetGaussianCurvature (g, xyz.data (), prm.merge_jet);
  std::vector<std::int32_t> labels = before.labels, reps = before.representatives;
  mg::mergeFlatBoundaries (g, K, prm, labels, reps);
  std::vector<std::int32_t> want = before.labels, want_reps = before.representatives;
  int joins = 0, concave = 0;
  for (;;) {
    const std::vector<mg::PartBoundary> pbs = mg::partBoundaries (g, K, want, prm.merge_reach);
    const mg::PartBoundary* best = nullptr;
    for (const mg::PartBoundary& pb : pbs) {
      const double w = std::max (pb.widening, pb.widening_small);
      if (joins == 0 && !(pb.curvature > prm.merge_curvature)) ++concave;
      if (w < prm.merge_widening && pb.curvature > prm.merge_curvature && (!best || w < std::max (best->widening, best->widening_small))) best = &pb;
    }
    if (!best) break;
    const std::int32_t a = best->a, b = best->b;
    for (std::int32_t& l : want)
      if (l == b) l = a;
      else if (l > b) --l;
    want_reps.erase (want_reps.begin () + (b - 1));
    ++joins;
  }
  std::printf ("[ info     ] %d parts before, %d joins, %d concave boundaries\n",
               *std::max_element (before.labels.begin (), before.labels.end ()) + 1, joins, concave);
  EXPECT_GT (joins, 0) << "the figure should have something to join";
  EXPECT_GT (concave, 0) << "and concave boundaries the merge step does not measure";
  EXPECT_EQ (labels, want);
  EXPECT_EQ (reps, want_reps);
}

TEST_P (Geodesic, MergeJoinsPartsWithoutANeck)
{
  // The figure's primitives as parts, with the torso cut across its widest section (z = 0) into two: the
  // merge step joins the two halves (no side widens beyond that cut) and keeps the head, the arms and the
  // legs, whose boundaries open into the wider torso.
  const FigureGraph fig = figureGraph (pool_, 20000, 7);
  const mg::GeodesicGraph& g = fig.g;
  const std::vector<float>& xyz = fig.xyz;
  const std::vector<std::int32_t>& truth = fig.truth;
  std::vector<std::int32_t> labels = truth;
  for (std::size_t i = 0; i < labels.size (); ++i)
    if (labels[i] == 0 && xyz[3 * i + 2] < 0.f) labels[i] = 6;
  std::vector<std::int32_t> reps = {1, 2, 3, 4, 5, 6}; // one per part 1..6 (their values do not matter here)
  const mg::ProtrusionParams prm;
  const std::vector<double> K = mg::jetGaussianCurvature (g, xyz.data (), prm.merge_jet);
  for (const mg::PartBoundary& pb : mg::partBoundaries (g, K, labels, prm.merge_reach))
    std::printf ("[ info     ] parts %d | %d: widening %.2f / %.2f, curvature %.2f\n", pb.a, pb.b, pb.widening, pb.widening_small, pb.curvature);
  mg::mergeFlatBoundaries (g, K, prm, labels, reps);
  EXPECT_DOUBLE_EQ (mg::randIndex (labels, truth), 1.0);
  EXPECT_EQ (reps, (std::vector<std::int32_t>{1, 2, 3, 4, 5}));
  EXPECT_EQ (*std::max_element (labels.begin (), labels.end ()), 5);
}

namespace {

/** \brief A W x H grid, 4-neighbour edges of length 1: point (x, y) is y * W + x. */
mg::GeodesicGraph
gridGraph (int W, int H)
{
  mg::GeodesicGraph g;
  g.n = static_cast<std::size_t> (W * H);
  g.offsets.push_back (0);
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const int i = y * W + x;
      for (int j : {i - W, i - 1, i + 1, i + W}) { // ascending
        if (j < 0 || j >= W * H || (j == i - 1 && x == 0) || (j == i + 1 && x == W - 1)) continue;
        g.nbr.push_back (j);
        g.length.push_back (1.f);
      }
      g.offsets.push_back (static_cast<std::int64_t> (g.nbr.size ()));
    }
  return g;
}

/** \brief What a user may trust of a segmentation's labels: 0..P each used (-1 else), none below
 *  min_points; P + 1 parts, parts[l] exactly label l's points, ascending; P representatives. */
void
expectTrustworthyParts (const std::vector<std::int32_t>& labels, const std::vector<pcl::PointIndices>& parts, std::size_t representatives,
                        std::size_t min_points)
{
  std::int32_t top = -1;
  for (std::int32_t l : labels) {
    EXPECT_GE (l, -1);
    top = std::max (top, l);
  }
  std::vector<std::size_t> size (static_cast<std::size_t> (top + 1), 0);
  for (std::int32_t l : labels)
    if (l >= 0) ++size[static_cast<std::size_t> (l)];
  ASSERT_EQ (parts.size (), size.size ());
  EXPECT_EQ (representatives + 1, parts.size ());
  for (std::size_t l = 0; l < size.size (); ++l) {
    EXPECT_GT (size[l], 0u) << "label " << l << " unused";
    if (parts.size () > 1) EXPECT_GE (size[l], min_points) << "part " << l;
    std::vector<pcl::index_t> want;
    for (std::size_t i = 0; i < labels.size (); ++i)
      if (labels[i] == static_cast<std::int32_t> (l)) want.push_back (static_cast<pcl::index_t> (i));
    EXPECT_EQ (parts[l].indices, want) << "part " << l;
  }
}

} // namespace

TEST (Segmentation, FinalPartsJoinSliversAndNumberFromTheCore)
{
  // A 30 x 30 grid: label 1 the columns x < 12 (360 points), 2 the columns 12..19 but a sliver (label 5:
  // x = 12, y 0..2, 3 edges into 1, 4 into 2), 3 the columns 20..29 but a 3 x 3 patch (label 4) inside
  // it; two points unreachable (-1); label 0, the core, empty. Minimum 20: the patch joins 3 (its only
  // neighbour), the sliver 2 (the longer boundary); no core: the largest part, 1, becomes part 0.
  const int W = 30, H = 30;
  const mg::GeodesicGraph g = gridGraph (W, H);
  std::vector<std::int32_t> labels (g.n);
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      std::int32_t& l = labels[static_cast<std::size_t> (y * W + x)];
      l = x < 12 ? 1 : (x < 20 ? 2 : 3);
      if (x == 12 && y <= 2) l = 5;
      if (x >= 24 && x <= 26 && y >= 10 && y <= 12) l = 4;
    }
  labels[static_cast<std::size_t> (29 * W + 0)] = -1;
  labels[static_cast<std::size_t> (29 * W + 29)] = -1;
  std::vector<std::int32_t> want (labels);
  for (std::int32_t& l : want)
    if (l >= 0) l = l == 1 ? 0 : (l == 2 || l == 5 ? 1 : 2);
  std::vector<std::int32_t> a = labels, reps = {101, 102, 103, 104, 105};
  mg::finalizeParts (g, 20, a, reps);
  EXPECT_EQ (a, want);
  EXPECT_EQ (reps, (std::vector<std::int32_t>{102, 103}));
  // The same with a core of 36 points (x 0..3, y 20..28): it stays part 0, though not the largest;
  // the others keep their order.
  std::vector<std::int32_t> b = labels;
  for (int y = 20; y < 29; ++y)
    for (int x = 0; x < 4; ++x) b[static_cast<std::size_t> (y * W + x)] = 0;
  std::vector<std::int32_t> want_b (b);
  for (std::int32_t& l : want_b)
    if (l > 0) l = l == 1 ? 1 : (l == 2 || l == 5 ? 2 : 3);
  reps = {101, 102, 103, 104, 105};
  std::vector<std::int32_t> b1 = b;
  mg::finalizeParts (g, 20, b1, reps);
  EXPECT_EQ (b1, want_b);
  EXPECT_EQ (reps, (std::vector<std::int32_t>{101, 102, 103}));
  // Below the minimum (36 points, minimum 40) the core joins label 1 (its only neighbour): no core, the
  // largest, 1 with it, is part 0. And min 1: nothing joins, only the empty labels go.
  reps = {101, 102, 103, 104, 105};
  std::vector<std::int32_t> b2 = b;
  mg::finalizeParts (g, 40, b2, reps);
  std::vector<std::int32_t> want_b2 (b);
  for (std::int32_t& l : want_b2)
    if (l >= 0) l = l <= 1 ? 0 : (l == 2 || l == 5 ? 1 : 2);
  EXPECT_EQ (b2, want_b2);
  EXPECT_EQ (reps, (std::vector<std::int32_t>{102, 103}));
  std::vector<std::int32_t> c = labels;
  reps = {101, 102, 103, 104, 105};
  mg::finalizeParts (g, 1, c, reps);
  std::vector<std::int32_t> want_c (labels); // 1 largest: part 0; then 2, 3, 4, 5
  for (std::int32_t& l : want_c)
    if (l >= 0) l = l == 1 ? 0 : l - 1;
  EXPECT_EQ (c, want_c);
  EXPECT_EQ (reps, (std::vector<std::int32_t>{102, 103, 104, 105}));
  // One part alone stays, whatever its size.
  std::vector<std::int32_t> one (g.n, 3);
  reps = {1, 2, 3};
  mg::finalizeParts (g, 10000, one, reps);
  EXPECT_EQ (one, std::vector<std::int32_t> (g.n, 0));
  EXPECT_TRUE (reps.empty ());
  // The default minimum: max (20, 0.5% of the labelled points).
  const mg::ProtrusionParams prm;
  EXPECT_EQ (mg::minPartPoints (prm, 1000), 20u);
  EXPECT_EQ (mg::minPartPoints (prm, 100000), 500u);
  mg::ProtrusionParams fixed;
  fixed.min_part_points = 7;
  EXPECT_EQ (mg::minPartPoints (fixed, 100000), 7u);
}

TEST_P (Geodesic, PartsAreNumberedFromTheCoreWithoutGapsOrSlivers)
{
  // The figure (20k points, two levels as the benchmark runs them; and 3k points, flat): labels 0..P each
  // used, no part below the minimum, segment()'s and getClusters()' parts getLabels()' own, part 0 the
  // torso (the figure's core: mostly primitive 0), and the same labels twice and on cpu and cpu:3.
  for (const std::size_t n : {std::size_t (20000), std::size_t (3000)}) {
    std::vector<std::int32_t> truth;
    const pcl::PointCloud<pcl::PointXYZ>::Ptr cloud = pcl_multigpu_examples::syntheticFigure (n, 5, truth);
    auto run = [&] (const mg::DevicePool::Ptr& pool, std::vector<std::int32_t>* reps) {
      pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ> seg;
      seg.setDevicePool (pool);
      seg.setInputCloud (cloud);
      if (n > 10000) {
        seg.setLevels (2);
        seg.setJump (1.5);
      }
      std::vector<pcl::PointIndices> parts, clusters;
      seg.segment (parts);
      seg.getClusters (clusters);
      const std::vector<std::int32_t>& labels = seg.getLabels ();
      std::size_t labelled = 0;
      for (std::int32_t l : labels) labelled += l >= 0 ? 1 : 0;
      expectTrustworthyParts (labels, parts, seg.getRepresentatives ().size (), mg::minPartPoints (seg.getParameters (), labelled));
      EXPECT_EQ (clusters.size (), parts.size ());
      for (std::size_t p = 0; p < std::min (clusters.size (), parts.size ()); ++p) EXPECT_EQ (clusters[p].indices, parts[p].indices);
      if (reps) *reps = seg.getRepresentatives ();
      std::printf ("[ info     ] %s, figure of %zu points: %zu parts, part 0 of %zu points\n", GetParam ().c_str (), cloud->size (), parts.size (),
                   parts.empty () ? std::size_t (0) : parts[0].indices.size ());
      return labels;
    };
    std::vector<std::int32_t> reps, reps_again;
    const std::vector<std::int32_t> labels = run (pool_, &reps);
    ASSERT_FALSE (labels.empty ());
    std::size_t core = 0, core_torso = 0;
    for (std::size_t i = 0; i < labels.size (); ++i)
      if (labels[i] == 0) {
        ++core;
        core_torso += truth[i] == 0 ? 1 : 0;
      }
    EXPECT_GT (2 * core_torso, core) << "part 0 should be the torso";
    EXPECT_EQ (labels, run (pool_, &reps_again));
    EXPECT_EQ (reps, reps_again);
    EXPECT_EQ (labels, run (mg::DevicePool::create ("cpu"), nullptr));
    EXPECT_EQ (labels, run (mg::DevicePool::create ("cpu:3"), nullptr));
  }
  // The user's minimum: on the 20k figure (two levels), no part under 2,000 points, fewer parts.
  std::vector<std::int32_t> truth;
  const pcl::PointCloud<pcl::PointXYZ>::Ptr cloud = pcl_multigpu_examples::syntheticFigure (20000, 5, truth);
  pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ> seg;
  seg.setDevicePool (pool_);
  seg.setInputCloud (cloud);
  seg.setLevels (2);
  seg.setJump (1.5);
  seg.setMinPartPoints (2000);
  std::vector<pcl::PointIndices> parts;
  seg.segment (parts);
  expectTrustworthyParts (seg.getLabels (), parts, seg.getRepresentatives ().size (), 2000);
  std::printf ("[ info     ] at least 2000 points a part: %zu parts\n", parts.size ());
  EXPECT_GT (parts.size (), 1u);
}

TEST_P (Geodesic, SalientBoundsOffGivesTheSameLabels)
{
  // ProtrusionParams::salient_bounds chooses how step (iii) is decided, in the process: from landmarks'
  // bounds (the default) or from every pair. The same representatives, so the same labels, on the figure
  // with enough salient points for the bounds to be tried (a low threshold, two levels).
  const FigureGraph fig = figureGraph (pool_, 40000, 5);
  mg::ProtrusionParams prm;
  prm.threshold = 0.05;
  prm.levels = 2;
  const mg::ProtrusionResult pr = mg::protrusionFunction (fig.g, prm.representatives);
  ASSERT_GE (mg::salientPoints (fig.g, pr.value, prm.threshold, prm.rings).size (), 64u);
  const mg::ProtrusionSegments with = mg::segmentProtrusions (fig.g, fig.xyz.data (), prm, pool_);
  prm.salient_bounds = false;
  const mg::ProtrusionSegments without = mg::segmentProtrusions (fig.g, fig.xyz.data (), prm, pool_);
  EXPECT_EQ (with.labels, without.labels);
  EXPECT_EQ (with.representatives, without.representatives);
  EXPECT_GT (with.representatives.size (), 1u);
}

#include <mutex>
#include <string>
#include <tuple>

namespace {

/** \brief The (step, done, total) calls of a step progress callback, as they came (recorded under a lock:
 *  the segmentation's may come from its threads). */
struct StepLog
{
  std::mutex mutex;
  std::vector<std::tuple<std::string, std::size_t, std::size_t>> calls;
  std::function<void (const char*, std::size_t, std::size_t)>
  callback ()
  {
    return [this] (const char* step, std::size_t done, std::size_t total) {
      std::lock_guard<std::mutex> lock (mutex);
      calls.emplace_back (step, done, total);
    };
  }
  /** \brief The steps in their order, each begun with done 0, done never decreasing within it, ended
   *  with done == total; a step never comes back once another began. */
  std::vector<std::string>
  steps () const
  {
    std::vector<std::string> out;
    for (std::size_t i = 0; i < calls.size (); ++i) {
      const auto& [step, done, total] = calls[i];
      const bool first = i == 0 || std::get<0> (calls[i - 1]) != step;
      const bool last = i + 1 == calls.size () || std::get<0> (calls[i + 1]) != step;
      if (first) {
        EXPECT_EQ (std::count (out.begin (), out.end (), step), 0) << step << " again";
        out.push_back (step);
        EXPECT_EQ (done, 0u) << step;
      } else {
        EXPECT_GE (done, std::get<1> (calls[i - 1])) << step << " call " << i;
        EXPECT_EQ (total, std::get<2> (calls[i - 1])) << step << " call " << i;
      }
      EXPECT_LE (done, total) << step;
      if (last) EXPECT_EQ (done, total) << step;
    }
    return out;
  }
  /** \brief Calls of `step` strictly between its start and its end. */
  std::size_t
  between (const std::string& step) const
  {
    std::size_t c = 0;
    for (const auto& [s, done, total] : calls) c += s == step && done > 0 && done < total ? 1 : 0;
    return c;
  }
};

} // namespace

TEST_P (Geodesic, PathProgressTellsItsStepsAndChangesNothing)
{
  // The graph, the normals (estimated: none given), then a batch's paths one by one; the same paths as
  // without the callback, bit for bit.
  const Cloud c = sphere (20000, 0.f, 31);
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  for (std::size_t i = 0; i < size (c); ++i) cloud->push_back (pcl::PointXYZ (c[3 * i], c[3 * i + 1], c[3 * i + 2]));
  std::vector<std::pair<int, int>> pairs;
  for (int i = 0; i < 40; ++i) pairs.emplace_back (i * 97, 19999 - i * 131);
  std::vector<mg::GeodesicPathResult> plain, told;
  {
    mg::GeodesicPath<pcl::PointXYZ> gp;
    gp.setDevicePool (pool_);
    gp.setInputCloud (cloud);
    ASSERT_TRUE (gp.compute (pairs, plain));
  }
  StepLog log;
  mg::GeodesicPath<pcl::PointXYZ> gp;
  gp.setDevicePool (pool_);
  gp.setInputCloud (cloud);
  gp.setProgressCallback (log.callback ());
  ASSERT_TRUE (gp.compute (pairs, told));
  EXPECT_EQ (log.steps (), (std::vector<std::string>{"graph", "normals", "paths"}));
  EXPECT_EQ (std::get<2> (log.calls.back ()), pairs.size ());
  ASSERT_EQ (plain.size (), told.size ());
  for (std::size_t k = 0; k < plain.size (); ++k) {
    EXPECT_EQ (plain[k].points, told[k].points) << k;
    EXPECT_EQ (plain[k].iterations, told[k].iterations) << k;
  }
  // A second batch on the same input: its paths only (the graph and the normals are kept).
  log.calls.clear ();
  std::vector<mg::GeodesicPathResult> again;
  ASSERT_TRUE (gp.compute (pairs, again));
  EXPECT_EQ (log.steps (), (std::vector<std::string>{"paths"}));
  EXPECT_EQ (again[3].points, plain[3].points);
}

TEST_P (Geodesic, SegmentationProgressTellsItsStepsAndChangesNothing)
{
  // Every step of a segmentation with pre-smoothing, two levels and the merge step, in order, each begun
  // and ended, the protrusion function's fields and the deeper level's parts counted; the same labels
  // and representatives as without the callback.
  std::vector<std::int32_t> truth;
  const pcl::PointCloud<pcl::PointXYZ>::Ptr cloud = pcl_multigpu_examples::syntheticFigure (30000, 7, truth);
  auto setUp = [&] (pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ>& seg) {
    seg.setDevicePool (pool_);
    seg.setInputCloud (cloud);
    seg.setLevels (2);
    seg.setJump (1.5);
    seg.setPreSmoothing (3);
  };
  pcl::multigpu::ProtrusionSegmentation<pcl::PointXYZ> plain, told;
  setUp (plain);
  setUp (told);
  StepLog log;
  told.setProgressCallback (log.callback ());
  std::vector<pcl::PointIndices> a, b;
  plain.segment (a);
  told.segment (b);
  EXPECT_EQ (log.steps (), (std::vector<std::string>{"presmoothing", "graph", "protrusion function", "salient points", "cuts", "boundaries",
                                                     "deeper level", "merge"}));
  EXPECT_GE (log.between ("protrusion function"), 10u);
  EXPECT_GE (log.between ("deeper level"), 1u);
  EXPECT_GT (a.size (), 6u);
  EXPECT_EQ (plain.getLabels (), told.getLabels ());
  EXPECT_EQ (plain.getRepresentatives (), told.getRepresentatives ());
}
