// Segmentation benchmark: ProtrusionSegmentation on the Princeton Segmentation Benchmark subset in
// ../shared/data/psb (vertices as points, a vertex's label the majority of its faces'), scored by the
// Rand index against each of the three human segmentations (1 - RI, averaged), with the time per model;
// GCE, LCE, the Hamming distance and the cut discrepancy (over the mesh's edges) likewise, and each metric
// between the human segmentations themselves (the ceiling a method can reach).
//
//   segmentation [--data ../shared/data/psb] [--devices SPEC] [--displace 0.01] [--k 20] [--reps 60] [--verbose]
//                [--threshold 0.1] [--rings 1] [--jump 1.5] [--core 0]
//                [--rule first|largest|last] [--refine 0|1] [--levels 2] [--min-part 300] [--presmooth 0] [--group 1]
//                [--deeper-jump 2.4] [--deeper-group 0.8]   (the levels below the first; 0: the first level's)
//                [--merge 1] [--merge-curvature -3] [--merge-reach 2] [--merge-jet 80]   (the merge step; --merge 0: off)
//
// The defaults are the class's except --levels 2 --jump 1.5: the hierarchical mode, whose parts (limbs cut
// into their segments) are what the human segmentations draw; --levels 1 --jump 2 scores the flat default.
//
// --sizes N1,N2,...: instead, the built-in figure (examples/synthetic_figure.h) at those sizes, the time of
// each step (the paper's Table 5: 2.6k, 4.7k, 10.4k, 43k, 173k; and 2M).
// --displace D: each model again with every point moved by up to D x its box diagonal (0: skip).
// --subsample F: each model's vertices kept with probability F (seeded by the model id; every score on the
// kept points, the cut discrepancy's cuts among them with the geodesic distances over the whole mesh): the
// same shapes at a fraction of the points, which the parameters must follow.
#include <pcl/common/common.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdlib>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <map>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "bench_common.h"
#include "pcl/multigpu/protrusion_segmentation.h"
#include "../examples/synthetic_figure.h"

using namespace pcl::multigpu;

