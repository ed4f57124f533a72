/** \file protrusion.h
 *  \brief The protrusion function of a point cloud (the paper's Section 6.2, step (i), Equation 10) and its
 *  salient points (step (ii)): the first two steps of protrusion-oriented segmentation, over the geodesic
 *  distances of geodesic_distance.h.
 *
 *  f_prot(p) = sum over the cloud of g(p, p') ~ sum_i g(p, p_i) area(R_i): the cloud is cut into geodesic
 *  regions R_i (the Voronoi cells of m representatives chosen by geodesic farthest-point sampling, from the
 *  point farthest from an arbitrary start), area(R_i) = sum over its points of pi r^2 with r the point's
 *  mean one-ring (graph neighbour) distance, and g(p, p_i) the geodesic distance (one single-source field
 *  per representative). Low on the core of an object, high at the tips of its protrusions. The result is
 *  normalised to [0, 1] by its range. Only the component of the graph holding the first valid point is
 *  covered; the other points get NaN. 2m shortest-path fields: on the devices of `search` when given (a
 *  GeodesicSearch over g: the same fields bit for bit, so the same result), else the host Dijkstra. */
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <vector>

#include "pcl_multigpu/geodesic/geodesic_distance.h"

namespace pcl {
namespace multigpu {

struct ProtrusionResult
{
  std::vector<double> value;                ///< normalised f_prot per point (NaN where unreachable)
  std::vector<std::int32_t> representatives; ///< the sampled p_i
  std::vector<std::int32_t> region;         ///< the region (index into representatives) of every point, -1: unreachable
  std::vector<double> area;                 ///< area(R_i)
  double relief = 0.0;                       ///< (max - min) / min of f_prot before normalising: ~0 on a sphere
};

/** \brief f_prot over the graph with m representatives (m >= 1; at most the number of reachable points). */
ProtrusionResult protrusionFunction (const GeodesicGraph& g, std::size_t m, const GeodesicSearch* search = nullptr);

/** \brief Points whose value is a maximum over their graph neighbours within `rings` edges and at least
 *  `threshold` (in the normalised [0, 1] scale), by decreasing value. */
std::vector<std::int32_t> salientPoints (const GeodesicGraph& g, const std::vector<double>& value, double threshold, int rings = 2);

/** \brief How groupSalientPoints() went: the landmarks' rows it computed, and whether their bounds
 *  decided the grouping (else every pair was computed). */
struct SalientGrouping
{
  std::size_t landmarks = 0;
  bool by_bounds = false;
};

/** \brief Step (iii): salient points closer (geodesically) than the mean pairwise geodesic distance of all
 *  salient points are one protrusion; each protrusion is represented by its highest-valued point. Greedy
 *  by decreasing value: a point joins the first representative within factor x that distance, else it
 *  becomes one (factor 1: the paper's rule). Returns the representatives by decreasing value. The
 *  distances on the devices of `search` when given, else by host searches stopped at their targets.
 *  With xyz (the graph's points, packed) and 64 salient points or more, the rule is first decided from
 *  bounds on the mean given by landmarks' rows, up to 55% of the salient points (the same
 *  representatives: each decision is the exact rule's, or the other pairs are computed after all, the
 *  landmarks' rows kept; see protrusion.cpp's groupByBounds()). */
std::vector<std::int32_t> groupSalientPoints (const GeodesicGraph& g, const std::vector<double>& value, const std::vector<std::int32_t>& salient,
                                              double factor = 1.0, const GeodesicSearch* search = nullptr, const float* xyz = nullptr,
                                              SalientGrouping* stats = nullptr);

/** \brief Step (iv): the core. The shortest graph paths between every pair of representatives are traced;
 *  a region is grown over the graph from the point of lowest value, always taking the neighbouring point
 *  of lowest value next, until it holds `fraction` of those paths' points. Returns 1 for the core's points.
 *  xyz: the graph's points (packed), for the A* paths. */
std::vector<std::uint8_t> coreRegion (const GeodesicGraph& g, const float* xyz, const std::vector<double>& value,
                                      const std::vector<std::int32_t>& representatives, double fraction);

/** \brief Which widening of a protrusion's geodesic bands marks the body (protrusionLabels()). */
enum class ProtrusionCut
{
  kFirstJump,   ///< the first: tight limbs (a tip that widens early, fingers into a palm, is cut there)
  kLargestJump, ///< the largest ratio (the default: on the PSB set 1 - RI 0.261, against 0.338 first, 0.250 last,
                ///< while the synthetic figure keeps a Rand index above 0.9, 0.918, where the last falls to 0.894)
  kLastJump     ///< the last before the cell's end (or the core): long limbs, junctions deep in the body
};

/** \brief Step (v): each protrusion cut where it meets the body. From each representative, geodesic bands
 *  of width 2 h (h: the mean graph edge) are grown outward over its Voronoi cell (the points nearer to it
 *  than to any other representative); along a protrusion their areas (sums of one-ring disks) stay about
 *  constant. A band whose area exceeds jump x the median of the bands before it marks the body; `rule`
 *  says which of them (the first, the largest, the last); the cut goes back to where that rise began (the
 *  first band of it above 1.25 x the median): the protrusion is the points of the cell before the cut.
 *  With a core (coreRegion()), only the bands before the first core point count and core points stay
 *  core. Labels: 0 the core, 1 + r protrusion r, -1 unreachable. */
std::vector<std::int32_t> protrusionLabels (const GeodesicGraph& g, const std::vector<std::int32_t>& representatives, double jump = 2.0,
                                            const std::vector<std::uint8_t>* core = nullptr,
                                            ProtrusionCut rule = ProtrusionCut::kLargestJump, const GeodesicSearch* search = nullptr);

/** \brief The parameters of the whole segmentation (segmentProtrusions()). */
struct ProtrusionParams
{
  std::size_t representatives = 60; ///< geodesic regions of the protrusion function (step i)
  double threshold = 0.1;           ///< salient points: at least this share of the function's range (step ii)
  int rings = 1;                    ///< ... and the maximum over this many graph rings
  double jump = 2.0;                ///< a band at least this much wider than the plateau marks the body (step v)
  ProtrusionCut rule = ProtrusionCut::kLargestJump;
  double core_fraction = 0.0;       ///< > 0: protrusions stop at the core of step (iv) grown over this share of the paths
  bool refine = true;               ///< move the boundaries by a minimum cut (boundary_cut.h)
  int levels = 1;                   ///< 2 or more: every part is segmented again (the paper's hierarchical extension)
  std::size_t min_part = 300;       ///< parts with fewer points are not segmented again
  /** \brief The levels below the first (levels > 1) cut a part again only where its bands widen by this
   *  much (their `jump`; 0: the first level's). A part is already a limb or a body cut off at a widening;
   *  inside it, the widenings of 1.5 the first level cuts at are mostly a limb's own shape (a knee, a
   *  wing's taper, a fish's body towards its head), which the human segmentations keep whole. On the PSB
   *  set (first level 1.5, with the merge step): 2.0 / 2.4 / 2.8 / 3.0 gave 1 - RI 0.153 / 0.147 / 0.146 /
   *  0.154 against 0.154 at 1.5 (bench/NOTES-segmentation.md). */
  double deeper_jump = 2.4;
  /** \brief The levels below the first group their salient points within this x their mean pairwise
   *  distance (their `group`; 0: the first level's). 0.8 with deeper_jump 2.4: PSB displaced by 1% 0.180 ->
   *  0.174 (0.7 / 0.9: 0.178 / 0.182), clean 0.147 -> 0.146. */
  double deeper_group = 0.8;
  int presmooth = 0;                ///< > 0: Taubin iterations on a copy of the points first (noisy scans)
  double group = 1.0;               ///< salient points within group x their mean pairwise distance are one (step iii)
  /** \brief Step (iii) decided from landmarks' bounds on the pairwise distances where they suffice (see
   *  groupSalientPoints()); false: every pair computed. The same representatives either way; the bounds
   *  took the first level's grouping of the 173k-point figure from 2.3-2.5 s to 0.33 s on 2 threads
   *  (bench/NOTES-segmentation.md). */
  bool salient_bounds = true;
  double min_relief = 0.4;          ///< no protrusions where the function's relief is below this (a blob: a sphere is ~0.23)
  /** \brief > 0: the merge step after the levels (mergeFlatBoundaries()): two adjacent parts are joined
   *  while neither side of their boundary widens to this many times its length within merge_reach
   *  boundary radii (no neck) and the boundary is not concave (mean Gaussian curvature above
   *  merge_curvature x the median |K|). 0: off. */
  double merge_widening = 1.0;
  double merge_curvature = -3.0;    ///< the merge step's concavity bound (a saddle ring where a limb meets the body is below it)
  double merge_reach = 2.0;         ///< how far (in boundary radii, its length / 2 pi) the merge step looks for a widening
  int merge_jet = 80;               ///< the merge step's jet-fit neighbourhood (larger than the cut's 30: steadier on noisy points)
  /** \brief The smallest part of the result (finalizeParts(), the last pass): a part of fewer points is
   *  joined to the neighbour it shares the longest boundary with. 0 (default): minPartPoints()'s rule,
   *  max (kMinPartFloor, ceil (min_part_fraction x the labelled points)); 1: no minimum (only the empty
   *  labels go). Not min_part, which is the smallest part the deeper levels segment again. */
  std::size_t min_part_points = 0;
  /** \brief The default minimum's share of the labelled points (min_part_points 0): 0.5%. A part is a
   *  limb or a limb's segment, a patch of the surface of several point spacings across; the cuts also
   *  leave slivers of a few points (a band's fringe, a bump's cap at a tip) that no one would call a part.
   *  The share scales with the cloud: the same piece of a shape at any sampling. */
  double min_part_fraction = 0.005;
};

/** \brief The floor of the default minimum part size: the graph's default k (20). A piece of fewer points
 *  than one point's neighbourhood has no interior, every point of it on its boundary: a fringe of a cut,
 *  not a piece of surface. */
constexpr std::size_t kMinPartFloor = 20;

/** \brief What segmentProtrusions() gives. */
struct ProtrusionSegments
{
  /// 0..P, every one used (finalizeParts()): 0 the core (or, with none, the largest part), 1..P the other
  /// parts in the order the steps made them; -1 unreachable (another component of the graph, NaN points)
  std::vector<std::int32_t> labels;
  std::vector<double> value;                 ///< the first level's normalised protrusion function
  std::vector<std::int32_t> representatives; ///< the tip of part p at p - 1 (P of them)
  double relief = 0.0;                       ///< the first level's ProtrusionResult::relief
  /// The first level's points lie along a line (within two mean graph edges of it: collinear input, a
  /// strip a point or two across): a curve, not a surface, so one part whatever its relief.
  bool along_a_line = false;
  /** \brief Milliseconds of the steps (the first level; `deeper`: all of the further levels). `renumber`:
   *  of them, the host searches' copy of the graph in breadth-first order (part of `function`). */
  struct Timings
  {
    double function = 0, salient = 0, core = 0, cut = 0, refine = 0, deeper = 0, renumber = 0, merge = 0;
  } ms;
};

/** \brief Progress of a segmentation (segmentProtrusions(); optional: none by default, and then nothing is
 *  done for it; the same labels with or without it): (step, done, total), each step begun with done == 0
 *  and ended with done == total, in this order: "protrusion function" (its whole shortest-path fields
 *  done, of the representatives asked for), "salient points", "core" (with core_fraction > 0), "cuts",
 *  "boundaries" (with refine), "deeper level" (with levels > 1: the parts segmented again, of those large
 *  enough), "merge" (with the merge step); the steps without a loop of their own give (0, 1) and (1, 1).
 *  One call at a time, done never decreasing within a step, on the caller's thread or on one of the
 *  steps' OpenMP threads. Must not throw. */
using SegmentationProgress = std::function<void (const char* step, std::size_t done, std::size_t total)>;

/** \brief The five steps (and, with levels > 1, the same again inside every part of at least min_part
 *  points: its own graph, protrusion function and cuts; a part's own core keeps the part's label, its
 *  protrusions get new ones). xyz: the graph's points (packed). The steps' independent fields, and the
 *  parts of the deeper level, run at once on the OpenMP threads. With a pool of CUDA devices and a graph
 *  of at least 100k points, half of the threads take their fields there (GeodesicSearch, on every level
 *  that large), the others on the host: the same labels either way, bit for bit. g symmetric
 *  (gabrielGraph()'s, as the merge step's partBoundaries() needs). Last, finalizeParts(): no part below
 *  minPartPoints (params, labelled points), labels 0..P each used, 0 the core (or the largest part). */
ProtrusionSegments segmentProtrusions (const GeodesicGraph& g, const float* xyz, const ProtrusionParams& params,
                                       const DevicePool::Ptr& pool = nullptr, const SegmentationProgress& progress = {});

/** \brief The subgraph on `points` (indices into g): point i of it is g's points[i], the edges those of g
 *  between two of them. */
GeodesicGraph inducedSubgraph (const GeodesicGraph& g, const std::vector<std::int32_t>& points);

/** \brief Two adjacent parts and their shared boundary (partBoundaries()). */
struct PartBoundary
{
  std::int32_t a = 0, b = 0;                ///< the labels, a < b
  std::size_t points_a = 0, points_b = 0;   ///< their sizes
  double area_a = 0, area_b = 0;            ///< their areas (one-ring disks)
  std::size_t boundary_points = 0;          ///< points of either with a neighbour in the other
  double curvature = 0;                     ///< mean Gaussian curvature of those points over the median |K|
  double curvature_scaled = 0;              ///< that mean curvature (unscaled) x the boundary's radius squared
  double perimeter = 0;                     ///< the boundary's length (the first band's area / its width, the mean of the sides)
  std::vector<double> bands_a, bands_b;     ///< cross-section length (band area / band width) at successive bands from the boundary, per side
  double widening = 0;                      ///< the larger side's longest cross-section within the reach over the perimeter
  double widening_small = 0;                ///< the same on the smaller side
};

/** \brief Every pair of adjacent parts (labels >= 0) with its boundary's measures, ascending by (a, b); bands
 *  of two mean edges, as far as reach_factor boundary radii (the boundary's length / 2 pi; at least two
 *  bands, at most `bands`). only >= 0: just the pairs of that part. g symmetric (gabrielGraph()'s, or an
 *  inducedSubgraph() of it). */
std::vector<PartBoundary> partBoundaries (const GeodesicGraph& g, const std::vector<double>& curvature, const std::vector<std::int32_t>& labels,
                                          double reach_factor = 1.0, int bands = 200, std::int32_t only = -1);

/** \brief The merge step (after the paper's five steps and the levels): the cuts of step (v) fall where a
 *  protrusion's bands widen, which on a big body without a neck (a fish's head end, a plier's handle cut
 *  again by the second level) splits what a human keeps whole, and the Rand index pays for every pair of
 *  points of two large pieces. So, while some pair of adjacent parts has a boundary that is no neck (on
 *  both sides, the cross-sections within params.merge_reach boundary radii stay below
 *  params.merge_widening x the boundary's length) and is not concave (its mean Gaussian curvature over the
 *  median |K| above params.merge_curvature), the pair of least widening is joined: into the lower label,
 *  the labels above it move down, the joined part's representative is dropped. On the PSB set (two levels,
 *  jump 1.5): 1 - RI 0.170 -> 0.154, displaced by 1% 0.206 -> 0.191 (bench/NOTES-segmentation.md).
 *  Deterministic (sequential, ties by the pairs' order). `curvature` from jetGaussianCurvature(); g
 *  symmetric (partBoundaries()). */
void mergeFlatBoundaries (const GeodesicGraph& g, const std::vector<double>& curvature, const ProtrusionParams& params,
                          std::vector<std::int32_t>& labels, std::vector<std::int32_t>& representatives);

/** \brief The default minimum part size for `labelled` labelled points (ProtrusionParams::min_part_points,
 *  or with 0 max (kMinPartFloor, ceil (min_part_fraction x labelled))). */
std::size_t minPartPoints (const ProtrusionParams& params, std::size_t labelled);

/** \brief The last pass of segmentProtrusions(), on the host (the same on every backend), deterministic:
 *  - while some part has fewer than min_points points and a neighbour, the smallest of them (ties: the
 *    smaller label) is joined to the neighbour it shares the longest boundary with (the most graph edges
 *    between the two; ties: the smaller label). A part with no neighbour (the whole labelled component
 *    one part) stays, whatever its size: nothing borders it to join, and a part of another component
 *    (which the steps leave at -1) would join points no path links;
 *  - then numbered 0..P, each label used: 0 the core (label 0, the points no protrusion took) if it is
 *    still a part, else (no core: it was empty, or smaller than min_points and joined to a neighbour) the
 *    largest part (ties: the smaller label); the others keep their order. -1 stays -1.
 *  representatives: one per label 1.. on entry (the tip of label l at l - 1), one per part 1..P on return
 *  (a joined part's is dropped, and that of a part that became part 0). g symmetric. */
void finalizeParts (const GeodesicGraph& g, std::size_t min_points, std::vector<std::int32_t>& labels,
                    std::vector<std::int32_t>& representatives);

/** \brief Rand index of two labellings of the same points (labels < 0 ignored): the share of point pairs
 *  on which they agree (same part in both, or different parts in both). */
double randIndex (const std::vector<std::int32_t>& a, const std::vector<std::int32_t>& b);

/** \brief Segmentation consistency errors of Martin et al. as the Princeton benchmark (Chen et al. 2009)
 *  scores them: with R(S, p) the part of S holding p and E(S1, S2, p) = |R(S1, p) \ R(S2, p)| / |R(S1, p)|,
 *  GCE = min(sum_p E(S1, S2, p), sum_p E(S2, S1, p)) / n and LCE = sum_p min(E(S1, S2, p), E(S2, S1, p)) / n.
 *  Both are 0 when one labelling refines the other. Points with a negative label in either are ignored. */
struct ConsistencyError
{
  double gce = 0.0;
  double lce = 0.0;
};
ConsistencyError consistencyError (const std::vector<std::int32_t>& a, const std::vector<std::int32_t>& b);

/** \brief The Hamming distance of Huang and Dom as the Princeton benchmark (Chen et al. 2009) scores it,
 *  with points in place of face areas: the directional distance D(S1 => S2) = sum over the parts R of S2
 *  of |R \ R'|, R' the part of S1 that overlaps R most. missing = D(truth => computed) / n (computed parts
 *  that span several of the truth's: boundaries missed), false_alarm = D(computed => truth) / n (truth's
 *  parts split: boundaries added), distance = their mean, symmetric. 0 when the two agree up to the
 *  labels' names. Points with a negative label in either are ignored. */
struct HammingDistance
{
  double missing = 0.0;
  double false_alarm = 0.0;
  double distance = 0.0;
};
HammingDistance hammingDistance (const std::vector<std::int32_t>& computed, const std::vector<std::int32_t>& truth);

/** \brief The cut discrepancy of Chen et al. 2009 with points in place of a mesh's cut edges. A point is
 *  on a labelling's cuts when one of its neighbours in g has another label (both >= 0); d(p, C) is the
 *  geodesic distance over g (its edge lengths) from p to the nearest point of the cuts C. As the
 *  benchmark's own evaluation code (SegEval) scores it, where its paper's text writes the sum of the two
 *  directions' means: the mean of d(p, C_b) over the points p of C_a and of d(p, C_a) over those of C_b,
 *  pooled, divided by avgRadius, the mean Euclidean distance of the labelled points (xyz, packed) to their
 *  centroid. 0 when the cuts are the same; also 0 when either labelling has no cut (the metric is
 *  undefined there). A cut point that no cut point of the other labelling reaches (another component of
 *  g) is left out. Points with a negative label in either are neither cut points nor counted. */
double cutDiscrepancy (const GeodesicGraph& g, const float* xyz, const std::vector<std::int32_t>& a, const std::vector<std::int32_t>& b);

} // namespace multigpu
} // namespace pcl
