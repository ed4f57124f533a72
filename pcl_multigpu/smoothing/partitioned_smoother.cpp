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
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/exact_sum.h"
#include "pcl_multigpu/smoothing/gabriel_search.h"

namespace pcl {
namespace multigpu {

void
PartitionedSmoother::build (const float* xyz, std::size_t stride, int k, float alpha)
{
  Communicator& comm = *index_.communicator ();
  const std::size_t n = index_.localSize ();
  const bool bad_args = k < 1 || k > 127 || !(alpha > 0.f && alpha <= 1.f);
  const bool bad_points = n > 0 && (!xyz || stride < 3 * sizeof (float) || stride % sizeof (float));
  if (comm.anyRank (bad_args))
    throw InvalidArgument ("pcl_multigpu: Gabriel Taubin smoothing needs 1 <= k <= 127 and the aspect ratio alpha in (0, 1] on every rank");
  if (comm.anyRank (bad_points)) throw InvalidArgument ("pcl_multigpu: PartitionedSmoother::build: a rank's points do not match its share of the index");
  timings_ = PartitionedSmoothTimings{};
  ghosts_.reset ();
  n_ = n;
  const std::uint64_t nv = index_.validSize ();
  const int kk = static_cast<int> (std::min<std::uint64_t> (static_cast<std::uint64_t> (k), nv ? nv - 1 : 0));

  // The rows: the kk + 1 nearest of each point (itself among them, or skipped below).
  double t0 = detail::nowMs ();
  PartitionedKnnResult rows;
  if (kk > 0) index_.selfKnn (kk + 1, rows);
  else {
    rows.n_queries = n;
    rows.k = 0;
    rows.counts.assign (n, 0);
  }
  timings_.search_ms = detail::nowMs () - t0;

  t0 = detail::nowMs ();
  const HostVector<float> local = detail::packedPoints (xyz, n, stride);
  ghosts_.reset (new GhostExchange (comm, n, rows.indices.data (), rows.indices.size ()));
  const std::size_t g = ghosts_->ghostCount (), nodes = n + g;
  if (nodes >= static_cast<std::size_t> (INT32_MAX))
    throw InvalidArgument ("pcl_multigpu: PartitionedSmoother: a rank's points and ghosts pass 2^31 - 1");
  start_.resize (3 * nodes);
  if (n) std::memcpy (start_.data (), local.data (), 3 * n * sizeof (float));
  ghosts_->exchange (local.data (), 3 * sizeof (float), start_.data () + 3 * n);
  valid_.resize (n);
  for (std::size_t i = 0; i < n; ++i) valid_[i] = finite3 (local[3 * i], local[3 * i + 1], local[3 * i + 2]);

  // The grid of one KnnIndex over all the points, for the passes' order of a row's entries and the centre.
  const double m = defaultPointsPerCell (k + 1, index_.devicePool ()->device (0).isCuda ());
  const GridParams gp = globalGridParams (start_.data (), n, 3 * sizeof (float), m, comm);
  for (int a = 0; a < 3; ++a) centre_[a] = nv ? 0.5f * (gp.bmin[a] + gp.bmax[a]) : 0.f;
  const GridView view = GridView::of (gp, nullptr, nullptr, nullptr, 0, nullptr, 0);
  const std::int64_t lo = static_cast<std::int64_t> (index_.localOffset ());
  const std::vector<std::int64_t>& ghost_ids = ghosts_->ghosts ();
  auto globalOf = [&] (std::int32_t node) {
    return static_cast<std::size_t> (node) < n ? lo + node : ghost_ids[static_cast<std::size_t> (node) - n];
  };
  std::vector<std::uint64_t> cell (nodes);
#pragma omp parallel for schedule(static)
  for (std::int64_t v = 0; v < static_cast<std::int64_t> (nodes); ++v) {
    const float* p = &start_[3 * static_cast<std::size_t> (v)];
    cell[static_cast<std::size_t> (v)] = finite3 (p[0], p[1], p[2]) ? view.pointKey (p[0], p[1], p[2]) : ~std::uint64_t (0);
  }

  // The elliptic Gabriel test of each own valid point (gabrielRowFrom's, on nodes), then the row sorted
  // as the grid sorts: by (cell key, global index).
  const int K = std::max (kk, 1);
  std::vector<std::int32_t> wide (n * static_cast<std::size_t> (K));
  std::vector<std::int32_t> counts (n, 0);
  std::vector<float> lens (n, 0.f);
  const float alpha2 = alpha * alpha;
#pragma omp parallel
  {
    std::vector<std::uint64_t> keys (static_cast<std::size_t> (K) + 1);
    std::vector<float> cx (static_cast<std::size_t> (K) + 1), cy (cx.size ()), cz (cx.size ());
    std::vector<std::int32_t> pos (cx.size ());
    const GabrielScratch s{keys.data (), cx.data (), cy.data (), cz.data (), pos.data ()};
#pragma omp for schedule(dynamic, 1024)
    for (std::int64_t qi = 0; qi < static_cast<std::int64_t> (n); ++qi) {
      const std::size_t q = static_cast<std::size_t> (qi);
      if (!valid_[q] || kk == 0) continue;
      const float* p = &local[3 * q];
      const std::int64_t* row = rows.row (q);
      int cand = 0;
      for (int e = 0; e < rows.counts[q] && cand < kk; ++e) {
        const std::int64_t id = row[e];
        if (id == lo + qi) continue;
        const std::int64_t node = ghosts_->node (id);
        const float* c = &start_[3 * static_cast<std::size_t> (node)];
        s.cx[cand] = c[0] - p[0];
        s.cy[cand] = c[1] - p[1];
        s.cz[cand] = c[2] - p[2];
        s.pos[cand] = static_cast<std::int32_t> (node);
        ++cand;
      }
      std::int32_t* out = &wide[q * static_cast<std::size_t> (K)];
      const int kept = gabrielSelect (s, cand, alpha2, out, lens[q]);
      std::sort (out, out + kept, [&] (std::int32_t a, std::int32_t b) {
        const std::uint64_t ca = cell[static_cast<std::size_t> (a)], cb = cell[static_cast<std::size_t> (b)];
        return ca != cb ? ca < cb : globalOf (a) < globalOf (b);
      });
      counts[q] = kept;
    }
  }
  offsets_.assign (n + 1, 0);
  for (std::size_t q = 0; q < n; ++q) offsets_[q + 1] = offsets_[q] + counts[q];
  nbr_.resize (static_cast<std::size_t> (offsets_[n]));
  ExactFloatSum sum;
  for (std::size_t q = 0; q < n; ++q) {
    std::copy (&wide[q * static_cast<std::size_t> (K)], &wide[q * static_cast<std::size_t> (K)] + counts[q], nbr_.begin () + offsets_[q]);
    if (counts[q]) sum.add (lens[q]);
  }
  comm.allreduceSum (sum.bins (), ExactFloatSum::kBins);
  edges_ = static_cast<std::uint64_t> (nbr_.size ());
  comm.allreduceSum (&edges_, 1);
  mean_edge_ = edges_ ? sum.value () / static_cast<double> (edges_) : 0.0;
  timings_.gabriel_ms = detail::nowMs () - t0;
  timings_.ghost_points = g;
  initialPositions ();
}

void
PartitionedSmoother::initialPositions ()
{
  const std::size_t nodes = start_.size () / 3;
  P_[0].resize (nodes);
  P_[1].resize (nodes);
#pragma omp parallel for schedule(static)
  for (std::int64_t v = 0; v < static_cast<std::int64_t> (nodes); ++v) {
    const float* p = &start_[3 * static_cast<std::size_t> (v)];
    P_[0][static_cast<std::size_t> (v)] = SmoothPoint{p[0] - centre_[0], p[1] - centre_[1], p[2] - centre_[2], 0.f};
  }
  P_[1] = P_[0];
  cur_ = 0;
}

void
PartitionedSmoother::reset ()
{
  if (ghosts_) initialPositions ();
}

void
PartitionedSmoother::smooth (int iterations, float lambda, float mu, double sigma, const SmoothProgress& progress)
{
  Communicator& comm = *index_.communicator ();
  const bool bad = iterations < 0 || !std::isfinite (lambda) || !std::isfinite (mu) || std::isnan (sigma) || sigma < 0.0;
  if (comm.anyRank (bad || !ghosts_))
    throw InvalidArgument ("pcl_multigpu: PartitionedSmoother::smooth needs build() first, iterations >= 0, finite lambda and mu, and sigma >= 0 "
                           "on every rank");
  const double s = sigma > 0.0 ? sigma : TaubinSmoother::kDefaultSigmaFactor * mean_edge_;
  const float inv_s2 = std::isinf (s) || !(s > 0.0) ? 0.f : static_cast<float> (1.0 / (s * s));
  const float neg_k = weightScale (inv_s2);
  timings_.smooth_ms = timings_.exchange_ms = 0.0;
  timings_.passes = 2 * static_cast<std::size_t> (iterations);
  const std::size_t n = n_;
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
        const SmoothPoint p = in[q];
        PassSums sums[4];
        const std::int64_t b = offsets_[q], e = offsets_[q + 1];
        for (std::int64_t c = b; c < e; ++c) addShare (sums[(c - b) & 3], p, in[nbr_[static_cast<std::size_t> (c)]], neg_k);
        out[q] = updated (p, combine (sums), scale);
      }
      timings_.smooth_ms += detail::nowMs () - t0;
      t0 = detail::nowMs ();
      ghosts_->exchange (out, sizeof (SmoothPoint), out + n);
      timings_.exchange_ms += detail::nowMs () - t0;
      timings_.bytes_per_pass = ghosts_->bytesSent ();
      cur_ = 1 - cur_;
    }
    if (progress && ((it + 1) % step == 0 || it + 1 == iterations)) progress (it + 1, iterations);
  }
  if (iterations == 0 && progress) progress (0, 0);
}