namespace {

struct Score
{
  double ri = 0, gce = 0, lce = 0; ///< 1 - RI, GCE, LCE, each the mean over the human segmentations
  double hd = 0, rm = 0, rf = 0;   ///< Hamming distance, its missing and false-alarm rates, likewise
  double cd = 0;                   ///< cut discrepancy over the mesh's edges, likewise
  /// The ceiling: the same metrics between the human segmentations themselves (the mean over their pairs).
  double h_ri = 0, h_gce = 0, h_lce = 0, h_hd = 0, h_cd = 0;
  double ms = 0;
  std::size_t parts = 0;
  std::size_t points = 0; ///< the points segmented (the vertices kept)
};

/** \brief Segment one model (its vertices, displaced by up to `displace` of the box diagonal when > 0,
 *  seeded by the model id) and score it against the human segmentations. */
/** \brief Segmentation parameters: the graph's k and the steps' (the class's defaults unless given). */
struct Params
{
  int k = 20;
  ProtrusionParams steps;
};

/** \brief A segmenter on the cloud with the parameters. */
void
configure (ProtrusionSegmentation<pcl::PointXYZ>& seg, const DevicePool::Ptr& pool, const pcl::PointCloud<pcl::PointXYZ>::Ptr& cloud,
           const Params& prm)
{
  seg.setDevicePool (pool);
  seg.setInputCloud (cloud);
  seg.setKSearch (prm.k);
  seg.setParameters (prm.steps);
}

/** \brief --verbose: each model's relief and part sizes printed. */
bool g_verbose = false;
/** \brief --subsample: the share of each model's vertices kept (1: all). */
double g_subsample = 1.0;

bool
scoreModel (const std::string& dir, int id, const DevicePool::Ptr& pool, const Params& prm, double displace, Score& out, std::size_t& nv)
{
  std::ifstream in (dir + "off/" + std::to_string (id) + ".off");
  std::string head;
  std::size_t nf = 0, ne = 0;
  if (!(in >> head >> nv >> nf >> ne)) return false;
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
  cloud->resize (nv);
  for (std::size_t i = 0; i < nv; ++i) in >> (*cloud)[i].x >> (*cloud)[i].y >> (*cloud)[i].z;
  std::vector<std::array<int, 3>> faces (nf);
  for (std::size_t f = 0; f < nf; ++f) {
    int k;
    in >> k >> faces[f][0] >> faces[f][1] >> faces[f][2];
  }
  // The mesh's edges, for the cut discrepancy's geodesic distances (on the model as given, undisplaced).
  GeodesicGraph mesh;
  std::vector<float> verts (3 * nv);
  {
    for (std::size_t i = 0; i < nv; ++i)
      for (int a = 0; a < 3; ++a) verts[3 * i + static_cast<std::size_t> (a)] = (*cloud)[i].data[a];
    std::vector<std::vector<std::int32_t>> adj (nv);
    for (const auto& f : faces)
      for (int e = 0; e < 3; ++e) {
        const int u = f[static_cast<std::size_t> (e)], v = f[static_cast<std::size_t> ((e + 1) % 3)];
        adj[static_cast<std::size_t> (u)].push_back (v);
        adj[static_cast<std::size_t> (v)].push_back (u);
      }
    mesh.n = nv;
    mesh.offsets.push_back (0);
    for (std::size_t i = 0; i < nv; ++i) {
      std::sort (adj[i].begin (), adj[i].end ());
      adj[i].erase (std::unique (adj[i].begin (), adj[i].end ()), adj[i].end ());
      for (const std::int32_t j : adj[i]) {
        mesh.nbr.push_back (j);
        const float* p = &verts[3 * i];
        const float* q = &verts[3 * static_cast<std::size_t> (j)];
        mesh.length.push_back (std::sqrt ((p[0] - q[0]) * (p[0] - q[0]) + (p[1] - q[1]) * (p[1] - q[1]) + (p[2] - q[2]) * (p[2] - q[2])));
      }
      mesh.offsets.push_back (static_cast<std::int64_t> (mesh.nbr.size ()));
    }
  }
  // The points segmented: every vertex, or with --subsample a seeded share of them.
  std::vector<std::size_t> kept;
  {
    std::mt19937 rng (static_cast<unsigned> (1000 + id));
    std::uniform_real_distribution<double> u (0.0, 1.0);
    for (std::size_t i = 0; i < nv; ++i)
      if (g_subsample >= 1.0 || u (rng) < g_subsample) kept.push_back (i);
  }
  pcl::PointCloud<pcl::PointXYZ>::Ptr all_points = cloud;
  if (kept.size () < nv) {
    cloud.reset (new pcl::PointCloud<pcl::PointXYZ>);
    for (const std::size_t i : kept) cloud->push_back ((*all_points)[i]);
  }
  auto onKept = [&] (const std::vector<std::int32_t>& full) {
    std::vector<std::int32_t> k (kept.size ());
    for (std::size_t j = 0; j < kept.size (); ++j) k[j] = full[kept[j]];
    return k;
  };
  auto onMesh = [&] (const std::vector<std::int32_t>& on_kept) {
    std::vector<std::int32_t> f (nv, -1);
    for (std::size_t j = 0; j < kept.size (); ++j) f[kept[j]] = on_kept[j];
    return f;
  };
  if (displace > 0) { // every point moved by up to displace x the diagonal, uniformly in a ball
    Eigen::Vector4f lo, hi;
    pcl::getMinMax3D (*cloud, lo, hi);
    const float r = static_cast<float> (displace) * (hi - lo).head<3> ().norm ();
    std::mt19937 rng (static_cast<unsigned> (id));
    std::uniform_real_distribution<float> u (-1.f, 1.f);
    for (auto& p : *cloud) {
      float d[3];
      do {
        for (float& x : d) x = u (rng);
      } while (d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > 1.f);
      p.x += r * d[0];
      p.y += r * d[1];
      p.z += r * d[2];
    }
  }
  ProtrusionSegmentation<pcl::PointXYZ> seg;
  configure (seg, pool, cloud, prm);
  std::vector<pcl::PointIndices> parts;
  const auto t0 = std::chrono::steady_clock::now ();
  seg.segment (parts);
  out.ms = std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t0).count ();
  out.parts = parts.size ();
  out.points = cloud->size ();
  if (g_verbose) {
    std::printf ("  model %d relief %.3f parts:", id, seg.getRelief ());
    for (const auto& p : parts) std::printf (" %zu", p.indices.size ());
    std::printf ("\n");
  }
  int m = 0;
  std::vector<std::vector<std::int32_t>> humans;
  for (int h = 0; h < 3; ++h) {
    std::ifstream sf (dir + "seg/" + std::to_string (id) + "_" + std::to_string (h) + ".seg");
    if (!sf) continue;
    std::vector<int> fl (nf);
    for (int& x : fl) sf >> x;
    std::vector<std::map<int, int>> votes (nv);
    for (std::size_t f = 0; f < nf; ++f)
      for (int v : faces[f]) ++votes[static_cast<std::size_t> (v)][fl[f]];
    std::vector<std::int32_t> full (nv, -1);
    for (std::size_t i = 0; i < nv; ++i) {
      int best = 0;
      for (const auto& kv : votes[i])
        if (kv.second > best) {
          best = kv.second;
          full[i] = kv.first;
        }
    }
    std::vector<std::int32_t> truth = onKept (full);
    const ConsistencyError ce = consistencyError (seg.getLabels (), truth);
    const HammingDistance hd = hammingDistance (seg.getLabels (), truth);
    out.ri += 1 - randIndex (seg.getLabels (), truth);
    out.gce += ce.gce;
    out.lce += ce.lce;
    out.hd += hd.distance;
    out.rm += hd.missing;
    out.rf += hd.false_alarm;
    out.cd += cutDiscrepancy (mesh, verts.data (), onMesh (seg.getLabels ()), onMesh (truth));
    humans.push_back (std::move (truth));
    ++m;
  }
  if (!m) return false;
  out.ri /= m;
  out.gce /= m;
  out.lce /= m;
  out.hd /= m;
  out.rm /= m;
  out.rf /= m;
  out.cd /= m;
  int pairs = 0;
  for (std::size_t a = 0; a < humans.size (); ++a)
    for (std::size_t b = a + 1; b < humans.size (); ++b) {
      const ConsistencyError ce = consistencyError (humans[a], humans[b]);
      out.h_ri += 1 - randIndex (humans[a], humans[b]);
      out.h_gce += ce.gce;
      out.h_lce += ce.lce;
      out.h_hd += hammingDistance (humans[a], humans[b]).distance;
      out.h_cd += cutDiscrepancy (mesh, verts.data (), onMesh (humans[a]), onMesh (humans[b]));
      ++pairs;
    }
  if (pairs) {
    out.h_ri /= pairs;
    out.h_gce /= pairs;
    out.h_lce /= pairs;
    out.h_hd /= pairs;
    out.h_cd /= pairs;
  }
  return true;
}

} // namespace

