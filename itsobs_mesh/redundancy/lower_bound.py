"""A proven lower bound on the links any augmentation to λ ≥ κ must add.

For any family {X_i} of pairwise disjoint non-empty proper subsets of the AVs, every augmentation
reaching λ ≥ κ adds at least Σ_i max(0, κ − ρ(X_i)) arcs entering them (ρ = in-degree of the set)
and Σ_i max(0, κ − δ(X_i)) arcs leaving them; in an undirected network one new link serves at most
two sets, so the bound is ⌈Σ_i max(0, κ − d(X_i)) / 2⌉, and at least (#components − 1).  Frank
(1992) proved that the maximum over subpartitions is the optimum for directed multigraphs (all κ;
Eswaran–Tarjan is κ = 1) and for undirected multigraphs with κ ≥ 2; in a *simple* graph (at most
one link per AV pair, as here) the optimum can be higher.  The certificate we report is
elementary: a subpartition whose deficiencies we recompute from the graph.  We get it from a
minimal extension (``extension.py``): its maximal tight sets are disjoint and their deficiencies
sum to d(s); if that check fails we fall back to closest minimum cuts packed disjointly.
"""

from __future__ import annotations

import math
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

import networkx as nx
import numpy as np
import scipy.sparse as sp

from itsobs_mesh.redundancy.connectivity import (
    _clean,
    _deficient_link_sets,
)
from itsobs_mesh.redundancy.extension import (
    _Ext,
    _minimal_extension,
)
from itsobs_mesh.redundancy.flows import (
    _IG,
    _check_kappa,
    _dfs_positions,
    _reach,
)


@dataclass(frozen=True)
class LowerBound:
    """A proven lower bound on the number of links any κ-link augmentation must add.

    ``in_sets``/``out_sets`` are the disjoint AV sets with their in-/out-deficiency that prove
    it (undirected: ``in_sets`` only, deficiency of d(X)); ``reason`` names the bound that won.
    """

    kappa: int
    value: int
    subpartition_bound: int
    degree_bound: int
    component_bound: int
    in_sets: tuple[tuple[tuple[Hashable, ...], int], ...]
    out_sets: tuple[tuple[tuple[Hashable, ...], int], ...]
    reason: str

    def to_json(self) -> dict[str, Any]:
        return {
            "kappa": self.kappa,
            "value": self.value,
            "subpartition_bound": self.subpartition_bound,
            "degree_bound": self.degree_bound,
            "component_bound": self.component_bound,
            "reason": self.reason,
            "in_sets": [[list(s), d] for s, d in self.in_sets],
            "out_sets": [[list(s), d] for s, d in self.out_sets],
        }


def _pack(sets: list[tuple[frozenset[int], int, int]]) -> list[tuple[frozenset[int], int]]:
    """Disjoint subfamily with large total deficiency (exact on laminar families).

    Sets are taken smallest first; a set overlapping chosen ones replaces them when it contains
    all of them and has a larger deficiency than their sum.
    """
    uniq: dict[frozenset[int], int] = {}
    for X, d, _ in sets:
        if X and d > uniq.get(X, 0):
            uniq[X] = d
    chosen: dict[int, tuple[frozenset[int], int]] = {}
    owner: dict[int, int] = {}
    nid = 0
    for X, d in sorted(uniq.items(), key=lambda t: (len(t[0]), -t[1], min(t[0]))):
        hit = {owner[v] for v in X if v in owner}
        if not hit:
            chosen[nid] = (X, d)
            for v in X:
                owner[v] = nid
            nid += 1
            continue
        if all(chosen[h][0] <= X for h in hit) and d > sum(chosen[h][1] for h in hit):
            for h in hit:
                for v in chosen[h][0]:
                    del owner[v]
                del chosen[h]
            chosen[nid] = (X, d)
            for v in X:
                owner[v] = nid
            nid += 1
    return list(chosen.values())


def _far_root(g: _IG, root: int) -> int:
    """An AV far from ``root`` in the underlying undirected graph (another root for the bound)."""
    if g.n < 2:
        return root
    r, c = g.arcs()
    A = sp.csr_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(g.n, g.n))
    A = (A + A.T).tocsr()
    order = _reach(A, root)
    if len(order) < g.n:  # disconnected: pick an AV of another component
        seen = set(int(x) for x in order)
        return next(v for v in range(g.n) if v not in seen)
    return int(order[-1])


