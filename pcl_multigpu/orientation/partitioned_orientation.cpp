// Borůvka across the ranks of a partitioned index: the steps of boruvka_cpu.cpp with every component's
// data at its home rank (the owner of its root point) and the neighbours' data as ghosts.
#include "pcl_multigpu/orientation/partitioned_orientation.h"

#include <omp.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstring>
#include <limits>
#include <memory>
#include <string>
#include <type_traits>

#include "pcl_multigpu/grid/device_grid.h"
#include "pcl_multigpu/knn/spatial_rows.h"
#include "pcl_multigpu/normals/partitioned_normals.h"
#include "pcl_multigpu/orientation/boruvka_backend.h"
#include "pcl_multigpu/orientation/boruvka_kernel.h"
#include "pcl_multigpu/runtime/comm_records.h"
#include "pcl_multigpu/runtime/error.h"
#include "pcl_multigpu/runtime/ghost_exchange.h"
#include "pcl_multigpu/runtime/host_memory.h"
#include "pcl_multigpu/runtime/host_parallel.h"
#include "pcl_multigpu/runtime/staging.h"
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

std::uint64_t
sumOver (Communicator& comm, std::uint64_t v)
{
  comm.allreduceSum (&v, 1);
  return v;
}

/** \brief The graph with its points moved to the rank whose partition owns them (spatial_rows.h), with
 *  their positions and normals apart. Edges, anchors and mutual pairs are still ranked by the global
 *  indices (orig), as one process ranks them. */
struct SpatialGraph : SpatialRows
{
  HostVector<float> pts, nrm; ///< (n + ghosts) x 3
};

SpatialGraph
spatialGraph (PartitionedKnnIndex& index, const HostVector<float>& xyz, const float* normals, std::size_t ns, const PartitionedKnnResult& rows,
              int kg)
{
  const std::size_t n_in = index.localSize ();
  HostVector<float> pn (6 * n_in);
  std::vector<std::uint8_t> stay (n_in);
#pragma omp parallel for schedule(static)
  for (std::int64_t xi = 0; xi < static_cast<std::int64_t> (n_in); ++xi) {
    const std::size_t x = static_cast<std::size_t> (xi);
    const float* p = &xyz[3 * x];
    const float* nv = normals + ns * x;
    for (std::size_t a = 0; a < 3; ++a) {
      pn[6 * x + a] = p[a];
      pn[6 * x + 3 + a] = nv[a];
    }
    stay[x] = !(finite3 (p[0], p[1], p[2]) && finite3 (nv[0], nv[1], nv[2]));
  }
  SpatialGraph sg;
  static_cast<SpatialRows&> (sg) = moveToPartitionRanks (index, pn.data (), 6, stay.data (), rows, kg, "partitionedOrientNormals");
  const std::size_t nodes = sg.data.size () / 6;
  sg.pts.resize (3 * nodes);
  sg.nrm.resize (3 * nodes);
#pragma omp parallel for schedule(static)
  for (std::int64_t vi = 0; vi < static_cast<std::int64_t> (nodes); ++vi) {
    const std::size_t v = static_cast<std::size_t> (vi);
    for (std::size_t a = 0; a < 3; ++a) {
      sg.pts[3 * v + a] = sg.data[6 * v + a];
      sg.nrm[3 * v + a] = sg.data[6 * v + 3 + a];
    }
  }
  HostVector<float> ().swap (sg.data);
  return sg;
}

/** \brief Per point of a SpatialGraph: its flip and its component (the root's global index, -1: invalid). */
struct SpatialOrientation
{
  std::vector<std::uint8_t> flip;
  std::vector<std::int32_t> comp;
  std::vector<std::uint64_t> forest; ///< the tree edges whose component is rooted here
  std::uint64_t valid = 0, flipped = 0, tree_edges = 0; ///< valid and flipped: this rank's; tree_edges: all ranks'
  int rounds = 0;
};