int
main (int argc, char** argv)
{
  const std::string dir = bench::arg (argc, argv, "--data", "../shared/data/psb") + "/";
  g_verbose = bench::flag (argc, argv, "--verbose");
  g_subsample = std::stod (bench::arg (argc, argv, "--subsample", "1"));
  const std::string spec = bench::arg (argc, argv, "--devices", defaultDevicePool ()->describe ().rfind ("cuda", 0) == 0 ? "cuda:0" : "cpu");
  const double displace = std::stod (bench::arg (argc, argv, "--displace", "0.01"));
  Params prm;
  ProtrusionParams& st = prm.steps;
  prm.k = std::stoi (bench::arg (argc, argv, "--k", "20"));
  st.rings = std::stoi (bench::arg (argc, argv, "--rings", "1"));
  st.representatives = std::stoull (bench::arg (argc, argv, "--reps", "60"));
  st.threshold = std::stod (bench::arg (argc, argv, "--threshold", "0.1"));
  st.jump = std::stod (bench::arg (argc, argv, "--jump", "1.5"));
  st.core_fraction = std::stod (bench::arg (argc, argv, "--core", "0"));
  st.levels = std::stoi (bench::arg (argc, argv, "--levels", "2"));
  st.min_part = std::stoull (bench::arg (argc, argv, "--min-part", "300"));
  st.presmooth = std::stoi (bench::arg (argc, argv, "--presmooth", "0"));
  st.group = std::stod (bench::arg (argc, argv, "--group", "1"));
  st.refine = bench::arg (argc, argv, "--refine", "1") == "1";
  st.deeper_jump = std::stod (bench::arg (argc, argv, "--deeper-jump", "2.4"));
  st.deeper_group = std::stod (bench::arg (argc, argv, "--deeper-group", "0.8"));
  st.merge_widening = std::stod (bench::arg (argc, argv, "--merge", "1"));
  st.merge_curvature = std::stod (bench::arg (argc, argv, "--merge-curvature", "-3"));
  st.merge_reach = std::stod (bench::arg (argc, argv, "--merge-reach", "2"));
  st.merge_jet = std::stoi (bench::arg (argc, argv, "--merge-jet", "80"));
  const std::string rule = bench::arg (argc, argv, "--rule", "largest");
  st.rule = rule == "last" ? ProtrusionCut::kLastJump : (rule == "first" ? ProtrusionCut::kFirstJump : ProtrusionCut::kLargestJump);
  DevicePool::Ptr pool = DevicePool::create (spec);
  const std::string sizes = bench::arg (argc, argv, "--sizes", "");
  if (!sizes.empty ()) { // the timing mode: the built-in figure at the given sizes, the time of each step
    std::printf ("segmentation %s: the built-in figure, levels %d, time of each step (ms)\n", pool->describe ().c_str (), prm.steps.levels);
    std::printf ("%9s %6s %9s %9s %9s %9s %9s %9s %9s %9s %7s\n", "points", "parts", "graph", "function", "salient", "cut", "refine", "deeper",
                 "merge", "total", "RI");
    std::stringstream ss (sizes);
    for (std::string item; std::getline (ss, item, ',');) {
      // The figure keeps the samples outside the other primitives (~90% of what it is asked for): asked
      // again for more until it has at least the size given, so that a row is the size it says (until
      // c2d8b70 the rows of 173000 and 2000000 were figures of 155,857 and 1,803,467 points).
      const std::size_t want = std::stoull (item);
      std::vector<std::int32_t> truth;
      auto cloud = pcl_multigpu_examples::syntheticFigure (want, 7, truth);
      for (std::size_t ask = want; cloud->size () < want && !cloud->empty ();) {
        ask = static_cast<std::size_t> (std::ceil (static_cast<double> (ask) * want / static_cast<double> (cloud->size ()) * 1.001));
        cloud = pcl_multigpu_examples::syntheticFigure (ask, 7, truth);
      }
      ProtrusionSegmentation<pcl::PointXYZ> seg;
      configure (seg, pool, cloud, prm);
      std::vector<pcl::PointIndices> parts;
      const auto t0 = std::chrono::steady_clock::now ();
      seg.segment (parts);
      const double total = std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t0).count ();
      const auto& t = seg.getTimings ();
      std::printf ("%9zu %6zu %9.1f %9.1f %9.1f %9.1f %9.1f %9.1f %9.1f %9.1f %7.4f\n", cloud->size (), parts.size (), seg.getGraphTime (),
                   t.function, t.salient, t.cut, t.refine, t.deeper, t.merge, total, randIndex (seg.getLabels (), truth));
      std::fflush (stdout);
    }
    return 0;
  }
  const int classes[11] = {1, 61, 81, 121, 161, 181, 201, 221, 241, 281, 381};
  const char* names[11] = {"Human", "Airplane", "Ant", "Octopus", "Teddy", "Hand", "Plier", "Fish", "Bird", "Armadillo", "Fourleg"};
  std::printf ("segmentation %s on %s: against the human segmentations (mean of 3): 1 - Rand index, GCE, LCE;\n"
               "then the same with every point displaced by up to %.1f%% of the box diagonal\n",
               pool->describe ().c_str (), dir.c_str (), 100 * displace);
  std::printf ("\n%-10s %4s %6s %5s %7s %7s %7s %8s   %7s %7s   %7s %7s %7s %7s\n", "class", "id", "points", "parts", "1-RI", "GCE", "LCE", "ms",
               "1-RI'", "delta", "HD", "CD", "human", "h.CD");
  Score all, all_d;
  int models = 0;
  for (int c = 0; c < 11; ++c) {
    Score cls, cls_d;
    int class_n = 0;
    for (int id = classes[c]; id < classes[c] + 4; ++id) {
      Score s, sd;
      std::size_t nv = 0;
      if (!scoreModel (dir, id, pool, prm, 0.0, s, nv)) {
        std::printf ("  %d: not found\n", id);
        continue;
      }
      if (displace > 0) scoreModel (dir, id, pool, prm, displace, sd, nv);
      std::printf ("%-10s %4d %6zu %5zu %7.3f %7.3f %7.3f %8.0f   %7.3f %+7.3f   %7.3f %7.3f %7.3f %7.3f\n", names[c], id, s.points, s.parts, s.ri, s.gce,
                   s.lce, s.ms, sd.ri, sd.ri - s.ri, s.hd, s.cd, s.h_ri, s.h_cd);
      cls.ri += s.ri;
      cls.gce += s.gce;
      cls.lce += s.lce;
      cls.hd += s.hd;
      cls.cd += s.cd;
      cls.h_cd += s.h_cd;
      cls.rm += s.rm;
      cls.rf += s.rf;
      cls.h_ri += s.h_ri;
      cls.h_gce += s.h_gce;
      cls.h_lce += s.h_lce;
      cls.h_hd += s.h_hd;
      cls_d.ri += sd.ri;
      ++class_n;
    }
    if (!class_n) continue;
    std::printf ("%-10s mean %28.3f %7.3f %7.3f %8s   %7.3f %+7.3f   %7.3f %7.3f %7.3f %7.3f\n", names[c], cls.ri / class_n, cls.gce / class_n,
                 cls.lce / class_n, "", cls_d.ri / class_n, (cls_d.ri - cls.ri) / class_n, cls.hd / class_n, cls.cd / class_n, cls.h_ri / class_n,
                 cls.h_cd / class_n);
    all.ri += cls.ri;
    all.gce += cls.gce;
    all.lce += cls.lce;
    all.hd += cls.hd;
    all.cd += cls.cd;
    all.h_cd += cls.h_cd;
    all.rm += cls.rm;
    all.rf += cls.rf;
    all.h_ri += cls.h_ri;
    all.h_gce += cls.h_gce;
    all.h_lce += cls.h_lce;
    all.h_hd += cls.h_hd;
    all_d.ri += cls_d.ri;
    models += class_n;
  }
  if (models) {
    std::printf ("overall over %d models: 1 - RI %.3f, GCE %.3f, LCE %.3f; displaced: 1 - RI %.3f (%+.3f)\n"
                 "issue 10's targets: 1 - RI <= 0.15, displaced within +0.03\n",
                 models, all.ri / models, all.gce / models, all.lce / models, all_d.ri / models, (all_d.ri - all.ri) / models);
    std::printf ("Hamming distance %.3f (missing %.3f, false alarm %.3f); cut discrepancy %.3f; the human segmentations against each "
                 "other (the ceiling): 1 - RI %.3f, GCE %.3f, LCE %.3f, Hamming %.3f, cut discrepancy %.3f\n",
                 all.hd / models, all.rm / models, all.rf / models, all.cd / models, all.h_ri / models, all.h_gce / models, all.h_lce / models,
                 all.h_hd / models, all.h_cd / models);
  }
  return 0;
}
