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

namespace {

/** \brief The graph's rows and the points' coordinates renumbered in the order `visit`: point r of the
 *  renumbering is visit[r], rank its inverse, its row [off[r], off[r + 1]) of nb (neighbours renumbered,
 *  in the row's edge order), its coordinates pts[3 r, 3 r + 3). */
struct RenumberedGraph
{
  std::vector<std::int32_t> rank;
  std::vector<std::int64_t> off;
  std::vector<std::int32_t> nb;
  std::vector<float> pts;
};

/** \brief g and xyz renumbered in the order `visit` (RenumberedGraph). */
RenumberedGraph
renumber (const GeodesicGraph& g, const float* xyz, const std::vector<std::int32_t>& visit)
{
  const std::size_t n = g.n;
  RenumberedGraph r;
  permutedRowOffsets (g, visit, r.rank, r.off);
  r.nb.resize (static_cast<std::size_t> (r.off[n]));
  r.pts.resize (3 * n);
  detail::hostParallelChunks (n, 4096, [&] (std::size_t r0, std::size_t r1) {
    for (std::size_t i = r0; i < r1; ++i) {
      const std::size_t u = static_cast<std::size_t> (visit[i]);
      std::int64_t o = r.off[i];
      for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e)
        r.nb[static_cast<std::size_t> (o++)] = r.rank[static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)])];
      for (int c = 0; c < 3; ++c) r.pts[3 * i + c] = xyz[3 * u + c];
    }
  });
  return r;
}

/** \brief hood: the nearest rings of point i by hops (breadth first), i first, up to `want` points.
 *  member: a bit a point, all clear on entry and on return: a neighbour joins without a branch (written
 *  at the end, counted when new), where an open-addressed set's probes and their unpredictable outcomes
 *  were half of the fit's time. */