/** \brief Borůvka across the ranks over a SpatialGraph: see the file's description. */
SpatialOrientation
boruvkaAcrossRanks (Communicator& comm, SpatialGraph& sg, int kg, const OrientationOptions& options, const float* vp, std::size_t most_edges)
{
  const std::size_t n = sg.n, K = static_cast<std::size_t> (kg), m = n * K, nodes = n + sg.gx->ghostCount ();
  const std::int64_t lo = sg.lo, hi = lo + static_cast<std::int64_t> (n);
  GhostExchange& gx = *sg.gx;
  OrientGraph g;
  g.nbr = sg.nbr.data ();
  g.normals = sg.nrm.data ();
  g.ns = 3;
  g.points = sg.pts.data ();
  g.n = static_cast<std::int64_t> (n);
  g.k = kg;
  g.crease = options.crease_aware;
  const double t0 = detail::nowMs ();
  // Each edge's weight and sign once.
  HostVector<std::uint32_t> w (m);
  HostVector<std::uint8_t> dis (m);
#pragma omp parallel for schedule(static)
  for (std::int64_t e = 0; e < static_cast<std::int64_t> (m); ++e) {
    std::int64_t u, v;
    const std::size_t i = static_cast<std::size_t> (e);
    if (g.edge (e, u, v)) {
      const float r = g.relation (u, v); // once for the weight and the sign (OrientGraph::key, disagree)
      w[i] = OrientGraph::weightBits (r);
      dis[i] = r < 0.f ? 1 : 0;
    } else {
      w[i] = kNoWeight;
      dis[i] = 0;
    }
  }
  double phase[6] = {detail::nowMs () - t0, 0, 0, 0, 0, 0}; // weights, minima, homes and hooks, jumps, relabel, anchors
  double tp = detail::nowMs ();
  auto lap = [&phase, &tp] (int i) {
    const double now = detail::nowMs ();
    phase[i] += now - tp;
    tp = now;
  };
  SpatialOrientation out;
  // Components: each valid point its own, labelled by its new index; parity 0.
  HostVector<std::int64_t> comp (nodes);
  HostVector<std::uint8_t> par (nodes);
  std::uint64_t valid_local = 0;
#pragma omp parallel for schedule(static) reduction(+ : valid_local)
  for (std::int64_t x = 0; x < static_cast<std::int64_t> (nodes); ++x) {
    const bool valid = x < static_cast<std::int64_t> (n) && g.valid (x);
    comp[static_cast<std::size_t> (x)] = valid ? lo + x : -1;
    par[static_cast<std::size_t> (x)] = 0;
    valid_local += valid;
  }
  out.valid = valid_local;
  const OrientationProgress& progress = options.progress;
  const auto owner = [&gx] (std::int64_t c) { return gx.ownerOf (static_cast<std::uint64_t> (c)); };
  const auto home = [lo, hi] (std::int64_t c) { return c >= lo && c < hi; };
  // The edge of key (weight bits << 32 | local edge id) out of component c, as a candidate ranked by its
  // global edge id (the local ids of a rank rank as those do: orig ascends).
  const auto candidate = [&] (std::uint64_t key, std::int64_t c) {
    const std::size_t e = static_cast<std::uint32_t> (key), u = e / K, v = static_cast<std::size_t> (sg.nbr[e]);
    Cand cd;
    cd.w = static_cast<std::uint32_t> (key >> 32);
    cd.e = static_cast<std::uint64_t> (sg.orig[u]) * K + e % K;
    cd.other = comp[u] == c ? comp[v] : comp[u];
    cd.rel = static_cast<std::uint8_t> (dis[e] ^ par[u] ^ par[v]);
    return cd;
  };
  HostVector<std::atomic<std::uint64_t>> vb (nodes), best_key (n); // stored before every read
  // The edges still between two components, and each thread's share of them as a round keeps them.
  HostVector<std::uint32_t> live;
  live.reserve (m);
  for (std::size_t e = 0; e < m; ++e)
    if (w[e] != kNoWeight) live.push_back (static_cast<std::uint32_t> (e));
  std::vector<std::vector<std::uint32_t>> kept_by (static_cast<std::size_t> (omp_get_max_threads ()));
  std::vector<Cand> best (n);
  HostVector<std::int64_t> hook (n), hook2 (n), packed (nodes);
  HostVector<std::uint8_t> rel (n), rel2 (n);
  const std::size_t R = static_cast<std::size_t> (comm.size ());
  // The distinct components of this rank's points that other ranks are home to.
  const auto farComponents = [&] {
    std::vector<std::int64_t> far;
    std::int64_t last = -1;
    for (std::size_t x = 0; x < n; ++x) {
      const std::int64_t c = comp[x];
      if (c >= 0 && c != last && !home (c)) far.push_back (c);
      last = c;
    }
    std::sort (far.begin (), far.end ());
    far.erase (std::unique (far.begin (), far.end ()), far.end ());
    return far;
  };
  const auto farIndex = [] (const std::vector<std::int64_t>& far, std::int64_t c) {
    return static_cast<std::size_t> (std::lower_bound (far.begin (), far.end (), c) - far.begin ());
  };
  for (;;) {
    // The ghosts' components and parities as their owners have them.
    for (std::size_t x = 0; x < n; ++x) packed[x] = comp[x] * 2 + par[x];
    gx.exchange (packed.data (), sizeof (std::int64_t), packed.data () + n);
    for (std::size_t j = n; j < nodes; ++j) {
      comp[j] = packed[j] >> 1; // -2 >> 1 == -1: invalid
      par[j] = static_cast<std::uint8_t> (packed[j] & 1);
    }
    // Every node's lightest edge out of its component over the edges of this rank's rows still between
    // two components (an edge inside one stays inside: the list drops it for the rounds after).
#pragma omp parallel for schedule(static)
    for (std::int64_t x = 0; x < static_cast<std::int64_t> (nodes); ++x) vb[static_cast<std::size_t> (x)].store (kNoEdge, std::memory_order_relaxed);
#pragma omp parallel
    {
      std::vector<std::uint32_t>& kept = kept_by[static_cast<std::size_t> (omp_get_thread_num ())];
      kept.clear ();
#pragma omp for schedule(static)
      for (std::int64_t li = 0; li < static_cast<std::int64_t> (live.size ()); ++li) {
        const std::size_t e = live[static_cast<std::size_t> (li)];
        const std::size_t u = e / K, v = static_cast<std::size_t> (sg.nbr[e]);
        if (comp[u] == comp[v]) continue;
        kept.push_back (static_cast<std::uint32_t> (e));
        const std::uint64_t key = (static_cast<std::uint64_t> (w[e]) << 32) | static_cast<std::uint32_t> (e);
        detail::atomicMin (vb[u], key);
        detail::atomicMin (vb[v], key);
      }
    }
    {
      std::size_t at = 0;
      for (const auto& k : kept_by) {
        std::copy (k.begin (), k.end (), live.begin () + static_cast<std::ptrdiff_t> (at));
        at += k.size ();
      }
      live.resize (at);
    }
    lap (1);
    // Each component's minimum at its home: this rank's nodes by atomics, the others' as candidates.
#pragma omp parallel for schedule(static)
    for (std::int64_t c = 0; c < static_cast<std::int64_t> (n); ++c) best_key[static_cast<std::size_t> (c)].store (kNoEdge, std::memory_order_relaxed);
#pragma omp parallel for schedule(static)
    for (std::int64_t xi = 0; xi < static_cast<std::int64_t> (nodes); ++xi) {
      const std::size_t x = static_cast<std::size_t> (xi);
      const std::uint64_t key = vb[x].load (std::memory_order_relaxed);
      if (key != kNoEdge && home (comp[x])) detail::atomicMin (best_key[static_cast<std::size_t> (comp[x] - lo)], key);
    }
    std::vector<std::vector<CompCand>> to_home (R);
    for (std::size_t x = 0; x < nodes; ++x) {
      const std::uint64_t key = vb[x].load (std::memory_order_relaxed);
      if (key != kNoEdge && !home (comp[x])) to_home[static_cast<std::size_t> (owner (comp[x]))].push_back (CompCand{comp[x], candidate (key, comp[x])});
    }
#pragma omp parallel for schedule(static)
    for (std::int64_t ci = 0; ci < static_cast<std::int64_t> (n); ++ci) {
      const std::size_t c = static_cast<std::size_t> (ci);
      const std::uint64_t key = best_key[c].load (std::memory_order_relaxed);
      best[c] = key == kNoEdge ? Cand () : candidate (key, lo + ci);
    }
    for (const std::vector<CompCand>& from : allToAll (comm, to_home))
      for (const CompCand& cc : from) takeMin (best[static_cast<std::size_t> (cc.comp - lo)], cc.c);
    // Hooks: every root onto the component across its lightest edge.
    std::uint64_t hooks = 0;
#pragma omp parallel for schedule(static) reduction(+ : hooks)
    for (std::int64_t ci = 0; ci < static_cast<std::int64_t> (n); ++ci) {
      const std::size_t c = static_cast<std::size_t> (ci);
      const std::int64_t self = lo + ci;
      hook[c] = self;
      rel[c] = 0;
      if (comp[c] != self || !best[c].some ()) continue;
      hook[c] = best[c].other;
      rel[c] = best[c].rel;
      ++hooks;
    }
    if (sumOver (comm, hooks) == 0) break;
    ++out.rounds;
    // Of a mutual pair (both chose the same edge), the root of the smaller global index stays a root.
    std::vector<std::int64_t> hooked;
    for (std::size_t c = 0; c < n; ++c)
      if (hook[c] != lo + static_cast<std::int64_t> (c)) hooked.push_back (static_cast<std::int64_t> (c));
    std::vector<std::array<std::int64_t, 2>> asks;
    std::vector<std::size_t> asked;
    std::vector<std::uint8_t> stays (hooked.size (), 0); // 1: this root stays a root (a mutual pair's smaller)
    for (std::size_t i = 0; i < hooked.size (); ++i) {
      const std::size_t c = static_cast<std::size_t> (hooked[i]);
      const std::int64_t t = hook[c], self = lo + hooked[i];
      if (home (t)) stays[i] = hook[static_cast<std::size_t> (t - lo)] == self && sg.orig[c] < sg.orig[static_cast<std::size_t> (t - lo)];
      else {
        asks.push_back ({t, self});
        asked.push_back (i);
      }
    }
    struct MutualAnswer
    {
      std::uint8_t mutual;
      std::int64_t orig;
    };
    const std::vector<MutualAnswer> answers = ask<MutualAnswer> (
      comm, asks, [&] (const std::array<std::int64_t, 2>& a) { return owner (a[0]); },
      [&] (const std::array<std::int64_t, 2>& a) {
        const std::size_t t = static_cast<std::size_t> (a[0] - lo);
        return MutualAnswer{static_cast<std::uint8_t> (hook[t] == a[1]), sg.orig[t]};
      });
    for (std::size_t j = 0; j < asked.size (); ++j)
      stays[asked[j]] = answers[j].mutual && sg.orig[static_cast<std::size_t> (hooked[asked[j]])] < answers[j].orig;
    hook2 = hook;
    rel2 = rel;
    std::vector<std::int64_t> tree; // the roots that hooked and stay hooked: each one tree edge
    for (std::size_t i = 0; i < hooked.size (); ++i) {
      const std::size_t c = static_cast<std::size_t> (hooked[i]);
      if (stays[i]) {
        hook2[c] = lo + hooked[i];
        rel2[c] = 0;
        continue;
      }
      tree.push_back (hooked[i]);
      if (options.per_point) out.forest.push_back ((static_cast<std::uint64_t> (best[c].w) << 32) | static_cast<std::uint32_t> (best[c].e));
    }
    out.tree_edges += sumOver (comm, tree.size ());
    lap (2);
    // Pointer jumping over the hooks, composing the parities, until every hooked root points at its root
    // (the set of hooked roots stays the same while they jump).
    std::vector<std::int64_t> next_hook (tree.size ());
    std::vector<std::uint8_t> next_rel (tree.size ());
    for (bool changed = true; changed;) {
      std::vector<std::int64_t> parents;
      std::vector<std::size_t> at;
      std::uint64_t moved = 0;
#pragma omp parallel for schedule(static) reduction(+ : moved)
      for (std::int64_t ii = 0; ii < static_cast<std::int64_t> (tree.size ()); ++ii) {
        const std::size_t i = static_cast<std::size_t> (ii), c = static_cast<std::size_t> (tree[i]);
        const std::int64_t p = hook2[c];
        if (!home (p)) continue;
        const std::size_t pi = static_cast<std::size_t> (p - lo);
        next_hook[i] = hook2[pi];
        next_rel[i] = static_cast<std::uint8_t> (rel2[c] ^ (hook2[pi] != p ? rel2[pi] : 0));
        moved += next_hook[i] != p;
      }
      for (std::size_t i = 0; i < tree.size (); ++i)
        if (!home (hook2[static_cast<std::size_t> (tree[i])])) {
          parents.push_back (hook2[static_cast<std::size_t> (tree[i])]);
          at.push_back (i);
        }
      const std::vector<RootRel> up = ask<RootRel> (comm, parents, owner, [&] (std::int64_t p) {
        const std::size_t i = static_cast<std::size_t> (p - lo);
        return RootRel{hook2[i], static_cast<std::uint8_t> (hook2[i] != p ? rel2[i] : 0)};
      });
      for (std::size_t j = 0; j < at.size (); ++j) {
        const std::size_t i = at[j];
        next_hook[i] = up[j].root;
        next_rel[i] = static_cast<std::uint8_t> (rel2[static_cast<std::size_t> (tree[i])] ^ up[j].rel);
        moved += up[j].root != parents[j];
      }
#pragma omp parallel for schedule(static)
      for (std::int64_t ii = 0; ii < static_cast<std::int64_t> (tree.size ()); ++ii) {
        const std::size_t i = static_cast<std::size_t> (ii), c = static_cast<std::size_t> (tree[i]);
        hook2[c] = next_hook[i];
        rel2[c] = next_rel[i];
      }
      changed = sumOver (comm, moved) != 0;
    }
    lap (3);
    // Every point to its component's root, its parity composed with the root's.
    const std::vector<std::int64_t> far = farComponents ();
    const std::vector<RootRel> roots = ask<RootRel> (comm, far, owner, [&] (std::int64_t c) {
      const std::size_t i = static_cast<std::size_t> (c - lo);
      return RootRel{hook2[i], rel2[i]};
    });
#pragma omp parallel for schedule(static)
    for (std::int64_t xi = 0; xi < static_cast<std::int64_t> (n); ++xi) {
      const std::size_t x = static_cast<std::size_t> (xi);
      const std::int64_t c = comp[x];
      if (c < 0) continue;
      const RootRel r = home (c) ? RootRel{hook2[static_cast<std::size_t> (c - lo)], rel2[static_cast<std::size_t> (c - lo)]} : roots[farIndex (far, c)];
      par[x] ^= r.rel;
      comp[x] = r.root;
    }
    lap (4);
    if (progress) progress ("forest", std::min (static_cast<std::size_t> (out.tree_edges), most_edges), most_edges);
  }
  lap (2); // the last round's minima and hooks

  // One anchor per component fixes its sign: the largest anchor key over the ranks (its low bits the
  // complement of the point's global index, as one process has them).
  const auto keyOf = [&] (std::size_t x) {
    return (anchorKey (g, static_cast<std::int64_t> (x), vp) & ~std::uint64_t (0xffffffffu)) |
           static_cast<std::uint32_t> (~static_cast<std::uint32_t> (sg.orig[x]));
  };
  const auto bitOf = [&] (std::size_t x) { return static_cast<std::uint8_t> (par[x] ^ (anchorWrong (g, static_cast<std::int64_t> (x), vp) ? 1 : 0)); };
  std::vector<AnchorCand> anchor (n, AnchorCand{-1, 0, 0});
  for (std::size_t x = 0; x < n; ++x) { // the local minima in one pass (keys are distinct: no order to keep)
    const std::int64_t c = comp[x];
    if (c < 0 || !home (c)) continue;
    AnchorCand& b = anchor[static_cast<std::size_t> (c - lo)];
    const std::uint64_t key = keyOf (x);
    if (b.comp < 0 || key > b.key) b = AnchorCand{c, key, bitOf (x)};
  }
  {
    std::vector<std::vector<AnchorCand>> to_home (R);
    for (std::size_t x = 0; x < n; ++x)
      if (comp[x] >= 0 && !home (comp[x])) to_home[static_cast<std::size_t> (owner (comp[x]))].push_back (AnchorCand{comp[x], keyOf (x), bitOf (x)});
    for (const std::vector<AnchorCand>& from : allToAll (comm, to_home))
      for (const AnchorCand& a : from) {
        AnchorCand& b = anchor[static_cast<std::size_t> (a.comp - lo)];
        if (b.comp < 0 || a.key > b.key) b = a;
      }
  }
  struct SignRoot
  {
    std::uint8_t sign;
    std::int64_t orig;
  };
  const std::vector<std::int64_t> far = farComponents ();
  const std::vector<SignRoot> sign = ask<SignRoot> (comm, far, owner, [&] (std::int64_t c) {
    return SignRoot{anchor[static_cast<std::size_t> (c - lo)].bit, sg.orig[static_cast<std::size_t> (c - lo)]};
  });
  out.flip.assign (n, 0);
  out.comp.assign (n, -1);
  std::uint64_t flipped = 0;
#pragma omp parallel for schedule(static) reduction(+ : flipped)
  for (std::int64_t xi = 0; xi < static_cast<std::int64_t> (n); ++xi) {
    const std::size_t x = static_cast<std::size_t> (xi);
    const std::int64_t c = comp[x];
    if (c < 0) continue;
    const SignRoot s = home (c) ? SignRoot{anchor[static_cast<std::size_t> (c - lo)].bit, sg.orig[static_cast<std::size_t> (c - lo)]} : sign[farIndex (far, c)];
    out.flip[x] = static_cast<std::uint8_t> (par[x] ^ s.sign);
    out.comp[x] = static_cast<std::int32_t> (s.orig);
    flipped += out.flip[x];
  }
  out.flipped = flipped;
  lap (5);
  detail::trace ("partitionedOrientNormals: %zu points here, %zu ghosts, %d rounds (weights %.1f, minima %.1f, homes and hooks %.1f, jumps %.1f, "
                 "relabel %.1f, anchors and flips %.1f ms)", n, nodes - n, out.rounds, phase[0], phase[1], phase[2], phase[3], phase[4], phase[5]);
  return out;
}