void
PartitionedSmoother::result (float* xyz, std::size_t stride) const
{
  if (!n_) return;
  if (!xyz || stride < 3 * sizeof (float) || stride % sizeof (float)) throw InvalidArgument ("pcl_multigpu: bad stride for result()");
  char* base = reinterpret_cast<char*> (xyz);
  const double c0 = centre_[0], c1 = centre_[1], c2 = centre_[2];
  const SmoothPoint* P = P_[cur_].data ();
#pragma omp parallel for schedule(static)
  for (std::int64_t qi = 0; qi < static_cast<std::int64_t> (n_); ++qi) {
    const std::size_t q = static_cast<std::size_t> (qi);
    if (!valid_[q]) continue;
    float* out = reinterpret_cast<float*> (base + q * stride);
    out[0] = static_cast<float> (c0 + P[q].x);
    out[1] = static_cast<float> (c1 + P[q].y);
    out[2] = static_cast<float> (c2 + P[q].z);
  }
}

void
PartitionedSmoother::graph (std::vector<std::int64_t>& offsets, std::vector<std::int64_t>& nbr) const
{
  offsets = offsets_;
  nbr.resize (nbr_.size ());
  const std::int64_t lo = static_cast<std::int64_t> (index_.localOffset ());
  for (std::size_t e = 0; e < nbr_.size (); ++e) {
    const std::size_t v = static_cast<std::size_t> (nbr_[e]);
    nbr[e] = v < n_ ? lo + static_cast<std::int64_t> (v) : ghosts_->ghosts ()[v - n_];
  }
}

} // namespace multigpu
} // namespace pcl
