#include "pcl_multigpu/smoothing/taubin_smoother.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <string>

#include <omp.h>

#include "pcl_multigpu/knn/knn_index_access.h"
#include "pcl_multigpu/smoothing/gabriel_rows.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/smoothing/smooth_backend.h"

namespace pcl {
namespace multigpu {

/** \brief One logical device's share. Its arrays are local (SmoothDevice::encode's LocalRows): its own
 *  points (the sorted positions own), then its halo, the other devices' points its rows name. */
struct TaubinSmoother::Part
{
  Range own;
  std::unique_ptr<detail::SmoothDevice> dev;
  DeviceBuffer<SmoothPoint> P[2];     ///< own + halo points, by pass parity
  DeviceBuffer<std::int64_t> offsets; ///< CSR from the Gabriel kernel, until encoded
  DeviceBuffer<std::int32_t> nbr;
  DeviceBuffer<RowHeader> hdr;        ///< the compressed lists the passes read (local positions)
  DeviceBuffer<std::int16_t> n16;
  DeviceBuffer<std::int32_t> n32;
  std::size_t edges = 0;
  std::vector<std::uint32_t> halo;       ///< the halo's sorted positions, ascending (host)
  DeviceBuffer<std::uint32_t> halo_dev;  ///< the same on the device (the encoder's and reset()'s)
  ExactFloatSum edge_sum; ///< the exact sum of the rows' lengths (merged over the devices: any split, the same)
  double pass_ms = 0.0, exchange_ms = 0.0;

  std::size_t local () const { return own.size () + halo.size (); }
  /** \brief The sorted position of local point j. */
  std::size_t global (std::size_t j) const { return j < own.size () ? own.begin + j : halo[j - own.size ()]; }

  /** \brief The Gabriel rows turned into what the passes read: the halo (none on one device), then the
   *  compressed lists in local positions; the CSR released. */
  void
  encodeRows (std::size_t devices, const Device& device)
  {
    edges = nbr.size ();
    if (edges >= (std::size_t (1) << 32))
      throw InvalidArgument ("pcl_multigpu: more than 2^32 Gabriel edges on one device; use more devices or a smaller k");
    if (devices > 1) dev->halo (nbr.data (), edges, own.begin, own.end, halo); // one device: no halo
    halo_dev.reserve (device, halo.size ());
    dev->copy (halo_dev.data (), halo.data (), halo.size () * sizeof (std::uint32_t));
    const detail::SmoothDevice::LocalRows places{halo_dev.data (), halo.size ()};
    dev->encode (offsets.data (), nbr.data (), own.begin, own.size (), hdr, n16, n32, &places);
    offsets.release ();
    nbr.release ();
  }
};

/** \brief The points device src sends to device dst after every pass: dst's halo points owned by src, a
 *  contiguous run of dst's halo (src owns a contiguous range of sorted positions), so they land at one
 *  place of dst's array. */
struct TaubinSmoother::Link
{
  std::size_t src = 0, dst = 0;
  std::size_t count = 0;
  std::size_t recv_at = 0;              ///< where the run starts in dst's local array
  bool direct = true;                   ///< gathered straight into dst's array; else staged through pinned memory
  std::vector<std::uint32_t> positions; ///< the points' local positions on src (host copy, for the plan)
  DeviceBuffer<std::uint32_t> send_idx; ///< on src
  DeviceBuffer<SmoothPoint> send_buf;   ///< on src, when !direct
  PinnedBuffer<SmoothPoint> staging[2]; ///< when !direct, by pass parity