/** \brief Whether the forest of n nodes with K entries a row fits the pool's CUDA devices (the
 *  partitions' device budget when one is set, else 70% of each one's free memory): per device its rows
 *  and their weights (8 bytes an edge), every node's normal, point and labels (64 bytes a node,
 *  boruvka_cuda.cu's arrays); device 0 also every row (4 bytes an edge) when there are several. */
bool
forestFitsDevices (const DevicePool& pool, std::size_t n, std::size_t K, std::size_t budget)
{
  if (!pool.device (0).isCuda ()) return false;
  const std::vector<Range> ranges = pool.split (n);
  for (std::size_t d = 0; d < pool.size (); ++d) {
    const double need = 8.0 * static_cast<double> (ranges[d].size () * K) + 64.0 * static_cast<double> (n) +
                        (d == 0 && pool.size () > 1 ? 4.0 * static_cast<double> (n * K) : 0.0);
    if (need > (budget ? static_cast<double> (budget) : 0.7 * static_cast<double> (pool.freeMemory (d)))) return false;
  }
  return true;
}

/** \brief The orientation over rows already searched (their first options.k + 1 entries, the point
 *  itself among them). */
OrientationResult
orientOnRows (PartitionedKnnIndex& index, const HostVector<float>& xyz, float* normals, std::size_t ns, const PartitionedKnnResult& rows,
              const OrientationOptions& options, double graph_ms)
{
  Communicator& comm = *index.communicator ();
  const double t0 = detail::nowMs ();
  const std::size_t n = index.localSize ();
  const int kg = std::min (options.k + 1, rows.k); // the single process's graph width: min(k + 1, valid points)
  const std::size_t K = static_cast<std::size_t> (std::max (kg, 0));
  const float* vp = options.use_viewpoint ? options.viewpoint : nullptr;
  OrientationResult result;
  result.knn_ms = graph_ms;
  const std::size_t most = index.globalSize () > 0 ? static_cast<std::size_t> (index.globalSize () - 1) : 0;
  if (options.progress) options.progress ("forest", 0, most);
  std::vector<std::uint8_t> flip (n, 0);
  std::vector<std::int32_t> component (n, -1);
  std::vector<std::uint64_t> forest;
  std::uint64_t counts[2] = {0, 0}; // valid, flipped: this rank's; summed below
  if (kg <= 0) {
    // no valid point on any rank: nothing to orient
  } else if (comm.size () == 1) { // every point here: one backend's Borůvka over the rows as they are
    if (comm.anyRank (n * K >= (std::size_t (1) << 32)))
      throw InvalidArgument ("pcl_multigpu: partitionedOrientNormals supports fewer than 2^32 graph edges a rank");
    HostVector<std::int32_t> nbr (n * K);
    HostVector<float> nrm (3 * n);
#pragma omp parallel for schedule(static)
    for (std::int64_t q = 0; q < static_cast<std::int64_t> (n); ++q) {
      const std::size_t i = static_cast<std::size_t> (q);
      for (std::size_t j = 0; j < K; ++j) nbr[i * K + j] = static_cast<std::int32_t> (rows.row (i)[j]);
      for (std::size_t a = 0; a < 3; ++a) nrm[3 * i + a] = normals[ns * i + a];
    }
    OrientGraph g;
    g.nbr = nbr.data ();
    g.normals = nrm.data ();
    g.ns = 3;
    g.points = xyz.data ();
    g.n = static_cast<std::int64_t> (n);
    g.k = kg;
    g.crease = options.crease_aware;
    detail::BoruvkaOutput out;
    out.per_point = options.per_point; // the flips come either way
    detail::BoruvkaRoundDone round_done;
    if (options.progress)
      round_done = [&options, most] (std::int64_t edges) { options.progress ("forest", std::min (static_cast<std::size_t> (edges), most), most); };
    const DevicePool& pool = *index.devicePool ();
    if (forestFitsDevices (pool, n, K, index.getOptions ().device_memory)) { // the CUDA backend's forest, the rows uploaded to the devices
      DeviceKnnResult dg;
      dg.n_queries = n;
      dg.k = kg;
      dg.parts.resize (pool.size ());
      const std::vector<Range> ranges = pool.split (n);
      pool.run ([&] (std::size_t d) {
        DeviceKnnResult::Part& p = dg.parts[d];
        p.pool_index = d;
        p.stream = pool.stream (d);
        p.queries = ranges[d];
        p.indices.reserve (pool.device (d), std::max<std::size_t> (1, ranges[d].size () * K));
        if (ranges[d].size ())
          detail::copyStaged (p.indices.data (), nbr.data () + ranges[d].begin * K, ranges[d].size () * K * sizeof (std::int32_t), p.stream);
      });
      detail::boruvkaCuda (pool, g, dg, vp, out, nullptr, nullptr, round_done);
    } else {
      detail::boruvkaCpu (pool, g, vp, out, round_done);
    }
    flip = std::move (out.flip);
    component = std::move (out.comp);
    forest = std::move (out.forest);
    result.rounds = out.rounds;
    result.tree_edges = static_cast<std::size_t> (out.tree_edges);
    counts[0] = static_cast<std::uint64_t> (out.valid);
    counts[1] = static_cast<std::uint64_t> (out.flipped);
  } else {
    SpatialGraph sg = spatialGraph (index, xyz, normals, ns, rows, kg);
    if (comm.anyRank (sg.n * K >= (std::size_t (1) << 32) || sg.n + sg.gx->ghostCount () >= (std::size_t (1) << 31)))
      throw InvalidArgument ("pcl_multigpu: partitionedOrientNormals supports fewer than 2^32 graph edges and 2^31 points a rank");
    const double t_move = detail::nowMs () - t0;
    SpatialOrientation so = boruvkaAcrossRanks (comm, sg, kg, options, vp, most);
    // Each point's flip and component back to the share it came from, in that share's order.
    backToShares (comm, sg, so.flip.data (), flip);
    backToShares (comm, sg, so.comp.data (), component);
    forest = std::move (so.forest);
    std::sort (forest.begin (), forest.end ());
    result.rounds = so.rounds;
    result.tree_edges = static_cast<std::size_t> (so.tree_edges);
    counts[0] = so.valid;
    counts[1] = so.flipped;
    detail::trace ("partitionedOrientNormals: the points moved to their partitions' ranks and renumbered in %.1f ms", t_move);
  }
  if (comm.size () > 1) comm.allreduceSum (counts, 2);
#pragma omp parallel for schedule(static)
  for (std::int64_t x = 0; x < static_cast<std::int64_t> (n); ++x)
    if (flip[static_cast<std::size_t> (x)])
      for (std::size_t a = 0; a < 3; ++a) normals[ns * static_cast<std::size_t> (x) + a] = -normals[ns * static_cast<std::size_t> (x) + a];
  result.valid = static_cast<std::size_t> (counts[0]);
  result.flipped_count = static_cast<std::size_t> (counts[1]);
  result.components = result.valid - result.tree_edges;
  if (options.per_point) {
    result.flipped = std::move (flip);
    result.component = std::move (component);
    result.forest = std::move (forest);
  }
  result.mst_ms = detail::nowMs () - t0;
  if (options.progress) options.progress ("forest", most, most);
  detail::trace ("partitionedOrientNormals: %d rounds, forest %.1f ms", result.rounds, result.mst_ms);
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
