#include "pcl_multigpu/grid/host_grid.h"

#include <parallel/algorithm>

#include <algorithm>
#include <cmath>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/runtime/error.h"

#ifdef _OPENMP
#include <omp.h>
#endif

namespace pcl {
namespace multigpu {

namespace {
inline const float*
pointAt (const char* base, std::size_t stride, std::size_t i)
{
  return reinterpret_cast<const float*> (base + i * stride);
}
} // namespace

void
HostGrid::build (const float* xyz, std::size_t n, std::size_t stride, int k_hint, double cell_size, int threads)
{
  if (stride < 12 || stride % 4) throw InvalidArgument ("pcl_multigpu: point stride must be a multiple of 4 bytes and at least 12");
  const char* base = reinterpret_cast<const char*> (xyz);
  float bmin[3], bmax[3];
  std::size_t n_valid = 0;
  detail::hostBoundingBox (base, n, stride, bmin, bmax, n_valid);
  const double m = defaultPointsPerCell (std::max (1, k_hint));
  GridParams p = makeGridParams (bmin, bmax, n_valid, m, cell_size);
  build (base, n, stride, p, cell_size <= 0.0, m, threads);
}

void
HostGrid::build (const char* xyz, std::size_t n, std::size_t stride, GridParams& params, bool refine, double target, int threads)
{
  threads_ = threads;
#ifdef _OPENMP
  if (threads_ <= 0) threads_ = omp_get_max_threads ();
#else
  threads_ = 1;
#endif
  buildOnce (xyz, n, stride, params);
  for (int pass = 0; refine && pass < 2 && !keys_.empty (); ++pass) {
    const double factor = refineFactor (params, keys_.size (), target);
    if (factor == 1.0) break;
    params = rescaleGrid (params, factor);
    buildOnce (xyz, n, stride, params);
  }
}

GridView
HostGrid::view () const
{
  return GridView::of (params_, points_.data (), keys_.data (), start_.data (), keys_.size (), dense_.data (), dense_.size ());
}


void
HostGrid::buildOnce (const char* xyz, std::size_t n, std::size_t stride, const GridParams& params)
{
  params_ = params;
  GridView g;
  g.p = params;
  g.inv_h = 1.f / params.h;
  std::vector<std::pair<std::uint64_t, std::uint32_t>> keyed (n);
#pragma omp parallel for schedule(static) num_threads(threads_)
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (n); ++i) {
    const float* p = pointAt (xyz, stride, static_cast<std::size_t> (i));
    const std::uint64_t key = finite3 (p[0], p[1], p[2]) ? g.pointKey (p[0], p[1], p[2]) : ~std::uint64_t (0);
    keyed[static_cast<std::size_t> (i)] = {key, static_cast<std::uint32_t> (i)};
  }
  __gnu_parallel::sort (keyed.begin (), keyed.end ());
  const std::size_t nv = params.n_valid;
  points_.resize (nv);
  where_.assign (n, kInvalid);
  invalid_.clear ();
  for (std::size_t j = nv; j < n; ++j) invalid_.push_back (keyed[j].second);
  std::sort (invalid_.begin (), invalid_.end ());
#pragma omp parallel for schedule(static) num_threads(threads_)
  for (std::int64_t j = 0; j < static_cast<std::int64_t> (nv); ++j) {
    const std::uint32_t i = keyed[static_cast<std::size_t> (j)].second;
    const float* p = pointAt (xyz, stride, i);
    points_[static_cast<std::size_t> (j)] = GridPoint{p[0], p[1], p[2], static_cast<std::int32_t> (i)};
    where_[i] = static_cast<std::uint32_t> (j);
  }
  keys_.clear ();
  start_.clear ();
  for (std::size_t j = 0; j < nv; ++j)
    if (j == 0 || keyed[j].first != keyed[j - 1].first) {
      keys_.push_back (keyed[j].first);
      start_.push_back (static_cast<std::uint32_t> (j));
    }
  start_.push_back (static_cast<std::uint32_t> (nv));
  dense_.clear ();
  if (nv && detail::useDenseTable (params)) {
    const std::uint64_t size = detail::denseTableSize (params);
    dense_.resize (size + 1);
    std::size_t c = 0;
    for (std::uint64_t m = 0; m <= size; ++m) {
      while (c < keys_.size () && keys_[c] < m) ++c;
      dense_[m] = start_[c];
    }
  }
}


} // namespace multigpu
} // namespace pcl