  /** \brief The links the parts' halos ask for, in order of dst then src (the halo points and whether a
   *  link is staged counted into t). */
  static std::vector<std::unique_ptr<Link>>
  plan (const std::vector<std::unique_ptr<Part>>& parts, const DevicePool& pool, bool force_staged, SmoothTimings& t)
  {
    std::vector<std::unique_ptr<Link>> links;
    const std::size_t D = parts.size ();
    for (std::size_t dst = 0; dst < D; ++dst) {
      const std::vector<std::uint32_t>& h = parts[dst]->halo;
      for (std::size_t src = 0; src < D; ++src) {
        if (src == dst) continue;
        const Range& r = parts[src]->own;
        const auto b = std::lower_bound (h.begin (), h.end (), static_cast<std::uint32_t> (r.begin));
        const auto e = std::lower_bound (h.begin (), h.end (), static_cast<std::uint32_t> (r.end));
        if (b == e) continue;
        auto l = std::make_unique<Link> ();
        l->src = src;
        l->dst = dst;
        l->count = static_cast<std::size_t> (e - b);
        l->recv_at = parts[dst]->own.size () + static_cast<std::size_t> (b - h.begin ());
        l->positions.resize (l->count);
        for (std::size_t t = 0; t < l->count; ++t) l->positions[t] = static_cast<std::uint32_t> (b[static_cast<std::ptrdiff_t> (t)] - r.begin);
        l->direct = !force_staged && detail::smoothPeerCopy (pool, src, dst);
        t.halo_points += l->count;
        t.staged = t.staged || !l->direct;
        links.push_back (std::move (l));
      }
    }
    return links;
  }

