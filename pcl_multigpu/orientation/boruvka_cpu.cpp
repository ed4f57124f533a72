// Borůvka on the CPU backend: the steps of boruvka_kernel.h in OpenMP loops, atomics for the minima.
#include <algorithm>
#include <atomic>
#include <vector>

#include "pcl_multigpu/orientation/boruvka_backend.h"
#include "pcl_multigpu/runtime/host_parallel.h"

namespace pcl {
namespace multigpu {
namespace detail {

namespace {

/** \brief Each edge's weight bits once (~0: no edge); the rounds then read 4 bytes an edge. */
std::vector<std::uint32_t>
edgeWeights (const OrientGraph& g, std::int64_t m)
{
  std::vector<std::uint32_t> w (static_cast<std::size_t> (m));
#pragma omp parallel for schedule(static)
  for (std::int64_t e = 0; e < m; ++e) {
    std::int64_t u, v;
    w[e] = g.edge (e, u, v) ? static_cast<std::uint32_t> (g.key (e, u, v) >> 32) : ~0u;
  }
  return w;
}

/** \brief best[c]: the key of the lightest outgoing edge of every component c (kNoEdge: none). Each
 *  logical device takes a range of the edges. Every edge every round: on the CPU that measured faster
 *  than the CUDA backend's lists of the edges left between components (1.31 s against 1.53-1.73 s for the
 *  forest of 1M points on 2 cores: the list's gathers cost more than the skipped edges; on the GPU the
 *  lists halve the edge passes). */
void
lightestEdges (const DevicePool& pool, const OrientGraph& g, const std::vector<Range>& edge_ranges, const std::vector<std::uint32_t>& w,
               const std::vector<std::int32_t>& comp, std::vector<std::atomic<std::uint64_t>>& best)
{
  const std::int64_t n = g.n;
#pragma omp parallel for schedule(static)
  for (std::int64_t x = 0; x < n; ++x) best[x].store (kNoEdge, std::memory_order_relaxed);
  pool.run ([&] (std::size_t d) {
    const Range r = edge_ranges[d];
#pragma omp parallel for schedule(static) num_threads(pool.cpuThreads (d))
    for (std::int64_t e = static_cast<std::int64_t> (r.begin); e < static_cast<std::int64_t> (r.end); ++e) {
      const std::uint32_t wb = w[e];
      if (wb == ~0u) continue;
      const std::int32_t cu = comp[e / g.k], cv = comp[g.nbr[e]];
      if (cu == cv) continue;
      const std::uint64_t key = (static_cast<std::uint64_t> (wb) << 32) | static_cast<std::uint32_t> (e);
      atomicMin (best[cu], key);
      atomicMin (best[cv], key);
    }
  });
}

/** \brief Every component hooked onto the one across its lightest edge, with the orientation parity
 *  across it (rel); the number of hooks. */
std::int64_t
hookComponents (const OrientGraph& g, const std::vector<std::int32_t>& comp, const std::vector<std::atomic<std::uint64_t>>& best,
                const std::vector<std::uint8_t>& par, std::vector<std::int32_t>& hook, std::vector<std::uint8_t>& rel)
{
  const std::int64_t n = g.n;
  std::int64_t hooks = 0;
#pragma omp parallel for schedule(static) reduction(+ : hooks)
  for (std::int64_t c = 0; c < n; ++c) {
    hook[c] = static_cast<std::int32_t> (c);
    rel[c] = 0;
    if (comp[c] != c) continue;
    const std::uint64_t key = best[c].load (std::memory_order_relaxed);
    if (key == kNoEdge) continue;
    const std::int64_t e = static_cast<std::int64_t> (key & 0xffffffffu);
    std::int64_t u, v;
    g.edge (e, u, v);
    const std::int32_t other = comp[u] == c ? comp[v] : comp[u];
    hook[c] = other;
    rel[c] = static_cast<std::uint8_t> (g.disagree (u, v) ^ par[u] ^ par[v]);
    ++hooks;
  }
  return hooks;
}

/** \brief hook2, rel2: the hooks with, of a mutual pair (both chose the same edge), the smaller id left a
 *  root; every hook left is a tree edge. */
void
breakMutualPairs (const std::vector<std::int32_t>& hook, const std::vector<std::uint8_t>& rel, std::vector<std::int32_t>& hook2,
                  std::vector<std::uint8_t>& rel2)
{
  const std::int64_t n = static_cast<std::int64_t> (hook.size ());
#pragma omp parallel for schedule(static)
  for (std::int64_t c = 0; c < n; ++c) {
    hook2[c] = hook[c];
    rel2[c] = rel[c];
    if (hook[c] != c && hook[hook[c]] == c && c < hook[c]) {
      hook2[c] = static_cast<std::int32_t> (c);
      rel2[c] = 0;
    }
  }
}

/** \brief The round's tree edges counted, and their keys kept in the forest (per_point only). */
void
recordTreeEdges (const std::vector<std::int32_t>& hook2, const std::vector<std::atomic<std::uint64_t>>& best, BoruvkaOutput& out)
{
  const std::int64_t n = static_cast<std::int64_t> (hook2.size ());
  for (std::int64_t c = 0; c < n; ++c)
    if (hook2[c] != c) {
      ++out.tree_edges;
      if (out.per_point) out.forest.push_back (best[c].load (std::memory_order_relaxed));
    }
}

/** \brief Pointer jumping over the hooks, composing the parities, until every component points at its
 *  root: hook2, rel2 then hold each component's root and its parity to it. */
void
jumpToRoots (std::vector<std::int32_t>& hook, std::vector<std::uint8_t>& rel, std::vector<std::int32_t>& hook2, std::vector<std::uint8_t>& rel2)
{
  const std::int64_t n = static_cast<std::int64_t> (hook.size ());
  for (bool changed = true; changed;) {
    changed = false;
#pragma omp parallel for schedule(static) reduction(|| : changed)
    for (std::int64_t c = 0; c < n; ++c) {
      const std::int32_t h = hook2[c];
      hook[c] = hook2[h];
      rel[c] = rel2[c] ^ (h != c ? rel2[h] : 0);
      changed = changed || hook[c] != h;
    }
    std::swap (hook, hook2);
    std::swap (rel, rel2);
  }
}

/** \brief Every valid point moved to its component's root, its parity composed with the root's. */
void
relabel (const std::vector<std::int32_t>& root, const std::vector<std::uint8_t>& root_rel, std::vector<std::int32_t>& comp,
         std::vector<std::uint8_t>& par)
{
  const std::int64_t n = static_cast<std::int64_t> (comp.size ());
#pragma omp parallel for schedule(static)
  for (std::int64_t x = 0; x < n; ++x) {
    const std::int32_t c = comp[x];
    if (c < 0) continue;
    par[x] ^= root_rel[c];
    comp[x] = root[c];
  }
}

/** \brief out.flip from the parities: one anchor per component (best[] reused for the anchor keys) fixes
 *  its sign. */
void
orientComponents (const OrientGraph& g, const float* vp, const std::vector<std::int32_t>& comp, const std::vector<std::uint8_t>& par,
                  std::vector<std::atomic<std::uint64_t>>& best, BoruvkaOutput& out)
{
  const std::int64_t n = g.n;
#pragma omp parallel for schedule(static)
  for (std::int64_t x = 0; x < n; ++x) best[x].store (0, std::memory_order_relaxed);
#pragma omp parallel for schedule(static)
  for (std::int64_t x = 0; x < n; ++x)
    if (comp[x] >= 0) atomicMax (best[comp[x]], anchorKey (g, x, vp));
  out.flip.assign (static_cast<std::size_t> (n), 0);
#pragma omp parallel for schedule(static)
  for (std::int64_t x = 0; x < n; ++x) {
    if (comp[x] < 0) continue;
    const std::int64_t a = anchorNode (best[comp[x]].load (std::memory_order_relaxed));
    const std::uint8_t s = static_cast<std::uint8_t> (par[a] ^ (anchorWrong (g, a, vp) ? 1 : 0));
    out.flip[x] = static_cast<std::uint8_t> (par[x] ^ s);
  }
}

/** \brief out.valid and out.flipped: the points in a component, and those flipped. */
void
countValidFlipped (const std::vector<std::int32_t>& comp, BoruvkaOutput& out)
{
  const std::int64_t n = static_cast<std::int64_t> (comp.size ());
  std::int64_t valid = 0, flipped = 0;
#pragma omp parallel for schedule(static) reduction(+ : valid, flipped)
  for (std::int64_t x = 0; x < n; ++x) {
    valid += comp[x] >= 0;
    flipped += out.flip[x];
  }
  out.valid = valid;
  out.flipped = flipped;
}

} // namespace

void
boruvkaCpu (const DevicePool& pool, const OrientGraph& g, const float* vp, BoruvkaOutput& out, const BoruvkaRoundDone& round_done)
{
  const std::int64_t n = g.n, m = g.n * g.k;
  std::vector<std::int32_t>& comp = out.comp;
  comp.resize (static_cast<std::size_t> (n));
  std::vector<std::uint8_t> par (static_cast<std::size_t> (n), 0), rel (static_cast<std::size_t> (n), 0), rel2 (static_cast<std::size_t> (n));
  std::vector<std::int32_t> hook (static_cast<std::size_t> (n)), hook2 (static_cast<std::size_t> (n));
  std::vector<std::atomic<std::uint64_t>> best (static_cast<std::size_t> (n));
#pragma omp parallel for schedule(static)
  for (std::int64_t x = 0; x < n; ++x) comp[x] = g.valid (x) ? static_cast<std::int32_t> (x) : -1;
  out.forest.clear ();
  const std::vector<Range> edge_ranges = pool.split (static_cast<std::size_t> (m));
  const std::vector<std::uint32_t> w = edgeWeights (g, m);
  out.rounds = 0;
  out.tree_edges = 0;
  for (;;) {
    lightestEdges (pool, g, edge_ranges, w, comp, best);
    if (hookComponents (g, comp, best, par, hook, rel) == 0) break;
    ++out.rounds;
    breakMutualPairs (hook, rel, hook2, rel2);
    recordTreeEdges (hook2, best, out);
    jumpToRoots (hook, rel, hook2, rel2);
    relabel (hook2, rel2, comp, par);
    if (round_done) round_done (out.tree_edges);
  }
  orientComponents (g, vp, comp, par, best, out);
  countValidFlipped (comp, out);
  std::sort (out.forest.begin (), out.forest.end ());
  if (!out.per_point) std::vector<std::int32_t> ().swap (out.comp);
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