void
gatherHood (const RenumberedGraph& r, std::size_t i, std::size_t want, std::vector<std::uint64_t>& member, std::vector<std::int32_t>& hood)
{
  hood.resize (want + 1);
  hood[0] = static_cast<std::int32_t> (i);
  member[i >> 6] |= std::uint64_t (1) << (i & 63);
  std::size_t size = 1;
  for (std::size_t head = 0; head < size && size < want; ++head) {
    const std::size_t u = static_cast<std::size_t> (hood[head]);
    for (std::int64_t e = r.off[u]; e < r.off[u + 1] && size < want; ++e) {
      const std::uint32_t v = static_cast<std::uint32_t> (r.nb[static_cast<std::size_t> (e)]);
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
}

/** \brief The local frame of the neighbourhood of p: its coordinates relative to p, scaled to unit RMS
 *  (rms), and their principal axes (nrm the normal, e1 and e2 the tangents). False where rms is 0. */
bool
principalFrame (const std::vector<float>& pts, const double p[3], const std::vector<std::int32_t>& hood, double& rms, double nrm[3], double e1[3],
                double e2[3])
{
  CovarianceSums cs;
  rms = 0;
  for (std::int32_t v : hood) {
    const float* q = pts.data () + 3 * static_cast<std::size_t> (v);
    const double x = q[0] - p[0], y = q[1] - p[1], z = q[2] - p[2];
    cs.add (x, y, z);
    rms += x * x + y * y + z * z;
  }
  rms = std::sqrt (rms / static_cast<double> (hood.size ()));
  if (!(rms > 0)) return false;
  const double m = static_cast<double> (cs.n);
  const double mx = cs.sx / m, my = cs.sy / m, mz = cs.sz / m;
  const double cov[6] = {cs.sxx / m - mx * mx, cs.sxy / m - mx * my, cs.sxz / m - mx * mz,
                         cs.syy / m - my * my, cs.syz / m - my * mz, cs.szz / m - mz * mz};
  double lambda0, trace;
  smallestEigen (cov, lambda0, nrm, trace);
  detail::orthogonalComplement (nrm, e1, e2);
  return true;
}

/** \brief The Gaussian curvature at p of the jet z = a x^2 + b x y + c y^2 + d x + e y + f fitted by least
 *  squares over the neighbourhood in its principal frame (principalFrame), back in the cloud's units;
 *  0 where the system is singular. */
double
jetCurvature (const std::vector<float>& pts, const double p[3], const std::vector<std::int32_t>& hood, double rms, const double nrm[3],
              const double e1[3], const double e2[3])
{
  double A[6][6] = {}, r[6] = {}, sol[6];
  for (std::int32_t v : hood) {
    const float* q = pts.data () + 3 * static_cast<std::size_t> (v);
    const double w[3] = {(q[0] - p[0]) / rms, (q[1] - p[1]) / rms, (q[2] - p[2]) / rms};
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
  if (!detail::choleskySolve<6> (A, r, sol)) return 0.0;
  const double q = 1.0 + sol[3] * sol[3] + sol[4] * sol[4];
  return (4.0 * sol[0] * sol[2] - sol[1] * sol[1]) / (q * q) / (rms * rms);
}

/** \brief The jet's Gaussian curvature at renumbered point i over its neighbourhood hood (0 for fewer
 *  than 6 points or a degenerate one). */
double
hoodCurvature (const std::vector<float>& pts, std::size_t i, const std::vector<std::int32_t>& hood)
{
  if (hood.size () < 6) return 0.0;
  const double p[3] = {pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]};
  double rms, nrm[3], e1[3], e2[3];
  if (!principalFrame (pts, p, hood, rms, nrm, e1, e2)) return 0.0;
  return jetCurvature (pts, p, hood, rms, nrm, e1, e2);
}

} // namespace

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
  // Both loops through hostParallelChunks: called from a task of the deeper level, an `omp parallel` here
  // ran on one thread (the 712k-point part's refinement, 1.3 s of the 2M figure's 9.0 s on an H200, run
  // 24, was mostly these fits, serial).
  const RenumberedGraph r = renumber (g, xyz, visit);
  detail::hostParallelChunks (n, 256, [&] (std::size_t i0, std::size_t i1) {
    // The neighbourhood's members, and their membership as a bit a point (a thread's, kept between calls
    // and chunks, grown to n / 8 bytes, cleared after each neighbourhood from its members).
    thread_local std::vector<std::uint64_t> member;
    thread_local std::vector<std::int32_t> hood;
    if (member.size () < (n + 63) / 64) member.resize ((n + 63) / 64, 0);
    for (std::size_t i = i0; i < i1; ++i) { // the renumbered point; K's index is visit[i]
      if (r.off[i + 1] == r.off[i]) continue;
      gatherHood (r, i, want, member, hood);
      K[static_cast<std::size_t> (visit[i])] = hoodCurvature (r.pts, i, hood);
    }
  });
  return K;
}