  /** \brief Device d's end of the link, if it has one: the buffers allocated on it and the positions
   *  copied there (p: d's part). */
  void
  allocateOn (std::size_t d, const Device& device, Part& p)
  {
    if (src == d) {
      send_idx.reserve (device, count);
      p.dev->copy (send_idx.data (), positions.data (), count * sizeof (std::uint32_t));
      if (!direct) send_buf.reserve (device, count);
    }
    if (dst == d && !direct)
      for (auto& s : staging) s = PinnedBuffer<SmoothPoint> (count, device.isCuda ());
  }
};

namespace {

/** \brief build()'s arguments checked: k and alpha in range, a pool of one kind of device. */
void
checkSmoothBuild (const DevicePool& pool, int k, float alpha)
{
  if (k < 1 || k > 127) throw InvalidArgument ("pcl_multigpu: Gabriel Taubin smoothing needs 1 <= k <= 127, got " + std::to_string (k));
  if (!(alpha > 0.f && alpha <= 1.f))
    throw InvalidArgument ("pcl_multigpu: the elliptic Gabriel aspect ratio alpha must be in (0, 1], got " + std::to_string (alpha));
  bool cpu = false, cuda = false;
  for (std::size_t d = 0; d < pool.size (); ++d) (pool.device (d).isCuda () ? cuda : cpu) = true;
  if (cpu && cuda) throw InvalidArgument ("pcl_multigpu: smoothing needs a pool of CUDA devices or of CPU devices, not both");
}

} // namespace

TaubinSmoother::TaubinSmoother (DevicePool::Ptr pool) : pool_ (pool ? std::move (pool) : defaultDevicePool ()), index_ (pool_) {}

TaubinSmoother::~TaubinSmoother ()
{
  // Device memory is freed by its owner's thread, before the pool can go away.
  if (!pool_) return;
  try {
    pool_->run ([&] (std::size_t d) {
      for (auto& l : links_)
        if (l->src == d) {
          l->send_idx.release ();
          l->send_buf.release ();
        }
      if (d < parts_.size ()) parts_[d].reset ();
    });
  } catch (...) {
  }
}

void
TaubinSmoother::setDevicePool (DevicePool::Ptr pool)
{
  links_.clear ();
  parts_.clear ();
  pool_ = pool ? std::move (pool) : defaultDevicePool ();
  index_.setDevicePool (pool_);
  n_ = nv_ = edges_ = 0;
}

void
TaubinSmoother::build (const float* xyz, std::size_t n, std::size_t stride, int k, float alpha)
{
  checkSmoothBuild (*pool_, k, alpha);
  links_.clear ();
  parts_.clear ();
  order_.clear ();
  timings_ = SmoothTimings{};
  double t0 = detail::nowMs ();
  index_.build (xyz, n, stride, k + 1);
  timings_.index_ms = detail::nowMs () - t0;
  n_ = n;
  nv_ = index_.validSize ();
  const GridParams& gp = index_.gridParams ();
  for (int a = 0; a < 3; ++a) centre_[a] = nv_ ? 0.5f * (gp.bmin[a] + gp.bmax[a]) : 0.f;
  const std::size_t D = pool_->size ();
  const std::vector<Range> ranges = pool_->split (nv_);
  parts_.resize (D);
  for (auto& p : parts_) p = std::make_unique<Part> ();
  const int kk = static_cast<int> (std::min<std::size_t> (static_cast<std::size_t> (k), nv_ ? nv_ - 1 : 0));

  // Neighbourhoods of each device's own range, on that device.
  t0 = detail::nowMs ();
  pool_->run ([&] (std::size_t d) {
    Part& p = *parts_[d];
    p.own = ranges[d];
    p.dev = pool_->device (d).isCuda () ? detail::makeCudaSmoothDevice (*pool_, d, row_layout_, arithmetic_) : detail::makeCpuSmoothDevice (*pool_, d);
    detail::DeviceGrid& g = detail::KnnIndexAccess::grid (index_, d);
    p.edge_sum = detail::gabrielRows (g, p.own.begin, p.own.end, kk, alpha, index_.memoryBudget (d), gabriel_kernel_, p.offsets, p.nbr);
  });
  timings_.gabriel_ms = detail::nowMs () - t0;

  // Halo lists and the rows in local positions, the local arrays, then the links.
  t0 = detail::nowMs ();
  pool_->run ([&] (std::size_t d) {
    Part& p = *parts_[d];
    p.encodeRows (D, pool_->device (d));
    p.P[0].reserve (pool_->device (d), p.local ());
    p.P[1].reserve (pool_->device (d), p.local ());
    exportLocal (d);
  });
  edges_ = wide_edges_ = 0;
  ExactFloatSum sum;
  for (auto& p : parts_) {
    edges_ += p->edges;
    wide_edges_ += p->n32.size ();
    sum.merge (p->edge_sum);
  }
  mean_edge_ = edges_ ? sum.value () / static_cast<double> (edges_) : 0.0;
  links_ = Link::plan (parts_, *pool_, force_staged_, timings_);
  pool_->run ([&] (std::size_t d) {
    Part& p = *parts_[d];
    for (auto& l : links_) l->allocateOn (d, pool_->device (d), p);
    p.dev->sync ();
  });
  for (auto& l : links_) std::vector<std::uint32_t> ().swap (l->positions);
  timings_.plan_ms = detail::nowMs () - t0;
  cur_ = 0;
  pending_ = -1;
}

void
TaubinSmoother::exportLocal (std::size_t d)
{
  Part& p = *parts_[d];
  if (p.local ())
    detail::exportPoints (detail::KnnIndexAccess::grid (index_, d), centre_, p.own.begin, p.own.end, p.halo_dev.data (), p.halo.size (),
                          p.P[0].data ());
}

void
TaubinSmoother::reset ()
{
  if (!nv_) return;
  pool_->run ([&] (std::size_t d) { exportLocal (d); });
  cur_ = 0;
  pending_ = -1;
}

void
TaubinSmoother::passes (int first, int count, float lambda, float mu, float inv_s2)
{
  if (links_.empty ()) {
    // No exchange: every device runs its passes back to back.
    pool_->run ([&] (std::size_t d) {
      Part& p = *parts_[d];
      int c = cur_;
      p.dev->mark (1);
      for (int t = first; t < first + count; ++t) {
        p.dev->pass (p.P[c].data (), p.P[1 - c].data (), 0, p.own.size (), p.hdr.data (), p.n16.data (), p.n32.data (), (t % 2) ? mu : lambda,
                     inv_s2);
        c = 1 - c;
      }
      p.dev->mark (2);
      p.dev->sync ();
      p.pass_ms += p.dev->elapsed (1, 2);
    });
    if (count % 2) cur_ = 1 - cur_;
    return;
  }
  // A pass reads buffer cur_ (own points and halo) and writes its own points into the other; the points
  // other devices need are gathered from there straight into their halo runs of that same buffer, which
  // no pass reads until the next one (or, staged, into pinned memory that the receiver copies in before
  // its next pass). The pool's run() is the barrier between passes.
  for (int t = first; t < first + count; ++t) {
    const int par = t % 2;
    pool_->run ([&] (std::size_t d) {
      Part& p = *parts_[d];
      SmoothPoint* in = p.P[cur_].data ();
      SmoothPoint* out = p.P[1 - cur_].data ();
      p.dev->mark (0);
      if (pending_ >= 0)
        for (auto& l : links_)
          if (l->dst == d && !l->direct) p.dev->copy (in + l->recv_at, l->staging[pending_].data (), l->count * sizeof (SmoothPoint));
      p.dev->mark (1);
      p.dev->pass (in, out, 0, p.own.size (), p.hdr.data (), p.n16.data (), p.n32.data (), par ? mu : lambda, inv_s2);
      p.dev->mark (2);
      for (auto& l : links_) {
        if (l->src != d) continue;
        if (l->direct) {
          p.dev->gather (out, l->send_idx.data (), l->count, parts_[l->dst]->P[1 - cur_].data () + l->recv_at);
        } else {
          p.dev->gather (out, l->send_idx.data (), l->count, l->send_buf.data ());
          p.dev->copy (l->staging[par].data (), l->send_buf.data (), l->count * sizeof (SmoothPoint));
        }
      }
      p.dev->mark (3);
      p.dev->sync ();
      p.exchange_ms += p.dev->elapsed (0, 1) + p.dev->elapsed (2, 3);
      p.pass_ms += p.dev->elapsed (1, 2);
    });
    cur_ = 1 - cur_;
    pending_ = par;
  }
}

void
TaubinSmoother::smooth (int iterations, float lambda, float mu, double sigma, const SmoothProgress& progress)
{
  if (iterations < 0) throw InvalidArgument ("pcl_multigpu: the number of smoothing iterations must be >= 0");
  if (!std::isfinite (lambda) || !std::isfinite (mu)) throw InvalidArgument ("pcl_multigpu: lambda and mu must be finite");
  if (std::isnan (sigma) || sigma < 0.0) throw InvalidArgument ("pcl_multigpu: sigma must be >= 0 (0: the mean edge length, inf: uniform weights)");
  const double t0 = detail::nowMs ();
  const double s = sigma > 0.0 ? sigma : kDefaultSigmaFactor * mean_edge_;
  const float inv_s2 = std::isinf (s) || !(s > 0.0) ? 0.f : static_cast<float> (1.0 / (s * s));
  for (auto& p : parts_) p->pass_ms = p->exchange_ms = 0.0;
  const int step = std::max (1, iterations / 100);
  for (int done = 0; done < iterations && nv_ > 0;) {
    const int now = std::min (step, iterations - done);
    passes (2 * done, 2 * now, lambda, mu, inv_s2);
    done += now;
    if (progress) progress (done, iterations);
  }
  if (iterations == 0 && progress) progress (0, 0);
  timings_.passes = 2 * static_cast<std::size_t> (iterations);
  timings_.smooth_ms = timings_.exchange_ms = 0.0;
  for (auto& p : parts_) {
    timings_.smooth_ms = std::max (timings_.smooth_ms, p->pass_ms);
    timings_.exchange_ms = std::max (timings_.exchange_ms, p->exchange_ms);
  }
  timings_.wall_ms = detail::nowMs () - t0;
}

void
TaubinSmoother::result (float* xyz, std::size_t stride) const
{
  if (!nv_) return;
  if (stride < 3 * sizeof (float) || stride % sizeof (float)) throw InvalidArgument ("pcl_multigpu: bad stride for result()");
  char* base = reinterpret_cast<char*> (xyz);
  const double c0 = centre_[0], c1 = centre_[1], c2 = centre_[2];
  auto store = [&] (const SmoothPoint& q, std::size_t i) {
    float* out = reinterpret_cast<float*> (base + i * stride);
    out[0] = static_cast<float> (c0 + q.x);
    out[1] = static_cast<float> (c1 + q.y);
    out[2] = static_cast<float> (c2 + q.z);
  };
  // m points from device memory src through two pinned buffers of 64 MB, a chunk's copy overlapping the
  // use (consume (chunk, first point, count)) of the one before; on the device's own worker.
  auto drain = [&] (const Part& p, const SmoothPoint* src, std::size_t m, auto consume) {
    const std::size_t C = std::min<std::size_t> (m, std::size_t (1) << 22);
    PinnedBuffer<SmoothPoint> buf[2] = {PinnedBuffer<SmoothPoint> (C, true), PinnedBuffer<SmoothPoint> (C, true)};
    auto fetch = [&] (std::size_t at) { p.dev->copy (buf[(at / C) & 1].data (), src + at, std::min (C, m - at) * sizeof (SmoothPoint)); };
    fetch (0);
    for (std::size_t at = 0; at < m; at += C) {
      p.dev->sync (); // chunk `at` has landed; the other buffer's use is done
      if (at + C < m) fetch (at + C);
      consume (buf[(at / C) & 1].data (), at, std::min (C, m - at));
    }
  };
  if (pool_->size () == 1) {
    // One device: the points put back in input order there (a gather through the grid's positions, the
    // invalid points' entries NaN: w != 0), then written in order (the scatter through order_ into the
    // caller's array, random writes, was most of the download: bench/HISTORY.md, smoothing).
    // The other pass buffer holds them when it has room for every input point (it is scratch between
    // passes on one device), else a buffer of n points. On the device's own worker (its stream and its
    // current device, as every other call: the caller's thread may have another GPU current).
    pool_->run ([&] (std::size_t) {
      Part& p = *parts_[0];
      DeviceBuffer<SmoothPoint> own;
      DeviceBuffer<SmoothPoint>& q = p.P[1 - cur_].size () >= n_ ? p.P[1 - cur_] : own;
      if (&q == &own) own.reserve (pool_->device (0), n_);
      p.dev->unpermute (p.P[cur_].data (), detail::KnnIndexAccess::grid (index_, 0).positions (), n_, q.data ());
      const int threads = std::max (1, pool_->device (0).isCuda () ? omp_get_max_threads () : pool_->cpuThreads (0));
      auto write = [&] (const SmoothPoint* src, std::size_t i0, std::size_t count) {
#pragma omp parallel for schedule(static) num_threads(threads)
        for (std::int64_t t = 0; t < static_cast<std::int64_t> (count); ++t)
          if (src[t].w == 0.f) store (src[t], i0 + static_cast<std::size_t> (t));
      };
      if (pool_->device (0).isCuda ()) {
        drain (p, q.data (), n_, write);
      } else {
        p.dev->sync ();
        write (q.data (), 0, n_);
      }
    });
    return;
  }
  // Several devices: each device's range by chunks (a whole staging vector, zeroed and then copied into
  // pageable memory, was measured slower: bench/HISTORY.md), scattered through the sorted order; a CPU
  // device's range scattered in place, by its own threads. The devices' workers scatter at once: the
  // host's threads shared out among them.
  const std::vector<std::uint32_t>& order = sortedOrder ();
  const int host_threads = std::max (1, omp_get_max_threads () / static_cast<int> (std::max<std::size_t> (1, pool_->size ())));
  auto scatter = [&] (const SmoothPoint* src, std::size_t j0, std::size_t count, int threads) {
#pragma omp parallel for schedule(static) num_threads(threads)
    for (std::int64_t t = 0; t < static_cast<std::int64_t> (count); ++t)
      store (src[t], static_cast<std::size_t> (order[j0 + static_cast<std::size_t> (t)]));
  };
  pool_->run ([&] (std::size_t d) {
    const Part& p = *parts_[d];
    const std::size_t m = p.own.size ();
    if (!m) return;
    const SmoothPoint* P = p.P[cur_].data (); // the own points come first
    if (!pool_->device (d).isCuda ()) {
      scatter (P, p.own.begin, m, std::max (1, pool_->cpuThreads (d)));
      return;
    }
    drain (p, P, m, [&] (const SmoothPoint* chunk, std::size_t at, std::size_t count) { scatter (chunk, p.own.begin + at, count, host_threads); });
  });
}

const std::vector<std::uint32_t>&
TaubinSmoother::sortedOrder () const
{
  if (order_.size () != nv_) {
    order_.resize (nv_);
    if (nv_) pool_->run ([&] (std::size_t d) {
      if (d == 0) detail::KnnIndexAccess::grid (index_, 0).sortedIndices (order_.data ());
    });
  }
  return order_;
}

void
TaubinSmoother::graph (std::vector<std::int64_t>& offsets, std::vector<std::int32_t>& nbr) const
{
  const std::vector<std::uint32_t>& order = sortedOrder ();
  offsets.assign (n_ + 1, 0);
  nbr.clear ();
  if (!nv_) return;
  // Every device's lists to the host; the rows' sizes give the offsets (in input order), then each row is
  // decoded straight into its place, renumbered (rows in parallel).
  struct Lists
  {
    std::vector<RowHeader> hdr;
    std::vector<std::int16_t> n16;
    std::vector<std::int32_t> n32;
  };
  std::vector<Lists> lists (parts_.size ());
  pool_->run ([&] (std::size_t d) {
    const Part& p = *parts_[d];
    if (!p.own.size ()) return;
    Lists& l = lists[d];
    l.hdr.resize (p.own.size ());
    l.n16.resize (p.n16.size ());
    l.n32.resize (p.n32.size ());
    p.dev->copy (l.hdr.data (), p.hdr.data (), l.hdr.size () * sizeof (RowHeader));
    p.dev->copy (l.n16.data (), p.n16.data (), l.n16.size () * sizeof (std::int16_t));
    p.dev->copy (l.n32.data (), p.n32.data (), l.n32.size () * sizeof (std::int32_t));
    p.dev->sync ();
  });
  for (std::size_t d = 0; d < parts_.size (); ++d)
    for (std::size_t r = 0; r < lists[d].hdr.size (); ++r) offsets[order[parts_[d]->own.begin + r] + 1] = lists[d].hdr[r].count;
  for (std::size_t i = 0; i < n_; ++i) offsets[i + 1] += offsets[i];
  nbr.resize (static_cast<std::size_t> (offsets[n_]));
  for (std::size_t d = 0; d < parts_.size (); ++d) {
    const Lists& l = lists[d];
    const std::size_t begin = parts_[d]->own.begin;
#pragma omp parallel for schedule(static, 4096)
    for (std::int64_t r = 0; r < static_cast<std::int64_t> (l.hdr.size ()); ++r) {
      const std::size_t i = begin + static_cast<std::size_t> (r);
      std::int32_t* out = nbr.data () + offsets[order[i]];
      const RowHeader& h = l.hdr[static_cast<std::size_t> (r)];
      for (int c = 0; c < h.count; ++c)
        out[c] = static_cast<std::int32_t> (order[parts_[d]->global (rowNeighbour (h, static_cast<std::size_t> (r), l.n16.data (), l.n32.data (), c))]);
    }
  }
}

} // namespace multigpu
} // namespace pcl
