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

#include "pcl_multigpu/normals/normal_kernel.h"

namespace pcl_multigpu_examples {

/** \brief Points and given normals (packed xyz each) of an xyz-normals text file or an ASCII PLY whose
 *  vertices start x y z nx ny nz; with `labels`, a seventh integer column where every line has one
 *  (building.ply's segment_index), else labels left empty. False when the file cannot be read or holds
 *  no such line. */
inline bool
readScanWithNormals (const std::string& path, std::vector<float>& pts, std::vector<float>& nrm, std::vector<int>* labels = nullptr)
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
  bool all_labelled = true;
  while (std::getline (in, line)) {
    std::istringstream ls (line);
    if (!(ls >> v[0] >> v[1] >> v[2] >> v[3] >> v[4] >> v[5])) continue;
    pts.insert (pts.end (), v, v + 3);
    nrm.insert (nrm.end (), v + 3, v + 6);
    int l = 0;
    if (labels && all_labelled && (ls >> l)) labels->push_back (l);
    else all_labelled = false;
  }
  if (labels && !all_labelled) labels->clear ();
  return !pts.empty ();
}

/** \brief The most an orientation constant over each labelled planar segment can agree in sign with
 *  the given normals truth (packed xyz): in each segment (label >= 0) the larger of the two groups into
 *  which the signs fall about the segment's principal axis (the leading eigenvector of the sum of n n^T:
 *  the smallest of its negation, by the normals' eigensolver), every unlabelled point (label < 0: clutter) counted as agreeing. A consistent
 *  orientation makes neighbours on a plane agree, so it cannot exceed this; where the given normals'
 *  signs are mixed inside a plane (building.ply), the bound is below 1. */
inline double
planarSignBound (const std::vector<float>& truth, const std::vector<int>& labels)
{
  const std::size_t n = labels.size ();
  if (!n) return 1.0;
  int top = -1;
  for (int l : labels) top = l > top ? l : top;
  // -sum n n^T a segment, as a00 a01 a02 a11 a12 a22.
  std::vector<double> m (6 * static_cast<std::size_t> (top + 1), 0.0);
  for (std::size_t i = 0; i < n; ++i)
    if (labels[i] >= 0) {
      double* M = &m[6 * static_cast<std::size_t> (labels[i])];
      const float* t = &truth[3 * i];
      M[0] -= double (t[0]) * t[0], M[1] -= double (t[0]) * t[1], M[2] -= double (t[0]) * t[2];
      M[3] -= double (t[1]) * t[1], M[4] -= double (t[1]) * t[2], M[5] -= double (t[2]) * t[2];
    }
  std::vector<double> axis (3 * static_cast<std::size_t> (top + 1));
  for (int l = 0; l <= top; ++l) {
    double lambda = 0, trace = 0;
    pcl::multigpu::smallestEigen (&m[6 * static_cast<std::size_t> (l)], lambda, &axis[3 * static_cast<std::size_t> (l)], trace);
  }
  std::vector<std::size_t> pos (static_cast<std::size_t> (top + 1), 0), all (static_cast<std::size_t> (top + 1), 0);
  std::size_t free_points = 0;
  for (std::size_t i = 0; i < n; ++i) {
    if (labels[i] < 0) {
      ++free_points;
      continue;
    }
    const double* x = &axis[3 * static_cast<std::size_t> (labels[i])];
    ++all[static_cast<std::size_t> (labels[i])];
    pos[static_cast<std::size_t> (labels[i])] += truth[3 * i] * x[0] + truth[3 * i + 1] * x[1] + truth[3 * i + 2] * x[2] > 0.0;
  }
  std::size_t best = free_points;
  for (std::size_t l = 0; l < pos.size (); ++l) best += pos[l] > all[l] - pos[l] ? pos[l] : all[l] - pos[l];
  return static_cast<double> (best) / static_cast<double> (n);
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