def _component_bound(g: _IG, k: int) -> int:
    n = g.n
    if n < 2:
        return 0
    r, c = g.arcs()
    A = sp.csr_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(n, n))
    if not g.directed:
        nc = int(sp.csgraph.connected_components(A, directed=False, return_labels=False))
        if nc <= 1:
            return 0
        return max(nc - 1, math.ceil(k * nc / 2))
    nc, lab = sp.csgraph.connected_components(A, directed=True, connection="strong")
    if nc <= 1:
        return 0
    has_in = np.zeros(nc, dtype=bool)
    has_out = np.zeros(nc, dtype=bool)
    cross = lab[r] != lab[c]
    has_out[lab[r[cross]]] = True
    has_in[lab[c[cross]]] = True
    return k * max(int((~has_in).sum()), int((~has_out).sum()))


def _packed_families(g: _IG, k: int) -> tuple[list[tuple[frozenset[int], int]], list[tuple[frozenset[int], int]]]:
    """Deficient in-/out-sets from closest minimum cuts at two far-apart roots (and the singletons),
    packed disjointly; the out-family is empty for an undirected network."""
    n = g.n
    r0 = 0
    ins: list[tuple[frozenset[int], int, int]] = []
    outs: list[tuple[frozenset[int], int, int]] = []
    for r in dict.fromkeys((r0, _far_root(g, r0))):
        a, b = _deficient_link_sets(g, k, r)
        ins += _clean(a, n)
        outs += _clean(b, n)
    # singletons: always valid members, cheap, and sometimes missed by closest-cut sets
    for v in range(n):
        if len(g.inn[v]) < k:
            ins.append((frozenset([v]), k - len(g.inn[v]), v))
        if g.directed and len(g.out[v]) < k:
            outs.append((frozenset([v]), k - len(g.out[v]), v))
    return _pack(ins), (_pack(outs) if g.directed else [])


def _certified(
    g: _IG, k: int, sets: list[frozenset[int]] | None, in_side: bool
) -> list[tuple[frozenset[int], int]] | None:
    if sets is None:
        return None
    seen: set[int] = set()
    fam = []
    for X in sets:
        if seen & X:
            return None
        seen |= X
        across = g.inn if in_side else g.out
        d = sum(1 for v in X for u in across[v] if u not in X)
        if d < k:
            fam.append((X, k - d))
    return fam


def _named(g: _IG, fam: list[tuple[frozenset[int], int]]) -> tuple[tuple[tuple[Hashable, ...], int], ...]:
    return tuple(
        sorted(
            ((tuple(sorted((g.nodes[i] for i in X), key=str)), d) for X, d in fam),
            key=lambda t: [str(x) for x in t[0]],
        )
    )


def _bound(g: _IG, k: int, ext: "_Ext") -> LowerBound:
    """The proven lower bound: the maximal tight sets of a minimal extension when they form a
    subpartition (they do, by Frank's theorem, so the bound is then the optimum for directed
    graphs and undirected κ ≥ 2), else closest-min-cut sets packed disjointly."""
    n = g.n
    if n < 2:
        return LowerBound(k, 0, 0, 0, 0, (), (), "fewer than two AVs")
    fam_in = _certified(g, k, ext.tight_sets(True), True)
    fam_out = _certified(g, k, ext.tight_sets(False), False) if g.directed else []
    how = "maximal tight sets of a minimal extension (Frank)"
    if fam_in is None or fam_out is None:
        packed_in, packed_out = _packed_families(g, k)
        fam_in = packed_in if fam_in is None else fam_in
        fam_out = packed_out if fam_out is None else fam_out
        how = "closest minimum cuts, packed disjointly"
    s_in = sum(d for _, d in fam_in)
    s_out = sum(d for _, d in fam_out)
    if g.directed:
        sub = max(s_in, s_out)
        deg = max(sum(max(0, k - len(g.inn[v])) for v in range(n)), sum(max(0, k - len(g.out[v])) for v in range(n)))
    else:
        sub = math.ceil(s_in / 2)
        deg = math.ceil(sum(max(0, k - len(g.out[v])) for v in range(n)) / 2)
    comp = _component_bound(g, k)
    value = max(sub, deg, comp)
    if value == 0:
        reason = "already k-link-connected"
    elif value == sub:
        reason = "subpartition: " + how
    elif value == deg:
        reason = "degree deficiency"
    else:
        reason = "components"
    return LowerBound(
        kappa=k,
        value=value,
        subpartition_bound=sub,
        degree_bound=deg,
        component_bound=comp,
        in_sets=_named(g, fam_in),
        out_sets=_named(g, fam_out) if g.directed else (),
        reason=reason,
    )


def augmentation_lower_bound(G: nx.Graph, kappa: int) -> LowerBound:
    """A proven lower bound on the links any augmentation to λ ≥ κ must add (see module doc)."""
    kappa = _check_kappa(kappa)
    g = _IG(G)
    return _bound(g, kappa, _minimal_extension(g, kappa, _dfs_positions(g)))
