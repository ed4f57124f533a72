// Borůvka across the ranks of a partitioned index: the steps of boruvka_cpu.cpp with every component's
// data at its home rank (the owner of its root point) and the neighbours' data as ghosts.
#include "pcl_multigpu/orientation/partitioned_orientation.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <cstring>
#include <string>
#include <type_traits>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/normals/partitioned_normals.h"
#include "pcl_multigpu/orientation/boruvka_kernel.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/ghost_exchange.h"
#include "pcl_multigpu/runtime/trace.h"

namespace pcl {
namespace multigpu {

namespace {

constexpr std::uint32_t kNoWeight = ~0u; // weights are the bits of a float in [0, 1]: never this

/** \brief An edge out of a component: ranked by (weight bits, global edge id); `other` the component at
 *  its other end, `rel` the parity of the two roots across it. */
struct Cand
{
  std::uint32_t w = kNoWeight;
  std::uint8_t rel = 0;
  std::uint64_t e = 0;
  std::int64_t other = -1;

  bool some () const { return w != kNoWeight; }
  bool lighterThan (const Cand& b) const { return w < b.w || (w == b.w && e < b.e); }
};

inline void
takeMin (Cand& a, const Cand& b)
{
  if (b.some () && (!a.some () || b.lighterThan (a))) a = b;
}

struct CompCand
{
  std::int64_t comp;
  Cand c;
};

struct AnchorCand
{
  std::int64_t comp;
  std::uint64_t key;
  std::uint8_t bit; ///< the parity the anchor gives its component: its own parity ^ whether it points wrong
};

struct RootRel
{
  std::int64_t root;
  std::uint8_t rel;
};

/** \brief Typed all-to-all: send[r] to rank r; returns what each rank sent here. */
template <typename T>
std::vector<std::vector<T>>
allToAll (Communicator& comm, const std::vector<std::vector<T>>& send)
{
  static_assert (std::is_trivially_copyable<T>::value, "records are sent as bytes");
  std::vector<std::vector<char>> s (send.size ()), r;
  for (std::size_t i = 0; i < send.size (); ++i) {
    s[i].resize (send[i].size () * sizeof (T));
    if (!send[i].empty ()) std::memcpy (s[i].data (), send[i].data (), s[i].size ());
  }
  comm.alltoallv (s, r);
  s.clear ();
  std::vector<std::vector<T>> out (r.size ());
  for (std::size_t i = 0; i < r.size (); ++i) {
    out[i].resize (r[i].size () / sizeof (T));
    if (!out[i].empty ()) std::memcpy (out[i].data (), r[i].data (), r[i].size ());
  }
  return out;
}

/** \brief Collective: each query to the rank owner(q) names, its answer(q) there, the answers back in
 *  the queries' order. */
template <typename A, typename Q, typename Owner, typename Answer>
std::vector<A>
ask (Communicator& comm, const std::vector<Q>& queries, const Owner& owner, const Answer& answer)
{
  const std::size_t R = static_cast<std::size_t> (comm.size ());
  std::vector<std::vector<Q>> send (R);
  std::vector<std::vector<std::size_t>> where (R);
  for (std::size_t i = 0; i < queries.size (); ++i) {
    const std::size_t r = static_cast<std::size_t> (owner (queries[i]));
    send[r].push_back (queries[i]);
    where[r].push_back (i);
  }
  const std::vector<std::vector<Q>> got = allToAll (comm, send);
  std::vector<std::vector<A>> replies (R);
  for (std::size_t r = 0; r < R; ++r) {
    replies[r].resize (got[r].size ());
    for (std::size_t j = 0; j < got[r].size (); ++j) replies[r][j] = answer (got[r][j]);
  }
  const std::vector<std::vector<A>> back = allToAll (comm, replies);
  std::vector<A> out (queries.size ());
  for (std::size_t r = 0; r < R; ++r)
    for (std::size_t j = 0; j < back[r].size (); ++j) out[where[r][j]] = back[r][j];
  return out;
}

std::uint64_t
sumOver (Communicator& comm, std::uint64_t v)
{
  comm.allreduceSum (&v, 1);
  return v;
}

/** \brief The orientation over rows already searched (their first `width` entries: options.k + 1, the
 *  point itself among them). */
OrientationResult
orientOnRows (PartitionedKnnIndex& index, const std::vector<float>& xyz, float* normals, std::size_t ns, const PartitionedKnnResult& rows,
              const OrientationOptions& options, double graph_ms)
{
  Communicator& comm = *index.communicator ();
  const double t0 = detail::nowMs ();
  const std::size_t n = index.localSize ();
  const std::int64_t lo = static_cast<std::int64_t> (index.localOffset ()), hi = lo + static_cast<std::int64_t> (n);
  const int kg = std::min (options.k + 1, rows.k); // the single process's graph width: min(k + 1, valid points)
  const std::size_t m = n * static_cast<std::size_t> (std::max (kg, 0));
  if (comm.anyRank (m >= (std::size_t (1) << 32) || n >= (std::size_t (1) << 31)))
    throw InvalidArgument ("pcl_multigpu: partitionedOrientNormals supports fewer than 2^32 graph edges and 2^31 points a rank");
  OrientationResult result;
  result.knn_ms = graph_ms;

  // Ghosts: the rows' neighbours that other ranks own; their points and normals once.
  std::vector<std::int64_t> remote;
  for (std::size_t q = 0; q < n; ++q)
    for (int j = 0; j < kg; ++j) {
      const std::int64_t gi = rows.row (q)[j];
      if (gi >= 0 && (gi < lo || gi >= hi)) remote.push_back (gi);
    }
  GhostExchange gx (comm, n, remote.data (), remote.size ());
  std::vector<std::int64_t> ().swap (remote);
  const std::size_t G = gx.ghostCount (), nodes = n + G;
  std::vector<float> pts (3 * nodes), nrm (3 * nodes);
  {
    std::vector<float> mine (6 * n), theirs (6 * G);
#pragma omp parallel for schedule(static)
    for (std::int64_t x = 0; x < static_cast<std::int64_t> (n); ++x)
      for (std::size_t a = 0; a < 3; ++a) {
        const std::size_t i = static_cast<std::size_t> (x);
        mine[6 * i + a] = pts[3 * i + a] = xyz[3 * i + a];
        mine[6 * i + 3 + a] = nrm[3 * i + a] = normals[ns * i + a];
      }
    gx.exchange (mine.data (), 6 * sizeof (float), theirs.data ());
    for (std::size_t j = 0; j < G; ++j)
      for (std::size_t a = 0; a < 3; ++a) {
        pts[3 * (n + j) + a] = theirs[6 * j + a];
        nrm[3 * (n + j) + a] = theirs[6 * j + 3 + a];
      }
  }
  std::vector<std::int32_t> nbr (m);
#pragma omp parallel for schedule(static)
  for (std::int64_t q = 0; q < static_cast<std::int64_t> (n); ++q)
    for (int j = 0; j < kg; ++j) {
      const std::int64_t gi = rows.row (static_cast<std::size_t> (q))[j];
      nbr[static_cast<std::size_t> (q) * static_cast<std::size_t> (kg) + static_cast<std::size_t> (j)] =
        static_cast<std::int32_t> (gi >= lo && gi < hi ? gi - lo : gx.node (gi));
    }
  OrientGraph g;
  g.nbr = nbr.data ();
  g.normals = nrm.data ();
  g.ns = 3;
  g.points = pts.data ();
  g.n = static_cast<std::int64_t> (n);
  g.k = kg;
  g.crease = options.crease_aware;
  const float* vp = options.use_viewpoint ? options.viewpoint : nullptr;

  // Each edge's weight and sign once; the edges of which each node is the far end.
  std::vector<std::uint32_t> w (m);
  std::vector<std::uint8_t> dis (m);
#pragma omp parallel for schedule(static)
  for (std::int64_t e = 0; e < static_cast<std::int64_t> (m); ++e) {
    std::int64_t u, v;
    const std::size_t i = static_cast<std::size_t> (e);
    if (kg > 0 && g.edge (e, u, v)) {
      w[i] = static_cast<std::uint32_t> (g.key (e, u, v) >> 32);
      dis[i] = g.disagree (u, v) ? 1 : 0;
    } else {
      w[i] = kNoWeight;
      dis[i] = 0;
    }
  }
  std::vector<std::uint32_t> in_off (nodes + 1, 0), in_edge;
  for (std::size_t e = 0; e < m; ++e)
    if (w[e] != kNoWeight) ++in_off[static_cast<std::size_t> (nbr[e]) + 1];
  for (std::size_t x = 0; x < nodes; ++x) in_off[x + 1] += in_off[x];
  in_edge.resize (in_off[nodes]);
  {
    std::vector<std::uint32_t> fill (in_off.begin (), in_off.end () - 1);
    for (std::size_t e = 0; e < m; ++e)
      if (w[e] != kNoWeight) in_edge[fill[static_cast<std::size_t> (nbr[e])]++] = static_cast<std::uint32_t> (e);
  }

  // Components: each valid point its own, labelled by its global index; parity 0.
  std::vector<std::int64_t> comp (nodes, -1);
  std::vector<std::uint8_t> par (nodes, 0);
  std::uint64_t valid_local = 0;
  for (std::size_t x = 0; x < n; ++x)
    if (g.valid (static_cast<std::int64_t> (x))) {
      comp[x] = lo + static_cast<std::int64_t> (x);
      ++valid_local;
    }
  const std::uint64_t global_points = gx.globalSize ();
  const std::size_t most_edges = global_points > 0 ? static_cast<std::size_t> (global_points - 1) : 0;
  const OrientationProgress& progress = options.progress;
  if (progress) progress ("forest", 0, most_edges);

  const auto owner = [&gx] (std::int64_t c) { return gx.ownerOf (static_cast<std::uint64_t> (c)); };
  const auto home = [lo, hi] (std::int64_t c) { return c >= lo && c < hi; };
  const std::uint64_t edge_base = static_cast<std::uint64_t> (lo) * static_cast<std::uint64_t> (std::max (kg, 0));
  std::vector<Cand> vbest (nodes), best (n);
  std::vector<std::int64_t> hook (n), hook2 (n), packed (nodes);
  std::vector<std::uint8_t> rel (n), rel2 (n);
  std::vector<std::uint64_t> forest;
  std::uint64_t tree_edges = 0;
  int rounds = 0;
  const std::size_t R = static_cast<std::size_t> (comm.size ());
  for (;;) {
    // The ghosts' components and parities as their owners have them.
    for (std::size_t x = 0; x < n; ++x) packed[x] = comp[x] * 2 + par[x];
    gx.exchange (packed.data (), sizeof (std::int64_t), packed.data () + n);
    for (std::size_t j = n; j < nodes; ++j) {
      comp[j] = packed[j] >> 1; // -2 >> 1 == -1: invalid
      par[j] = static_cast<std::uint8_t> (packed[j] & 1);
    }
    // Every node's lightest edge out of its component, over the edges it is an end of here.
#pragma omp parallel for schedule(dynamic, 4096)
    for (std::int64_t xi = 0; xi < static_cast<std::int64_t> (nodes); ++xi) {
      const std::size_t x = static_cast<std::size_t> (xi);
      Cand b;
      const std::int64_t cx = comp[x];
      if (cx >= 0) {
        if (x < n)
          for (int s = 0; s < kg; ++s) {
            const std::size_t e = x * static_cast<std::size_t> (kg) + static_cast<std::size_t> (s);
            if (w[e] == kNoWeight) continue;
            const std::size_t v = static_cast<std::size_t> (nbr[e]);
            if (comp[v] == cx) continue;
            Cand c;
            c.w = w[e];
            c.e = edge_base + e;
            c.other = comp[v];
            c.rel = static_cast<std::uint8_t> (dis[e] ^ par[x] ^ par[v]);
            takeMin (b, c);
          }
        for (std::uint32_t i = in_off[x]; i < in_off[x + 1]; ++i) {
          const std::size_t e = in_edge[i], u = e / static_cast<std::size_t> (kg);
          if (comp[u] == cx) continue;
          Cand c;
          c.w = w[e];
          c.e = edge_base + e;
          c.other = comp[u];
          c.rel = static_cast<std::uint8_t> (dis[e] ^ par[u] ^ par[x]);
          takeMin (b, c);
        }
      }
      vbest[x] = b;
    }
    // Each component's minimum at its home.
    std::fill (best.begin (), best.end (), Cand ());
    std::vector<std::vector<CompCand>> to_home (R);
    for (std::size_t x = 0; x < nodes; ++x) {
      if (!vbest[x].some ()) continue;
      const std::int64_t c = comp[x];
      if (home (c)) takeMin (best[static_cast<std::size_t> (c - lo)], vbest[x]);
      else to_home[static_cast<std::size_t> (owner (c))].push_back (CompCand{c, vbest[x]});
    }
    for (const std::vector<CompCand>& from : allToAll (comm, to_home))
      for (const CompCand& cc : from) takeMin (best[static_cast<std::size_t> (cc.comp - lo)], cc.c);
    // Hooks: every root onto the component across its lightest edge.
    std::uint64_t hooks = 0;
    for (std::size_t c = 0; c < n; ++c) {
      const std::int64_t self = lo + static_cast<std::int64_t> (c);
      hook[c] = self;
      rel[c] = 0;
      if (comp[c] != self || !best[c].some ()) continue;
      hook[c] = best[c].other;
      rel[c] = best[c].rel;
      ++hooks;
    }
    if (sumOver (comm, hooks) == 0) break;
    ++rounds;
    // Of a mutual pair (both chose the same edge), the smaller id stays a root.
    std::vector<std::int64_t> hooked;
    std::vector<std::array<std::int64_t, 2>> asks;
    for (std::size_t c = 0; c < n; ++c)
      if (hook[c] != lo + static_cast<std::int64_t> (c)) {
        hooked.push_back (static_cast<std::int64_t> (c));
        asks.push_back ({hook[c], lo + static_cast<std::int64_t> (c)});
      }
    const std::vector<std::uint8_t> mutual = ask<std::uint8_t> (
      comm, asks, [&] (const std::array<std::int64_t, 2>& a) { return owner (a[0]); },
      [&] (const std::array<std::int64_t, 2>& a) { return static_cast<std::uint8_t> (hook[static_cast<std::size_t> (a[0] - lo)] == a[1]); });
    hook2 = hook;
    rel2 = rel;
    std::uint64_t new_edges = 0;
    for (std::size_t i = 0; i < hooked.size (); ++i) {
      const std::size_t c = static_cast<std::size_t> (hooked[i]);
      const std::int64_t self = lo + hooked[i];
      if (mutual[i] && self < hook[c]) {
        hook2[c] = self;
        rel2[c] = 0;
        continue;
      }
      ++new_edges;
      if (options.per_point) forest.push_back ((static_cast<std::uint64_t> (best[c].w) << 32) | static_cast<std::uint32_t> (best[c].e));
    }
    tree_edges += sumOver (comm, new_edges);
    // Pointer jumping over the hooks, composing the parities, until every root points at its root.
    for (bool changed = true; changed;) {
      std::vector<std::int64_t> at, parents;
      for (std::size_t c = 0; c < n; ++c)
        if (hook2[c] != lo + static_cast<std::int64_t> (c)) {
          at.push_back (static_cast<std::int64_t> (c));
          parents.push_back (hook2[c]);
        }
      const std::vector<RootRel> up = ask<RootRel> (comm, parents, owner, [&] (std::int64_t p) {
        const std::size_t i = static_cast<std::size_t> (p - lo);
        return RootRel{hook2[i], static_cast<std::uint8_t> (hook2[i] != p ? rel2[i] : 0)};
      });
      std::uint64_t moved = 0;
      for (std::size_t i = 0; i < at.size (); ++i) {
        const std::size_t c = static_cast<std::size_t> (at[i]);
        hook[c] = up[i].root;
        rel[c] = static_cast<std::uint8_t> (rel2[c] ^ up[i].rel);
        moved += up[i].root != parents[i];
      }
      for (std::size_t i = 0; i < at.size (); ++i) {
        const std::size_t c = static_cast<std::size_t> (at[i]);
        hook2[c] = hook[c];
        rel2[c] = rel[c];
      }
      changed = sumOver (comm, moved) != 0;
    }
    // Every point to its component's root, its parity composed with the root's.
    std::vector<std::int64_t> far;
    for (std::size_t x = 0; x < n; ++x)
      if (comp[x] >= 0 && !home (comp[x])) far.push_back (comp[x]);
    std::sort (far.begin (), far.end ());
    far.erase (std::unique (far.begin (), far.end ()), far.end ());
    const std::vector<RootRel> roots = ask<RootRel> (comm, far, owner, [&] (std::int64_t c) {
      const std::size_t i = static_cast<std::size_t> (c - lo);
      return RootRel{hook2[i], rel2[i]};
    });
#pragma omp parallel for schedule(static)
    for (std::int64_t xi = 0; xi < static_cast<std::int64_t> (n); ++xi) {
      const std::size_t x = static_cast<std::size_t> (xi);
      const std::int64_t c = comp[x];
      if (c < 0) continue;
      RootRel r;
      if (home (c)) r = RootRel{hook2[static_cast<std::size_t> (c - lo)], rel2[static_cast<std::size_t> (c - lo)]};
      else r = roots[static_cast<std::size_t> (std::lower_bound (far.begin (), far.end (), c) - far.begin ())];
      par[x] ^= r.rel;
      comp[x] = r.root;
    }
    if (progress) progress ("forest", std::min (static_cast<std::size_t> (tree_edges), most_edges), most_edges);
  }

  // One anchor per component fixes its sign: the largest anchor key over the ranks.
  std::vector<AnchorCand> anchor (n, AnchorCand{-1, 0, 0});
  std::vector<std::vector<AnchorCand>> to_home (R);
  const auto takeMax = [] (AnchorCand& a, const AnchorCand& b) {
    if (a.comp < 0 || b.key > a.key) a = b;
  };
  for (std::size_t x = 0; x < n; ++x) {
    if (comp[x] < 0) continue;
    const std::int64_t xg = lo + static_cast<std::int64_t> (x);
    AnchorCand a;
    a.comp = comp[x];
    a.key = (anchorKey (g, static_cast<std::int64_t> (x), vp) & ~std::uint64_t (0xffffffffu)) |
            static_cast<std::uint32_t> (~static_cast<std::uint32_t> (xg));
    a.bit = static_cast<std::uint8_t> (par[x] ^ (anchorWrong (g, static_cast<std::int64_t> (x), vp) ? 1 : 0));
    if (home (a.comp)) takeMax (anchor[static_cast<std::size_t> (a.comp - lo)], a);
    else to_home[static_cast<std::size_t> (owner (a.comp))].push_back (a);
  }
  for (const std::vector<AnchorCand>& from : allToAll (comm, to_home))
    for (const AnchorCand& a : from) takeMax (anchor[static_cast<std::size_t> (a.comp - lo)], a);
  std::vector<std::int64_t> far;
  for (std::size_t x = 0; x < n; ++x)
    if (comp[x] >= 0 && !home (comp[x])) far.push_back (comp[x]);
  std::sort (far.begin (), far.end ());
  far.erase (std::unique (far.begin (), far.end ()), far.end ());
  const std::vector<std::uint8_t> sign =
    ask<std::uint8_t> (comm, far, owner, [&] (std::int64_t c) { return anchor[static_cast<std::size_t> (c - lo)].bit; });
  std::vector<std::uint8_t> flip (n, 0);
  std::uint64_t flipped = 0;
#pragma omp parallel for schedule(static) reduction(+ : flipped)
  for (std::int64_t xi = 0; xi < static_cast<std::int64_t> (n); ++xi) {
    const std::size_t x = static_cast<std::size_t> (xi);
    const std::int64_t c = comp[x];
    if (c < 0) continue;
    const std::uint8_t s = home (c) ? anchor[static_cast<std::size_t> (c - lo)].bit
                                    : sign[static_cast<std::size_t> (std::lower_bound (far.begin (), far.end (), c) - far.begin ())];
    flip[x] = static_cast<std::uint8_t> (par[x] ^ s);
    if (flip[x]) {
      flipped += 1;
      for (std::size_t a = 0; a < 3; ++a) normals[ns * x + a] = -normals[ns * x + a];
    }
  }

  std::uint64_t counts[2] = {valid_local, flipped};
  comm.allreduceSum (counts, 2);
  result.rounds = rounds;
  result.tree_edges = static_cast<std::size_t> (tree_edges);
  result.valid = static_cast<std::size_t> (counts[0]);
  result.flipped_count = static_cast<std::size_t> (counts[1]);
  result.components = result.valid - result.tree_edges;
  if (options.per_point) {
    result.flipped = std::move (flip);
    result.component.resize (n);
    for (std::size_t x = 0; x < n; ++x) result.component[x] = static_cast<std::int32_t> (comp[x]);
    std::sort (forest.begin (), forest.end ());
    result.forest = std::move (forest);
  }
  result.mst_ms = detail::nowMs () - t0;
  if (progress) progress ("forest", most_edges, most_edges);
  detail::trace ("partitionedOrientNormals: %zu ghosts, %d rounds, forest %.1f ms", G, rounds, result.mst_ms);
  return result;
}

void
checkArgs (Communicator& comm, const PartitionedKnnIndex& index, const float* xyz, std::size_t stride_bytes, int k, const void* normals,
           std::size_t normal_stride)
{
  const std::size_t n = index.localSize ();
  if (comm.anyRank (k < 1)) throw InvalidArgument ("pcl_multigpu: partitionedOrientNormals needs k >= 1");
  if (comm.anyRank (n > 0 && (!xyz || !normals || stride_bytes < 3 * sizeof (float) || normal_stride < 3)))
    throw InvalidArgument ("pcl_multigpu: partitionedOrientNormals given a null array or a stride too small on some rank");
}

} // namespace

OrientationResult
partitionedOrientNormals (PartitionedKnnIndex& index, const float* xyz, std::size_t stride_bytes, float* normals, std::size_t normal_stride,
                          const OrientationOptions& options)
{
  Communicator& comm = *index.communicator ();
  checkArgs (comm, index, xyz, stride_bytes, options.k, normals, normal_stride);
  const double t0 = detail::nowMs ();
  if (options.progress) options.progress ("graph", 0, 1);
  PartitionedKnnResult rows;
  index.selfKnn (options.k + 1, rows);
  if (options.progress) options.progress ("graph", 1, 1);
  return orientOnRows (index, detail::packedPoints (xyz, index.localSize (), stride_bytes), normals, normal_stride, rows, options,
                       detail::nowMs () - t0);
}

OrientationResult
partitionedOrientedNormals (PartitionedKnnIndex& index, const float* xyz, std::size_t stride_bytes, int k, float radius, const float viewpoint[3],
                            std::vector<float>& out, const OrientationOptions& options)
{
  Communicator& comm = *index.communicator ();
  if (comm.anyRank (k < 1)) throw InvalidArgument ("pcl_multigpu: partitionedOrientedNormals needs k >= 1");
  checkArgs (comm, index, xyz, stride_bytes, options.k, xyz, 3);
  const bool shared = !(radius < std::numeric_limits<float>::infinity ()) && k >= options.k + 1;
  double t0 = detail::nowMs ();
  PartitionedKnnResult rows;
  index.selfKnn (k, rows, radius);
  partitionedNormalsFromRows (index, xyz, stride_bytes, rows, k, viewpoint, out);
  const double normals_ms = detail::nowMs () - t0;
  t0 = detail::nowMs ();
  if (options.progress) options.progress ("graph", 0, 1);
  if (!shared) index.selfKnn (options.k + 1, rows);
  if (options.progress) options.progress ("graph", 1, 1);
  OrientationResult r = orientOnRows (index, detail::packedPoints (xyz, index.localSize (), stride_bytes), out.data (), 4, rows, options,
                                      detail::nowMs () - t0);
  r.normals_ms = normals_ms;
  return r;
}

} // namespace multigpu
} // namespace pcl
