/** \file scan_normals.h
 *  \brief Scans that carry their own normals (models/kitten.xyz, models/building.ply), for the tests and
 *  the benchmarks that score an orientation against them: reading them, and the share in sign. */
#pragma once

#include <cmath>
#include <cstddef>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

namespace pcl_multigpu_examples {

/** \brief Points and given normals (packed xyz each) of an xyz-normals text file or an ASCII PLY whose
 *  vertices start x y z nx ny nz. False when the file cannot be read or holds no such line. */
inline bool
readScanWithNormals (const std::string& path, std::vector<float>& pts, std::vector<float>& nrm)
{
  std::ifstream in (path);
  if (!in) return false;
  std::string line;
  std::getline (in, line);
  if (line.rfind ("ply", 0) == 0)
    while (std::getline (in, line) && line != "end_header") {}
  else
    in.seekg (0);
  float v[6];
  while (std::getline (in, line)) {
    std::istringstream ls (line);
    if (!(ls >> v[0] >> v[1] >> v[2] >> v[3] >> v[4] >> v[5])) continue;
    pts.insert (pts.end (), v, v + 3);
    nrm.insert (nrm.end (), v + 3, v + 6);
  }
  return !pts.empty ();
}

/** \brief Share of the finite normals n (packed xyz) that agree in sign with truth. */
inline double
signAgreement (const std::vector<float>& n, const std::vector<float>& truth)
{
  std::size_t ok = 0, total = 0;
  for (std::size_t i = 0; i < n.size () / 3; ++i) {
    if (!std::isfinite (n[3 * i])) continue;
    ++total;
    ok += n[3 * i] * truth[3 * i] + n[3 * i + 1] * truth[3 * i + 1] + n[3 * i + 2] * truth[3 * i + 2] > 0.f;
  }
  return total ? static_cast<double> (ok) / static_cast<double> (total) : 0.0;
}

} // namespace pcl_multigpu_examples
