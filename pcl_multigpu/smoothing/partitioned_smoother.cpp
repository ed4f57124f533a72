#include "pcl_multigpu/smoothing/partitioned_smoother.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <string>
#include <utility>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/grid/partition.h"
#include "pcl_multigpu/normals/partitioned_normals.h"
#include "pcl_multigpu/runtime/comm_records.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/exact_sum.h"
#include "pcl_multigpu/smoothing/gabriel_search.h"

namespace pcl {
namespace multigpu {

void
PartitionedSmoother::build (const float* xyz, std::size_t stride, int k, float alpha)
{
  Communicator& comm = *index_.communicator ();
  const std::size_t n_in = index_.localSize ();
  const bool bad_args = k < 1 || k > 127 || !(alpha > 0.f && alpha <= 1.f);
  const bool bad_points = n_in > 0 && (!xyz || stride < 3 * sizeof (float) || stride % sizeof (float));
  if (comm.anyRank (bad_args))
    throw InvalidArgument ("pcl_multigpu: Gabriel Taubin smoothing needs 1 <= k <= 127 and the aspect ratio alpha in (0, 1] on every rank");
  if (comm.anyRank (bad_points)) throw InvalidArgument ("pcl_multigpu: PartitionedSmoother::build: a rank's points do not match its share of the index");
  timings_ = PartitionedSmoothTimings{};
  built_ = false;
  const std::uint64_t nv = index_.validSize ();
  const int kk = static_cast<int> (std::min<std::uint64_t> (static_cast<std::uint64_t> (k), nv ? nv - 1 : 0));

  // The rows: the kk + 1 nearest of each point (itself among them, or skipped below).
  double t0 = detail::nowMs ();
  PartitionedKnnResult rows;
  if (kk > 0) index_.selfKnn (kk + 1, rows);
  else {
    rows.n_queries = n_in;
    rows.k = 0;
    rows.counts.assign (n_in, 0);
  }
  timings_.search_ms = detail::nowMs () - t0;

  // The points with their rows to their partitions' ranks, their ghosts' coordinates and global indices.
  t0 = detail::nowMs ();
  const int K = rows.k;
  // The grid of one CPU KnnIndex over all the points (the passes are the CPU backend's, whatever the
  // index's devices): the passes' order of a row's entries, the centre, and the order the points are
  // placed in on their ranks (its cells': the passes' reads stay near in memory).
  const double m = defaultPointsPerCell (k + 1);
  GridParams gp;
  GridView view;
  share_valid_.resize (n_in);
  {
    const HostVector<float> local = detail::packedPoints (xyz, n_in, stride);
    gp = globalGridParams (local.data (), n_in, 3 * sizeof (float), m, comm);
    view = GridView::of (gp, nullptr, nullptr, nullptr, 0, nullptr, 0);
    std::vector<std::uint8_t> stay (n_in);
    std::vector<std::uint64_t> keys (n_in);
#pragma omp parallel for schedule(static)
    for (std::int64_t xi = 0; xi < static_cast<std::int64_t> (n_in); ++xi) {
      const std::size_t x = static_cast<std::size_t> (xi);
      const float* p = &local[3 * x];
      share_valid_[x] = finite3 (p[0], p[1], p[2]);
      stay[x] = !share_valid_[x];
      keys[x] = stay[x] ? ~std::uint64_t (0) : view.pointKey (p[0], p[1], p[2]);
    }
    moved_ = moveToPartitionRanks (index_, local.data (), 3, stay.data (), rows, K, "PartitionedSmoother", keys.data ());
  }
  HostVector<std::int64_t> ().swap (rows.indices); // the rows are in moved_ now
  const std::size_t n = moved_.n, g = moved_.gx->ghostCount (), nodes = n + g;
  if (comm.anyRank (nodes >= static_cast<std::size_t> (INT32_MAX)))
    throw InvalidArgument ("pcl_multigpu: PartitionedSmoother: a rank's points and ghosts pass 2^31 - 1");
  global_.resize (nodes);
  if (n) std::memcpy (global_.data (), moved_.orig.data (), n * sizeof (std::int64_t));
  moved_.gx->exchange (moved_.orig.data (), sizeof (std::int64_t), global_.data () + n);
  const float* pts = moved_.data.data ();

  for (int a = 0; a < 3; ++a) centre_[a] = nv ? 0.5f * (gp.bmin[a] + gp.bmax[a]) : 0.f;
  std::vector<std::uint64_t> cell (nodes);
#pragma omp parallel for schedule(static)
  for (std::int64_t v = 0; v < static_cast<std::int64_t> (nodes); ++v) {
    const float* p = pts + 3 * static_cast<std::size_t> (v);
    cell[static_cast<std::size_t> (v)] = finite3 (p[0], p[1], p[2]) ? view.pointKey (p[0], p[1], p[2]) : ~std::uint64_t (0);
  }

  // The elliptic Gabriel test of each valid point held here (gabrielRowFrom's, on nodes), then the row
  // sorted as the grid sorts: by (cell key, global index).
  const std::size_t W = static_cast<std::size_t> (std::max (kk, 1));
  std::vector<std::int32_t> wide (n * W);
  std::vector<std::int32_t> counts (n, 0);
  std::vector<float> lens (n, 0.f);
  const float alpha2 = alpha * alpha;
#pragma omp parallel
  {
    std::vector<std::uint64_t> keys (W + 1);
    std::vector<float> cx (W + 1), cy (W + 1), cz (W + 1);
    std::vector<std::int32_t> pos (W + 1);
    const GabrielScratch s{keys.data (), cx.data (), cy.data (), cz.data (), pos.data ()};
#pragma omp for schedule(dynamic, 1024)
    for (std::int64_t qi = 0; qi < static_cast<std::int64_t> (n); ++qi) {
      const std::size_t q = static_cast<std::size_t> (qi);
      const float* p = pts + 3 * q;
      if (kk == 0 || !finite3 (p[0], p[1], p[2])) continue;
      const std::int32_t* row = moved_.nbr.data () + q * static_cast<std::size_t> (K);
      int cand = 0;
      for (int e = 0; e < K && row[e] >= 0 && cand < kk; ++e) {
        const std::int32_t node = row[e];
        if (node == static_cast<std::int32_t> (q)) continue; // itself
        const float* c = pts + 3 * static_cast<std::size_t> (node);
        s.cx[cand] = c[0] - p[0];
        s.cy[cand] = c[1] - p[1];
        s.cz[cand] = c[2] - p[2];
        s.pos[cand] = node;
        ++cand;
      }
      std::int32_t* out = &wide[q * W];
      const int kept = gabrielSelect (s, cand, alpha2, out, lens[q]);
      std::sort (out, out + kept, [&] (std::int32_t a, std::int32_t b) {
        const std::size_t ia = static_cast<std::size_t> (a), ib = static_cast<std::size_t> (b);
        return cell[ia] != cell[ib] ? cell[ia] < cell[ib] : global_[ia] < global_[ib];
      });
      counts[q] = kept;
    }
  }
  HostVector<std::int32_t> ().swap (moved_.nbr);
  offsets_.assign (n + 1, 0);
  for (std::size_t q = 0; q < n; ++q) offsets_[q + 1] = offsets_[q] + counts[q];
  nbr_.resize (static_cast<std::size_t> (offsets_[n]));
  ExactFloatSum sum;
  for (std::size_t q = 0; q < n; ++q) {
    std::copy (&wide[q * W], &wide[q * W] + counts[q], nbr_.begin () + offsets_[q]);
    if (counts[q]) sum.add (lens[q]);
  }
  comm.allreduceSum (sum.bins (), ExactFloatSum::kBins);
  edges_ = static_cast<std::uint64_t> (nbr_.size ());
  comm.allreduceSum (&edges_, 1);
  mean_edge_ = edges_ ? sum.value () / static_cast<double> (edges_) : 0.0;
  timings_.gabriel_ms = detail::nowMs () - t0;
  timings_.held_points = n;
  timings_.ghost_points = g;
  built_ = true;
  initialPositions ();
}

void
PartitionedSmoother::initialPositions ()
{
  const std::size_t nodes = moved_.data.size () / 3;
  P_[0].resize (nodes);
  P_[1].resize (nodes);
#pragma omp parallel for schedule(static)
  for (std::int64_t v = 0; v < static_cast<std::int64_t> (nodes); ++v) {
    const float* p = &moved_.data[3 * static_cast<std::size_t> (v)];
    P_[0][static_cast<std::size_t> (v)] = SmoothPoint{p[0] - centre_[0], p[1] - centre_[1], p[2] - centre_[2], 0.f};
  }
  P_[1] = P_[0];
  cur_ = 0;
}

void
PartitionedSmoother::reset ()
{
  if (built_) initialPositions ();
}

void
PartitionedSmoother::smooth (int iterations, float lambda, float mu, double sigma, const SmoothProgress& progress)
{
  Communicator& comm = *index_.communicator ();
  const bool bad = iterations < 0 || !std::isfinite (lambda) || !std::isfinite (mu) || std::isnan (sigma) || sigma < 0.0;
  if (comm.anyRank (bad || !built_))
    throw InvalidArgument ("pcl_multigpu: PartitionedSmoother::smooth needs build() first, iterations >= 0, finite lambda and mu, and sigma >= 0 "
                           "on every rank");
  const double s = sigma > 0.0 ? sigma : TaubinSmoother::kDefaultSigmaFactor * mean_edge_;
  const float inv_s2 = std::isinf (s) || !(s > 0.0) ? 0.f : static_cast<float> (1.0 / (s * s));
  const float neg_k = weightScale (inv_s2);
  const double t_call = detail::nowMs ();
  timings_.smooth_ms = timings_.exchange_ms = 0.0;
  timings_.passes = 2 * static_cast<std::size_t> (iterations);
  const std::size_t n = moved_.n;
  const int step = std::max (1, iterations / 100);
  for (int it = 0; it < iterations; ++it) {
    for (int half = 0; half < 2; ++half) {
      const float scale = half ? mu : lambda;
      const SmoothPoint* in = P_[cur_].data ();
      SmoothPoint* out = P_[1 - cur_].data ();
      double t0 = detail::nowMs ();
#pragma omp parallel for schedule(static, 4096)
      for (std::int64_t qi = 0; qi < static_cast<std::int64_t> (n); ++qi) {
        const std::size_t q = static_cast<std::size_t> (qi);
        const std::int32_t* row = nbr_.data () + offsets_[q];
        out[q] = taubinUpdateOf (in[q], static_cast<int> (offsets_[q + 1] - offsets_[q]), [&] (int c) { return in[row[c]]; }, scale, neg_k);
      }
      timings_.smooth_ms += detail::nowMs () - t0;
      t0 = detail::nowMs ();
      moved_.gx->exchange (out, sizeof (SmoothPoint), out + n);
      timings_.exchange_ms += detail::nowMs () - t0;
      timings_.bytes_per_pass = moved_.gx->bytesSent ();
      cur_ = 1 - cur_;
    }
    if (progress && ((it + 1) % step == 0 || it + 1 == iterations)) progress (it + 1, iterations);
  }
  if (iterations == 0 && progress) progress (0, 0);
  timings_.wall_ms = detail::nowMs () - t_call;
}

void
PartitionedSmoother::result (float* xyz, std::size_t stride) const
{
  Communicator& comm = *index_.communicator ();
  const std::size_t n_in = index_.localSize ();
  const bool bad = n_in > 0 && (!xyz || stride < 3 * sizeof (float) || stride % sizeof (float));
  if (comm.anyRank (bad || !built_)) throw InvalidArgument ("pcl_multigpu: PartitionedSmoother::result needs build() first and a good array on every rank");
  std::vector<SmoothPoint> mine;
  backToShares (comm, moved_, P_[cur_].data (), mine);
  char* base = reinterpret_cast<char*> (xyz);
  const double c0 = centre_[0], c1 = centre_[1], c2 = centre_[2];
#pragma omp parallel for schedule(static)
  for (std::int64_t xi = 0; xi < static_cast<std::int64_t> (n_in); ++xi) {
    const std::size_t x = static_cast<std::size_t> (xi);
    if (!share_valid_[x]) continue; // an invalid point: left as it is
    const SmoothPoint& q = mine[x];
    float* out = reinterpret_cast<float*> (base + x * stride);
    out[0] = static_cast<float> (c0 + q.x);
    out[1] = static_cast<float> (c1 + q.y);
    out[2] = static_cast<float> (c2 + q.z);
  }
}

void
PartitionedSmoother::graph (std::vector<std::int64_t>& offsets, std::vector<std::int64_t>& nbr) const
{
  Communicator& comm = *index_.communicator ();
  if (comm.anyRank (!built_)) throw InvalidArgument ("pcl_multigpu: PartitionedSmoother::graph needs build() first");
  // Each held point's row (its count, then its global indices) back to its share, in the share's order.
  const std::size_t R = static_cast<std::size_t> (comm.size ());
  std::vector<std::vector<std::int64_t>> send (R);
  for (std::size_t r = 0, i = 0; r < R; ++r)
    for (std::size_t j = 0; j < moved_.from[r]; ++j, ++i) {
      const std::size_t q = moved_.placeOf (i);
      send[r].push_back (offsets_[q + 1] - offsets_[q]);
      for (std::int64_t e = offsets_[q]; e < offsets_[q + 1]; ++e) send[r].push_back (global_[static_cast<std::size_t> (nbr_[static_cast<std::size_t> (e)])]);
    }
  const std::vector<std::vector<std::int64_t>> back = allToAll (comm, send);
  send.clear ();
  std::vector<std::size_t> at (R, 0);
  offsets.assign (moved_.dest.size () + 1, 0);
  nbr.clear ();
  for (std::size_t x = 0; x < moved_.dest.size (); ++x) {
    const std::vector<std::int64_t>& from = back[static_cast<std::size_t> (moved_.dest[x])];
    std::size_t& a = at[static_cast<std::size_t> (moved_.dest[x])];
    const std::int64_t c = from[a++];
    nbr.insert (nbr.end (), from.begin () + static_cast<std::ptrdiff_t> (a), from.begin () + static_cast<std::ptrdiff_t> (a + static_cast<std::size_t> (c)));
    a += static_cast<std::size_t> (c);
    offsets[x + 1] = offsets[x] + c;
  }
}

} // namespace multigpu
} // namespace pcl
