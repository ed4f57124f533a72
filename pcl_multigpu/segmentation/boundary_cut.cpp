#include "pcl_multigpu/segmentation/boundary_cut.h"

// Boost.Graph's iterators trip GCC's -Wmaybe-uninitialized in its own headers (false positives).
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#include <boost/graph/adjacency_list.hpp>
#include <boost/graph/boykov_kolmogorov_max_flow.hpp>

#include <algorithm>
#include <cmath>
#include <limits>

#include "pcl_multigpu/normals/normal_kernel.h"
#include "pcl_multigpu/runtime/host_parallel.h"
#include "pcl_multigpu/runtime/small_linalg.h"

namespace pcl {
namespace multigpu {

std::vector<double>
jetGaussianCurvature (const GeodesicGraph& g, const float* xyz, int size, const std::vector<std::int32_t>* order)
{
  const std::size_t n = g.n;
  std::vector<double> K (n, std::numeric_limits<double>::quiet_NaN ());
  const std::size_t want = static_cast<std::size_t> (std::max (6, size));
  // The points renumbered in breadth-first order (each point's K is its own: the numbering changes no
  // value), with their rows and coordinates copied in that order: a thread's consecutive points then share
  // most of their neighbourhoods, and a neighbourhood's rows, coordinates and stamps lie near each other in
  // memory, where the cloud's own order may be random (scanners' point order, the built-in figure's
  // sampling) and every neighbour a cache miss. The rows keep their edge order, so each neighbourhood is
  // the same points in the same order, renamed.
  std::vector<std::int32_t> own;
  const std::vector<std::int32_t>& visit = order && order->size () == n ? *order : (own = breadthFirstOrder (g));
  std::vector<std::int32_t> rank;
  std::vector<std::int64_t> off;
  permutedRowOffsets (g, visit, rank, off);
  std::vector<std::int32_t> nb (static_cast<std::size_t> (off[n]));
  std::vector<float> pts (3 * n);
  // Both loops through hostParallelChunks: called from a task of the deeper level, an `omp parallel` here
  // ran on one thread (the 712k-point part's refinement, 1.3 s of the 2M figure's 9.0 s on an H200, run
  // 24, was mostly these fits, serial).
  detail::hostParallelChunks (n, 4096, [&] (std::size_t r0, std::size_t r1) {
    for (std::size_t r = r0; r < r1; ++r) {
      const std::size_t u = static_cast<std::size_t> (visit[r]);
      std::int64_t o = off[r];
      for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e)
        nb[static_cast<std::size_t> (o++)] = rank[static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)])];
      for (int c = 0; c < 3; ++c) pts[3 * r + c] = xyz[3 * u + c];
    }
  });
  detail::hostParallelChunks (n, 256, [&] (std::size_t i0, std::size_t i1) {
    // The neighbourhood's members, and their membership as a bit a point (a thread's, kept between calls
    // and chunks, grown to n / 8 bytes, cleared after each neighbourhood from its members): a neighbour
    // joins without a branch (written at the end, counted when new), where an open-addressed set's probes
    // and their unpredictable outcomes were half of the fit's time.
    thread_local std::vector<std::uint64_t> member;
    thread_local std::vector<std::int32_t> hood;
    if (member.size () < (n + 63) / 64) member.resize ((n + 63) / 64, 0);
    for (std::size_t i = i0; i < i1; ++i) { // the renumbered point; K's index is visit[i]
      double& Ki = K[static_cast<std::size_t> (visit[i])];
      if (off[i + 1] == off[i]) continue;
      // The nearest rings by hops (breadth first), up to `want` points.
      hood.resize (want + 1);
      hood[0] = static_cast<std::int32_t> (i);
      member[i >> 6] |= std::uint64_t (1) << (i & 63);
      std::size_t size = 1;
      for (std::size_t head = 0; head < size && size < want; ++head) {
        const std::size_t u = static_cast<std::size_t> (hood[head]);
        for (std::int64_t e = off[u]; e < off[u + 1] && size < want; ++e) {
          const std::uint32_t v = static_cast<std::uint32_t> (nb[static_cast<std::size_t> (e)]);
          std::uint64_t& word = member[v >> 6];
          const std::uint64_t bit = std::uint64_t (1) << (v & 63);
          const bool fresh = (word & bit) == 0;
          word |= bit;
          hood[size] = static_cast<std::int32_t> (v);
          size += fresh ? 1 : 0;
        }
      }
      hood.resize (size);
      for (std::int32_t v : hood) member[static_cast<std::size_t> (v) >> 6] &= ~(std::uint64_t (1) << (v & 63));
      if (hood.size () < 6) {
        Ki = 0.0;
        continue;
      }
      const double px = pts[3 * i], py = pts[3 * i + 1], pz = pts[3 * i + 2];
      // Principal axes of the neighbourhood (coordinates relative to the point, scaled to unit RMS).
      CovarianceSums cs;
      double rms = 0;
      for (std::int32_t v : hood) {
        const float* q = pts.data () + 3 * static_cast<std::size_t> (v);
        const double x = q[0] - px, y = q[1] - py, z = q[2] - pz;
        cs.add (x, y, z);
        rms += x * x + y * y + z * z;
      }
      rms = std::sqrt (rms / static_cast<double> (hood.size ()));
      if (!(rms > 0)) {
        Ki = 0.0;
        continue;
      }
      const double m = static_cast<double> (cs.n);
      const double mx = cs.sx / m, my = cs.sy / m, mz = cs.sz / m;
      const double cov[6] = {cs.sxx / m - mx * mx, cs.sxy / m - mx * my, cs.sxz / m - mx * mz,
                             cs.syy / m - my * my, cs.syz / m - my * mz, cs.szz / m - mz * mz};
      double lambda0, nrm[3], trace, e1[3], e2[3];
      smallestEigen (cov, lambda0, nrm, trace);
      detail::orthogonalComplement (nrm, e1, e2);
      // Least squares for (a, b, c, d, e, f) over the scaled local coordinates.
      double A[6][6] = {}, r[6] = {}, sol[6];
      for (std::int32_t v : hood) {
        const float* q = pts.data () + 3 * static_cast<std::size_t> (v);
        const double w[3] = {(q[0] - px) / rms, (q[1] - py) / rms, (q[2] - pz) / rms};
        const double x = detail::dot3 (w, e1), y = detail::dot3 (w, e2), z = detail::dot3 (w, nrm);
        const double phi[6] = {x * x, x * y, y * y, x, y, 1.0};
        for (int a = 0; a < 6; ++a) {
          r[a] += phi[a] * z;
          for (int b = a; b < 6; ++b) A[a][b] += phi[a] * phi[b];
        }
      }
      // The lower triangle from the upper: phi[a] phi[b] and phi[b] phi[a] are the same product, so the
      // same sums as accumulating both (bit for bit), in 21 of the 36 products a neighbour.
      for (int a = 1; a < 6; ++a)
        for (int b = 0; b < a; ++b) A[a][b] = A[b][a];
      if (!detail::choleskySolve<6> (A, r, sol)) {
        Ki = 0.0;
        continue;
      }
      const double q = 1.0 + sol[3] * sol[3] + sol[4] * sol[4];
      Ki = (4.0 * sol[0] * sol[2] - sol[1] * sol[1]) / (q * q) / (rms * rms); // back to the cloud's units
    }
  });
  return K;
}

