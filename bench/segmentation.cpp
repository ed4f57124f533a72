// Segmentation benchmark: ProtrusionSegmentation on the Princeton Segmentation Benchmark subset in
// ../shared/data/psb (vertices as points, a vertex's label the majority of its faces'), scored by the
// Rand index against each of the three human segmentations (1 - RI, averaged), with the time per model.
//
//   segmentation [--data ../shared/data/psb] [--devices SPEC]
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <array>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <map>
#include <string>
#include <vector>

#include "bench_common.h"
#include "pcl/multigpu/protrusion_segmentation.h"

using namespace pcl::multigpu;

int
main (int argc, char** argv)
{
  const std::string dir = bench::arg (argc, argv, "--data", "../shared/data/psb") + "/";
  const std::string spec = bench::arg (argc, argv, "--devices", defaultDevicePool ()->describe ().rfind ("cuda", 0) == 0 ? "cuda:0" : "cpu");
  DevicePool::Ptr pool = DevicePool::create (spec);
  const int classes[11] = {1, 61, 81, 121, 161, 181, 201, 221, 241, 281, 381};
  const char* names[11] = {"Human", "Airplane", "Ant", "Octopus", "Teddy", "Hand", "Plier", "Fish", "Bird", "Armadillo", "Fourleg"};
  double total = 0;
  int models = 0;
  std::printf ("segmentation %s on %s: 1 - Rand index against the human segmentations (mean of 3)\n", pool->describe ().c_str (), dir.c_str ());
  for (int c = 0; c < 11; ++c) {
    double class_sum = 0;
    int class_n = 0;
    for (int id = classes[c]; id < classes[c] + 4; ++id) {
      std::ifstream in (dir + "off/" + std::to_string (id) + ".off");
      std::string head;
      std::size_t nv = 0, nf = 0, ne = 0;
      if (!(in >> head >> nv >> nf >> ne)) {
        std::printf ("  %d: not found\n", id);
        continue;
      }
      pcl::PointCloud<pcl::PointXYZ>::Ptr cloud (new pcl::PointCloud<pcl::PointXYZ>);
      cloud->resize (nv);
      for (std::size_t i = 0; i < nv; ++i) in >> (*cloud)[i].x >> (*cloud)[i].y >> (*cloud)[i].z;
      std::vector<std::array<int, 3>> faces (nf);
      for (std::size_t f = 0; f < nf; ++f) {
        int k;
        in >> k >> faces[f][0] >> faces[f][1] >> faces[f][2];
      }
      ProtrusionSegmentation<pcl::PointXYZ> seg;
      seg.setDevicePool (pool);
      seg.setInputCloud (cloud);
      std::vector<pcl::PointIndices> parts;
      const auto t0 = std::chrono::steady_clock::now ();
      seg.segment (parts);
      const double ms = std::chrono::duration<double, std::milli> (std::chrono::steady_clock::now () - t0).count ();
      double s = 0;
      int m = 0;
      for (int h = 0; h < 3; ++h) {
        std::ifstream sf (dir + "seg/" + std::to_string (id) + "_" + std::to_string (h) + ".seg");
        if (!sf) continue;
        std::vector<int> fl (nf);
        for (int& x : fl) sf >> x;
        std::vector<std::map<int, int>> votes (nv);
        for (std::size_t f = 0; f < nf; ++f)
          for (int v : faces[f]) ++votes[static_cast<std::size_t> (v)][fl[f]];
        std::vector<std::int32_t> truth (nv, -1);
        for (std::size_t i = 0; i < nv; ++i) {
          int best = 0;
          for (const auto& kv : votes[i])
            if (kv.second > best) {
              best = kv.second;
              truth[i] = kv.first;
            }
        }
        s += 1 - randIndex (seg.getLabels (), truth);
        ++m;
      }
      if (!m) continue;
      std::printf ("  %-9s %3d: %5zu points, %2zu parts, 1 - RI %.3f, %.0f ms\n", names[c], id, nv, parts.size (), s / m, ms);
      class_sum += s / m;
      ++class_n;
    }
    if (class_n) {
      std::printf ("  %-9s mean 1 - RI %.3f\n", names[c], class_sum / class_n);
      total += class_sum;
      models += class_n;
    }
  }
  if (models) std::printf ("overall mean 1 - RI %.3f over %d models (issue 10's target: <= 0.15)\n", total / models, models);
  return 0;
}
