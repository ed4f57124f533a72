// Borůvka on the CPU backend: the steps of boruvka_kernel.h in OpenMP loops, atomics for the minima.
#include <algorithm>
#include <atomic>
#include <omp.h>
#include <vector>

#include "pcl_multigpu/orientation/boruvka_backend.h"

namespace pcl {
namespace multigpu {
namespace detail {

namespace {
inline void
atomicMin (std::atomic<std::uint64_t>& a, std::uint64_t v)
{
  std::uint64_t cur = a.load (std::memory_order_relaxed);
  while (v < cur && !a.compare_exchange_weak (cur, v, std::memory_order_relaxed)) {
  }
}
inline void
atomicMax (std::atomic<std::uint64_t>& a, std::uint64_t v)
{
  std::uint64_t cur = a.load (std::memory_order_relaxed);
  while (v > cur && !a.compare_exchange_weak (cur, v, std::memory_order_relaxed)) {
  }
}
} // namespace

void
boruvkaCpu (const DevicePool& pool, const OrientGraph& g, const float* vp, BoruvkaOutput& out)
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
  // Each edge's weight bits once (~0: no edge); the rounds then read 4 bytes an edge.
  std::vector<std::uint32_t> w (static_cast<std::size_t> (m));
#pragma omp parallel for schedule(static)
  for (std::int64_t e = 0; e < m; ++e) {
    std::int64_t u, v;
    w[e] = g.edge (e, u, v) ? static_cast<std::uint32_t> (g.key (e, u, v) >> 32) : ~0u;
  }
  // Per logical device, its edges still between two components (in order; all of its range at first).
  std::vector<std::vector<std::uint32_t>> live (edge_ranges.size ());
  std::vector<bool> listed (edge_ranges.size (), false);
  out.rounds = 0;
  out.tree_edges = 0;
  for (;;) {
#pragma omp parallel for schedule(static)
    for (std::int64_t x = 0; x < n; ++x) best[x].store (kNoEdge, std::memory_order_relaxed);
    // Lightest outgoing edge of every component: each logical device takes a range of the edges. From
    // the second round on the pass also lists the edges it finds between two components (the next round
    // reads only those: one round stale, as on CUDA, see boruvka_cuda.cu's edgeKernel).
    const bool write = out.rounds > 0;
    pool.run ([&] (std::size_t d) {
      const Range r = edge_ranges[d];
      auto visit = [&] (std::int64_t e) {
        const std::uint32_t wb = w[e];
        if (wb == ~0u) return false;
        const std::int32_t cu = comp[e / g.k], cv = comp[g.nbr[e]];
        if (cu == cv) return false;
        const std::uint64_t key = (static_cast<std::uint64_t> (wb) << 32) | static_cast<std::uint32_t> (e);
        atomicMin (best[cu], key);
        atomicMin (best[cv], key);
        return true;
      };
      const std::vector<std::uint32_t>& in = live[d];
      const std::int64_t count = listed[d] ? static_cast<std::int64_t> (in.size ()) : static_cast<std::int64_t> (r.size ());
      const int threads = pool.cpuThreads (d);
      std::vector<std::vector<std::uint32_t>> kept (write ? static_cast<std::size_t> (threads) : 0);
#pragma omp parallel num_threads(threads)
      {
        std::vector<std::uint32_t>* mine = write ? &kept[static_cast<std::size_t> (omp_get_thread_num ())] : nullptr;
#pragma omp for schedule(static)
        for (std::int64_t i = 0; i < count; ++i) {
          const std::int64_t e = listed[d] ? static_cast<std::int64_t> (in[static_cast<std::size_t> (i)]) : static_cast<std::int64_t> (r.begin) + i;
          if (visit (e) && mine) mine->push_back (static_cast<std::uint32_t> (e));
        }
      }
      if (!write) return;
      std::vector<std::uint32_t> next; // the threads' lists in their order (static schedule: the edges' order)
      std::size_t total = 0;
      for (const auto& t : kept) total += t.size ();
      next.reserve (total);
      for (const auto& t : kept) next.insert (next.end (), t.begin (), t.end ());
      live[d].swap (next);
      listed[d] = true;
    });
    // Hook every component onto the one across its lightest edge, with the orientation parity across it.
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
    if (hooks == 0) break;
    ++out.rounds;
    // Of a mutual pair (both chose the same edge), the smaller id stays a root; every hook left is a tree edge.
#pragma omp parallel for schedule(static)
    for (std::int64_t c = 0; c < n; ++c) {
      hook2[c] = hook[c];
      rel2[c] = rel[c];
      if (hook[c] != c && hook[hook[c]] == c && c < hook[c]) {
        hook2[c] = static_cast<std::int32_t> (c);
        rel2[c] = 0;
      }
    }
    for (std::int64_t c = 0; c < n; ++c)
      if (hook2[c] != c) {
        ++out.tree_edges;
        if (out.per_point) out.forest.push_back (best[c].load (std::memory_order_relaxed));
      }
    // Pointer jumping over the hooks, composing the parities, until every component points at its root.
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
#pragma omp parallel for schedule(static)
    for (std::int64_t x = 0; x < n; ++x) {
      const std::int32_t c = comp[x];
      if (c < 0) continue;
      par[x] ^= rel2[c];
      comp[x] = hook2[c];
    }
  }
  // One anchor per component fixes its sign.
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
  std::int64_t valid = 0, flipped = 0;
#pragma omp parallel for schedule(static) reduction(+ : valid, flipped)
  for (std::int64_t x = 0; x < n; ++x) {
    valid += comp[x] >= 0;
    flipped += out.flip[x];
  }
  out.valid = valid;
  out.flipped = flipped;
  std::sort (out.forest.begin (), out.forest.end ());
  if (!out.per_point) std::vector<std::int32_t> ().swap (out.comp);
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
