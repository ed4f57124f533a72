/** \file tool_common.h
 *  \brief What the example tools share: file-name tests and loading a cloud's finite points. */
#pragma once

#include <cstring>
#include <string>
#include <vector>

#include <pcl/filters/filter.h>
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

/** \brief The finite points of a .pcd or .ply file (null when it cannot be read). PLY range grids load
 *  flagged dense with NaN holes: the flag is recomputed by dropping them. */
inline pcl::PointCloud<pcl::PointXYZ>::Ptr
loadFinite (const std::string& f)
{
  pcl::PointCloud<pcl::PointXYZ>::Ptr c (new pcl::PointCloud<pcl::PointXYZ>);
  const int rc = endsWith (f, ".ply") ? pcl::io::loadPLYFile (f, *c) : pcl::io::loadPCDFile (f, *c);
  if (rc < 0) return nullptr;
  c->is_dense = false;
  pcl::Indices keep;
  pcl::removeNaNFromPointCloud (*c, *c, keep);
  return c;
}

} // namespace pcl_multigpu_examples