namespace {

using CutTraits = boost::adjacency_list_traits<boost::vecS, boost::vecS, boost::directedS>;
using CutGraph = boost::adjacency_list<
    boost::vecS, boost::vecS, boost::directedS,
    boost::property<boost::vertex_color_t, boost::default_color_type,
                    boost::property<boost::vertex_distance_t, long, boost::property<boost::vertex_predecessor_t, CutTraits::edge_descriptor>>>,
    boost::property<boost::edge_capacity_t, double,
                    boost::property<boost::edge_residual_capacity_t, double, boost::property<boost::edge_reverse_t, CutTraits::edge_descriptor>>>>;

/** \brief K0: the median |K| of the finite curvatures (1 where that is 0); false where none is finite. */
bool
curvatureScale (const std::vector<double>& curvature, double& K0)
{
  std::vector<double> absK;
  for (double k : curvature)
    if (std::isfinite (k)) absK.push_back (std::abs (k));
  if (absK.empty ()) return false;
  std::nth_element (absK.begin (), absK.begin () + static_cast<std::ptrdiff_t> (absK.size () / 2), absK.end ());
  K0 = absK[absK.size () / 2] > 0 ? absK[absK.size () / 2] : 1.0;
  return true;
}

/** \brief The cut's capacity of edge (u, v): 1 / s^2, s growing with the concavity -(K_u + K_v) / 2 over
 *  K0 (a non-finite K counts 0). */
double
cutCapacity (const std::vector<double>& curvature, double K0, std::size_t u, std::size_t v)
{
  const double ku = std::isfinite (curvature[u]) ? curvature[u] : 0.0, kv = std::isfinite (curvature[v]) ? curvature[v] : 0.0;
  const double s = 1.0 + std::max (0.0, -0.5 * (ku + kv) / K0);
  return 1.0 / (s * s);
}

/** \brief The boundary of protrusion p: its points with a core neighbour, and those core points. */
std::vector<std::int32_t>
protrusionBoundary (const GeodesicGraph& g, const std::vector<std::int32_t>& labels, std::int32_t p)
{
  std::vector<std::int32_t> boundary;
  for (std::size_t u = 0; u < g.n; ++u) {
    if (labels[u] != p && labels[u] != 0) continue;
    for (std::int64_t e = g.offsets[u]; e < g.offsets[u + 1]; ++e) {
      const std::int32_t l = labels[static_cast<std::size_t> (g.nbr[static_cast<std::size_t> (e)])];
      if ((labels[u] == p && l == 0) || (labels[u] == 0 && l == p)) {
        boundary.push_back (static_cast<std::int32_t> (u));
        break;
      }
    }
  }
  return boundary;
}

/** \brief The band's flow graph over its free points (node[u]: u's vertex, -1 outside the band), the
 *  source m and the sink m + 1: an arc pair for every edge inside the band, from the source to a free
 *  point with a neighbour of the protrusion beyond the band, from one with a core neighbour beyond it to
 *  the sink. False where the band touches no such protrusion or core point (it spans the whole protrusion
 *  or core). */
bool
bandGraph (const GeodesicGraph& g, const std::vector<double>& curvature, double K0, const std::vector<std::int32_t>& labels, std::int32_t p,
           const std::vector<std::int32_t>& node, const std::vector<std::int32_t>& free_pts, CutGraph& G)
{
  const std::size_t m = free_pts.size ();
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
      const double c = cutCapacity (curvature, K0, u, v);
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
  return to_source && to_sink;
}

/** \brief The band's minimum cut: each free point labelled p on the source side, 0 on the sink side. */
void
cutBand (CutGraph& G, const std::vector<std::int32_t>& free_pts, std::int32_t p, std::vector<std::int32_t>& labels)
{
  const std::size_t m = free_pts.size ();
  boost::boykov_kolmogorov_max_flow (G, boost::vertex (m, G), boost::vertex (m + 1, G));
  auto colour = boost::get (boost::vertex_color, G);
  for (std::size_t a = 0; a < m; ++a)
    labels[static_cast<std::size_t> (free_pts[a])] =
        boost::get (colour, boost::vertex (a, G)) == boost::color_traits<boost::default_color_type>::black () ? p : 0;
}

} // namespace

void
refineProtrusionBoundaries (const GeodesicGraph& g, const std::vector<double>& curvature, std::vector<std::int32_t>& labels, double width)
{
  const std::size_t n = g.n;
  if (labels.size () != n || curvature.size () != n) return;
  if (!(width > 0.0)) width = 5.0 * meanEdgeLength (g);
  if (!(width > 0.0)) return;
  double K0 = 1.0;
  if (!curvatureScale (curvature, K0)) return;
  std::int32_t parts = 0;
  for (std::int32_t l : labels) parts = std::max (parts, l);

  GeodesicField f;
  for (std::int32_t p = 1; p <= parts; ++p) {
    const std::vector<std::int32_t> boundary = protrusionBoundary (g, labels, p);
    if (boundary.empty ()) continue;
    geodesicDistances (g, boundary.data (), boundary.size (), f, -1, width); // only the band is needed
    // Free points: this protrusion's or the core's, within the width of the boundary.
    std::vector<std::int32_t> node (n, -1), free_pts;
    for (std::size_t u = 0; u < n; ++u)
      if ((labels[u] == p || labels[u] == 0) && f.distance[u] < width) {
        node[u] = static_cast<std::int32_t> (free_pts.size ());
        free_pts.push_back (static_cast<std::int32_t> (u));
      }
    CutGraph G (free_pts.size () + 2);
    if (!bandGraph (g, curvature, K0, labels, p, node, free_pts, G)) continue; // the band spans the whole protrusion or core: leave it
    cutBand (G, free_pts, p, labels);
  }
}

} // namespace multigpu
} // namespace pcl
