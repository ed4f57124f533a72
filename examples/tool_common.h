/** \file tool_common.h
 *  \brief What the example tools share: file-name tests and loading a cloud's finite points. */
#pragma once

#include <cmath>
#include <cstring>
#include <string>
#include <vector>

#include <pcl/filters/filter.h>
#include <pcl/common/io.h>
#include <pcl/conversions.h>
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

namespace pcl_multigpu_examples {

inline bool
endsWith (const std::string& s, const char* ext)
{
  const std::size_t n = std::strlen (ext);
  return s.size () >= n && s.compare (s.size () - n, n, ext) == 0;
}

/** \brief The arguments that name a cloud file (.pcd or .ply), in order. */
inline std::vector<std::string>
cloudFiles (int argc, char** argv)
{
  std::vector<std::string> files;
  for (int i = 1; i < argc; ++i)
    if (endsWith (argv[i], ".pcd") || endsWith (argv[i], ".ply")) files.push_back (argv[i]);
  return files;
}

/** \brief The finite points of a .pcd or .ply file (null when it cannot be read), and, when `normals` is
 *  given, the normals the file holds for them (null when it has no normal_x / normal_y / normal_z fields).
 *  The file is read once. PLY range grids load flagged dense with NaN holes: the holes are dropped. */
inline pcl::PointCloud<pcl::PointXYZ>::Ptr
loadFinite (const std::string& f, pcl::PointCloud<pcl::Normal>::Ptr* normals = nullptr)
{
  pcl::PCLPointCloud2 blob;
  const int rc = endsWith (f, ".ply") ? pcl::io::loadPLYFile (f, blob) : pcl::io::loadPCDFile (f, blob);
  if (rc < 0) return nullptr;
  pcl::PointCloud<pcl::PointXYZ>::Ptr c (new pcl::PointCloud<pcl::PointXYZ>);
  pcl::fromPCLPointCloud2 (blob, *c);
  c->is_dense = false;
  pcl::Indices keep;
  pcl::removeNaNFromPointCloud (*c, *c, keep);
  if (normals) {
    normals->reset ();
    if (pcl::getFieldIndex (blob, "normal_x") >= 0 && pcl::getFieldIndex (blob, "normal_y") >= 0 && pcl::getFieldIndex (blob, "normal_z") >= 0) {
      pcl::PointCloud<pcl::Normal> all;
      pcl::fromPCLPointCloud2 (blob, all);
      normals->reset (new pcl::PointCloud<pcl::Normal>);
      for (const auto i : keep) (*normals)->push_back (all[static_cast<std::size_t> (i)]);
    }
  }
  return c;
}

} // namespace pcl_multigpu_examples
