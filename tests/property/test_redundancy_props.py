"""Property tests (hypothesis) for the redundancy package: the augmentation always reaches κ and contains
its input, the lower bound never exceeds what was added, an augmentation flagged optimal equals the
integer-program optimum, Algorithm 1's audit is truthful, and the
fast connectivity figures agree with networkx / brute force."""

from __future__ import annotations

import itertools

import networkx as nx
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from itsobs_mesh import redundancy as R

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def graphs(draw, min_n: int = 2, max_n: int = 9):
    n = draw(st.integers(min_n, max_n))
    directed = draw(st.booleans())
    nodes = [f"av{i}" for i in range(n)]
    pairs = [(u, v) for u in nodes for v in nodes if u != v and (directed or u < v)]
    chosen = draw(st.lists(st.sampled_from(pairs), unique=True, max_size=len(pairs))) if pairs else []
    G = nx.DiGraph() if directed else nx.Graph()
    G.add_nodes_from(nodes)
    G.add_edges_from(chosen)
    return G


def _connected(H):
    return H.number_of_nodes() > 0 and (nx.is_strongly_connected(H) if H.is_directed() else nx.is_connected(H))


def nx_lambda(G) -> int:
    return nx.edge_connectivity(G) if len(G) >= 2 and _connected(G) else 0


def brute_kappa(G) -> int:
    n = len(G)
    if n < 2 or not _connected(G):
        return 0
    for s in range(1, n - 1):
        for S in itertools.combinations(G, s):
            H = G.copy()
            H.remove_nodes_from(S)
            if not _connected(H):
                return s
    return n - 1


@SETTINGS
@given(graphs(), st.integers(1, 3), st.integers(0, 3))
def test_augmentation_reaches_kappa_and_contains_input(G, k, seed):
    if len(G) < k + 1:
        return
    res = R.augment(G, k, seed=seed)
    H = res.apply(G)
    assert all(H.has_edge(u, v) for u, v in G.edges())
    assert nx_lambda(H) >= k
    assert res.kappa_reached == nx_lambda(H)
    assert 0 <= res.lower_bound <= res.n_added
    assert len(set(res.added_links)) == res.n_added


@st.composite
def random_digraphs(draw, min_n: int = 6, max_n: int = 16):
    """Sparse random directed networks (G(n, 3/n)), where splitting-off at κ = 3 is often one arc above the optimum."""
    n = draw(st.integers(min_n, max_n))
    G = nx.gnp_random_graph(n, 3.0 / n, seed=draw(st.integers(0, 10_000)), directed=True)
    return nx.relabel_nodes(G, {i: f"v{i}" for i in G})


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(graphs(min_n=4), random_digraphs()), st.integers(1, 4), st.booleans())
def test_augmentation_reaches_kappa_never_beats_the_bound_and_optimal_means_the_ilp_optimum(G, k, splitting_only):
    """With or without the integer program (``optimum_limit=0``: splitting-off alone), the result
    reaches κ, adds at least the proven lower bound, and when it says ``optimal`` it has exactly
    as many links as the integer-program optimum; small networks are always decided optimal."""
    if len(G) < k + 1:
        return
    res = R.augment(G, k, optimum_limit=0 if splitting_only else 60)
    H = res.apply(G)
    assert nx_lambda(H) >= k and res.reached
    assert res.n_added >= res.lower_bound and res.gap_to_bound == res.n_added - res.lower_bound
    opt = R.optimal_augmentation(G, k)
    assert opt.n_added >= res.lower_bound  # the bound holds for the optimum too
    assert res.n_added >= opt.n_added
    if res.optimal:
        assert res.n_added == opt.n_added
    if not splitting_only:
        assert res.optimal and res.n_added == opt.n_added


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graphs(max_n=7), st.integers(1, 3))
def test_node_augmentation_reaches_kappa(G, k):
    if len(G) < k + 1:
        return
    res = R.augment(G, k, nodes=True)
    H = res.apply(G)
    assert brute_kappa(H) >= k and res.kappa_reached == brute_kappa(H)
    assert res.lower_bound <= res.n_added


@SETTINGS
@given(graphs(), st.integers(1, 3), st.integers(0, 5))
def test_algorithm1_audit_is_truthful(G, k, seed):
    res = R.paper_algorithm1(G, k, seed=seed)
    H = res.apply(G)
    a = res.audit
    assert a.contains_input
    assert a.link_connectivity_before == nx_lambda(G)
    assert a.link_connectivity_after == nx_lambda(H) == res.kappa_reached
    assert a.reached_link == (nx_lambda(H) >= k)
    kap = brute_kappa(H)
    assert a.node_connectivity_after == kap
    assert a.reached_node == (kap >= k and len(H) >= k + 1)
    assert (not a.shortfalls) == (a.reached_link and a.reached_node)
    assert res.lower_bound <= R.augment(G, k).n_added if len(G) >= k + 1 else True


@SETTINGS
@given(graphs())
def test_connectivity_figures_agree(G):
    assert R.link_connectivity(G) == nx_lambda(G)
    kap = brute_kappa(G)
    assert R.node_connectivity(G) == kap
    assert R.node_connectivity(G) <= R.link_connectivity(G) or len(G) < 2  # Whitney
    for k in (1, 2, 3):
        assert R.is_k_link_connected(G, k) == (nx_lambda(G) >= k)


@SETTINGS
@given(graphs(min_n=3))
def test_strong_bridges_are_exactly_the_single_link_cuts(G):
    count = nx.number_strongly_connected_components if G.is_directed() else nx.number_connected_components
    c0 = count(G)
    expect = set()
    for e in G.edges():
        H = G.copy()
        H.remove_edge(*e)
        if count(H) > c0:
            expect.add(e if G.is_directed() else tuple(sorted(e)))
    got = {e if G.is_directed() else tuple(sorted(e)) for e in R.strong_bridges(G)}
    assert got == expect


class _NoTightSets:
    """A minimal extension whose tight sets are not a subpartition: the bound falls back to packed cuts."""

    def tight_sets(self, in_side: bool):
        return None


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graphs(max_n=7), st.integers(1, 3))
def test_the_packed_cut_fallback_bound_is_a_true_certificate(G, k):
    """The fallback (closest minimum cuts, packed disjointly) names disjoint AV sets whose deficiencies,
    recomputed from the graph, give its value, and never exceeds the optimum."""
    from itsobs_mesh.redundancy.flows import _IG
    from itsobs_mesh.redundancy.lower_bound import _bound

    lb = _bound(_IG(G), k, _NoTightSets())
    if len(G) < 2:
        assert lb.value == 0
        return
    for sets, entering in ((lb.in_sets, True), (lb.out_sets, False)):
        members = [v for X, _ in sets for v in X]
        assert len(members) == len(set(members)), "the sets are disjoint"
        for X, d in sets:
            inside = set(X)
            if entering:
                cut = sum(1 for u, v in G.edges() if v in inside and u not in inside)
                if not G.is_directed():
                    cut += sum(1 for u, v in G.edges() if u in inside and v not in inside)
            else:
                cut = sum(1 for u, v in G.edges() if u in inside and v not in inside)
            assert d == k - cut > 0
    if len(G) >= k + 1:
        assert lb.value <= R.optimal_augmentation(G, k).n_added
    if "packed" in lb.reason:
        assert lb.value == lb.subpartition_bound
