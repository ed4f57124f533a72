// Step (iv) of the segmentation: the core, grown from the lowest point of the protrusion function over the
// shortest paths between the protrusions' representatives (coreRegion() in protrusion.h).
#include <algorithm>
#include <cmath>
#include <functional>
#include <queue>
#include <utility>
#include <vector>

#include "pcl_multigpu/segmentation/protrusion.h"

namespace pcl {
namespace multigpu {

std::vector<std::uint8_t>
coreRegion (const GeodesicGraph& g, const float* xyz, const std::vector<double>& value, const std::vector<std::int32_t>& reps, double fraction)
{
  const std::size_t n = g.n;
  std::vector<std::uint8_t> core (n, 0);
  if (!(fraction > 0.0)) return core;
  // The points on the paths between every pair of representatives (counted once).
  std::vector<std::uint8_t> on_path (n, 0);
  std::size_t path_points = 0;
  for (std::size_t a = 0; a < reps.size (); ++a)
    for (std::size_t b = a + 1; b < reps.size (); ++b) {
      double len = 0;
      for (std::int32_t v : shortestPathAStar (g, xyz, reps[a], reps[b], len))
        if (!on_path[static_cast<std::size_t> (v)]) {
          on_path[static_cast<std::size_t> (v)] = 1;
          ++path_points;
        }
    }
  std::int32_t seed = -1;
  for (std::size_t i = 0; i < n; ++i)
    if (std::isfinite (value[i]) && (seed < 0 || value[i] < value[static_cast<std::size_t> (seed)])) seed = static_cast<std::int32_t> (i);
  if (seed < 0) return core;
  const std::size_t goal = static_cast<std::size_t> (std::ceil (std::min (1.0, fraction) * static_cast<double> (path_points)));
  using Item = std::pair<double, std::int32_t>;
  std::priority_queue<Item, std::vector<Item>, std::greater<Item>> front;
  std::vector<std::uint8_t> queued (n, 0);
  front.emplace (value[static_cast<std::size_t> (seed)], seed);
  queued[static_cast<std::size_t> (seed)] = 1;
  std::size_t covered = 0;
  while (!front.empty () && covered < goal) {
    const std::int32_t u = front.top ().second;
    front.pop ();
    core[static_cast<std::size_t> (u)] = 1;
    covered += on_path[static_cast<std::size_t> (u)];
    for (std::int64_t e = g.offsets[static_cast<std::size_t> (u)]; e < g.offsets[static_cast<std::size_t> (u) + 1]; ++e) {
      const std::size_t v = static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]);
      if (queued[v] || !std::isfinite (value[v])) continue;
      queued[v] = 1;
      front.emplace (value[v], static_cast<std::int32_t> (v));
    }
  }
  return core;
}

} // namespace multigpu
} // namespace pcl