void
refineProtrusionBoundaries (const GeodesicGraph& g, const std::vector<double>& curvature, std::vector<std::int32_t>& labels, double width)
{
  const std::size_t n = g.n;
  if (labels.size () != n || curvature.size () != n) return;
  if (!(width > 0.0)) width = 5.0 * meanEdgeLength (g);
  if (!(width > 0.0)) return;
  std::vector<double> absK;
  for (double k : curvature)
    if (std::isfinite (k)) absK.push_back (std::abs (k));
  if (absK.empty ()) return;
  std::nth_element (absK.begin (), absK.begin () + static_cast<std::ptrdiff_t> (absK.size () / 2), absK.end ());
  const double K0 = absK[absK.size () / 2] > 0 ? absK[absK.size () / 2] : 1.0;
  auto capacity = [&] (std::size_t u, std::size_t v) {
    const double ku = std::isfinite (curvature[u]) ? curvature[u] : 0.0, kv = std::isfinite (curvature[v]) ? curvature[v] : 0.0;
    const double s = 1.0 + std::max (0.0, -0.5 * (ku + kv) / K0);
    return 1.0 / (s * s);
  };
  std::int32_t parts = 0;
  for (std::int32_t l : labels) parts = std::max (parts, l);

  using Traits = boost::adjacency_list_traits<boost::vecS, boost::vecS, boost::directedS>;
  using Graph = boost::adjacency_list<
      boost::vecS, boost::vecS, boost::directedS,
      boost::property<boost::vertex_color_t, boost::default_color_type,
                      boost::property<boost::vertex_distance_t, long, boost::property<boost::vertex_predecessor_t, Traits::edge_descriptor>>>,
      boost::property<boost::edge_capacity_t, double,
                      boost::property<boost::edge_residual_capacity_t, double, boost::property<boost::edge_reverse_t, Traits::edge_descriptor>>>>;

  GeodesicField f;
  for (std::int32_t p = 1; p <= parts; ++p) {
    // The boundary: protrusion points with a core neighbour, and those core points.
    std::vector<std::int32_t> boundary;
    for (std::size_t u = 0; u < n; ++u) {
      if (labels[u] != p && labels[u] != 0) continue;
      for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e) {
        const std::int32_t l = labels[static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)])];
        if ((labels[u] == p && l == 0) || (labels[u] == 0 && l == p)) {
          boundary.push_back (static_cast<std::int32_t> (u));
          break;
        }
      }
    }
    if (boundary.empty ()) continue;
    geodesicDistances (g, boundary.data (), boundary.size (), f, -1, width); // only the band is needed
    // Free points: this protrusion's or the core's, within the width of the boundary.
    std::vector<std::int32_t> node (n, -1), free_pts;
    for (std::size_t u = 0; u < n; ++u)
      if ((labels[u] == p || labels[u] == 0) && f.distance[u] < width) {
        node[u] = static_cast<std::int32_t> (free_pts.size ());
        free_pts.push_back (static_cast<std::int32_t> (u));
      }
    const std::size_t m = free_pts.size ();
    Graph G (m + 2);
    const auto src = boost::vertex (m, G), snk = boost::vertex (m + 1, G);
    auto cap = boost::get (boost::edge_capacity, G);
    auto rev = boost::get (boost::edge_reverse, G);
    auto arc = [&] (std::size_t a, std::size_t b, double c_ab, double c_ba) {
      const auto e1 = boost::add_edge (boost::vertex (a, G), boost::vertex (b, G), G).first;
      const auto e2 = boost::add_edge (boost::vertex (b, G), boost::vertex (a, G), G).first;
      cap[e1] = c_ab;
      cap[e2] = c_ba;
      rev[e1] = e2;
      rev[e2] = e1;
    };
    bool to_source = false, to_sink = false;
    for (std::size_t a = 0; a < m; ++a) {
      const std::size_t u = static_cast<std::size_t> (free_pts[a]);
      for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e) {
        const std::size_t v = static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)]);
        const double c = capacity (u, v);
        if (node[v] >= 0) {
          if (u < v) arc (a, static_cast<std::size_t> (node[v]), c, c);
        } else if (labels[v] == p) { // the protrusion beyond the band: the source side
          arc (m, a, c, 0.0);
          to_source = true;
        } else if (labels[v] == 0) { // the core beyond the band: the sink side
          arc (a, m + 1, c, 0.0);
          to_sink = true;
        }
      }
    }
    if (!to_source || !to_sink) continue; // the band spans the whole protrusion or core: leave it
    boost::boykov_kolmogorov_max_flow (G, src, snk);
    auto colour = boost::get (boost::vertex_color, G);
    for (std::size_t a = 0; a < m; ++a)
      labels[static_cast<std::size_t> (free_pts[a])] =
          boost::get (colour, boost::vertex (a, G)) == boost::color_traits<boost::default_color_type>::black () ? p : 0;
  }
}

} // namespace multigpu
} // namespace pcl
