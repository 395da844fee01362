"""VesselTree: the LCA planner against networkx, Dijkstra on loops, validation, spatial queries."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
from scipy.spatial import cKDTree

from vp3d.errors import InputError
from vp3d.tree import VesselTree

# ---------------------------------------------------------------------------- random trees
# Each generator returns parents (n,) over labels 0..n-1 with the root at 0 and parent < child;
# `_relabel` then shuffles the labels so that the root and the parent order are arbitrary.


def _recursive(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform random recursive tree: each node hangs off a uniformly chosen earlier node."""
    par = np.full(n, -1, np.int64)
    if n > 1:
        par[1:] = (rng.random(n - 1) * np.arange(1, n)).astype(np.int64)
    return par


def _deep(rng: np.random.Generator, n: int) -> np.ndarray:
    """Deep random tree: each node hangs off one of the few nodes created just before it."""
    window = int(rng.integers(1, 6))
    par = np.full(n, -1, np.int64)
    i = np.arange(1, n)
    par[1:] = i - 1 - (rng.random(n - 1) * np.minimum(window, i)).astype(np.int64)
    return par


def _caterpillar(rng: np.random.Generator, n: int) -> np.ndarray:
    """A long chain (spine) with short legs hanging off random spine nodes (a pure chain when
    the spine takes every node)."""
    spine = int(rng.integers(max(1, n // 2), n + 1))
    par = np.full(n, -1, np.int64)
    par[1:spine] = np.arange(spine - 1)
    for v in range(spine, n):
        if v > spine and rng.random() < 0.3:
            par[v] = v - 1  # a leg of length two or more
        else:
            par[v] = int(rng.integers(0, spine))
    return par


def _vessel(rng: np.random.Generator, n: int, lo: int = 20, hi: int = 200) -> np.ndarray:
    """Binary vessel-like tree: chains of lo..hi nodes between bifurcations."""
    par = np.full(n, -1, np.int64)
    tips = [0]
    v = 1
    while v < n:
        tip = tips.pop(int(rng.integers(len(tips)))) if tips else v - 1
        length = min(int(rng.integers(lo, hi + 1)), n - v)
        par[v:v + length] = np.concatenate([[tip], np.arange(v, v + length - 1)])
        v += length
        tips += [v - 1, v - 1]  # the chain ends in a bifurcation
    return par


def _star(rng: np.random.Generator, n: int) -> np.ndarray:
    """A star, or a spider (a star of chains) half of the time."""
    par = np.zeros(n, np.int64)
    par[0] = -1
    if n > 2 and rng.random() < 0.5:
        legs = int(rng.integers(2, max(3, n // 3)))
        for v in range(legs + 1, n):
            par[v] = v - legs
    return par


def _vessel_sized(rng: np.random.Generator, n: int) -> np.ndarray:
    """Vessel-like with the paper's 20..200-node chains when the tree is big enough to branch,
    and proportionally shorter chains for small trees (so that they still bifurcate)."""
    if n >= 300:
        return _vessel(rng, n)
    return _vessel(rng, n, 1, max(1, n // 8))


GENERATORS = {"recursive": _recursive, "deep": _deep, "caterpillar": _caterpillar,
              "vessel": _vessel_sized, "star": _star}


def _relabel(rng: np.random.Generator, par: np.ndarray) -> np.ndarray:
    n = len(par)
    perm = rng.permutation(n)  # old label i -> new label perm[i]
    out = np.empty(n, np.int64)
    out[perm] = np.where(par < 0, -1, perm[np.maximum(par, 0)])
    return out


def _make_tree(rng: np.random.Generator, par: np.ndarray) -> VesselTree:
    n = len(par)
    points = rng.normal(scale=50.0, size=(n, 3))
    radii = rng.uniform(0.5, 5.0, size=n)
    return VesselTree.from_arrays(points, par, radii)


def _nx_graph(par: np.ndarray) -> nx.Graph:
    child = np.flatnonzero(par >= 0)
    g = nx.Graph()
    g.add_nodes_from(range(len(par)))
    g.add_edges_from(zip(par[child].tolist(), child.tolist(), strict=True))
    return g


def _ancestor(rng: np.random.Generator, par: np.ndarray, v: int) -> int:
    """A random ancestor of v (v itself when it is the root) by climbing the parents."""
    chain = [v]
    while par[chain[-1]] >= 0:
        chain.append(int(par[chain[-1]]))
    return chain[int(rng.integers(1, len(chain)))] if len(chain) > 1 else v


def _query_pairs(rng: np.random.Generator, tree: VesselTree, par: np.ndarray,
                 n_random: int) -> list[tuple[int, int]]:
    n = len(par)
    leaves = tree.leaves
    n_children = np.bincount(par[par >= 0], minlength=n)
    expected_leaves = np.flatnonzero(n_children == 0)
    assert leaves.tolist() == expected_leaves[expected_leaves != tree.root].tolist()
    pairs = [tuple(int(x) for x in rng.integers(0, n, 2)) for _ in range(n_random)]
    v = int(rng.integers(n))
    pairs += [(v, v), (tree.root, tree.root)]
    d = int(rng.integers(n))
    anc = _ancestor(rng, par, d)
    pairs += [(anc, d), (d, anc)]                  # ancestor/descendant, both directions
    if len(leaves):
        l1, l2 = (int(x) for x in rng.choice(leaves, 2))
        pairs += [(l1, l2), (tree.root, l1), (l2, tree.root), (l1, v)]
    return pairs


def _check_paths(tree: VesselTree, g: nx.Graph, pairs: list[tuple[int, int]]) -> None:
    for a, b in pairs:
        got = tree.path(a, b)
        assert got.dtype.kind == "i"
        expected = nx.shortest_path(g, a, b)
        assert got.tolist() == expected, (a, b)


# ---------------------------------------------------------------------------- path vs networkx
N_SMALL_TREES = 1000


@pytest.mark.parametrize("block", range(4))
def test_path_matches_networkx_on_random_trees(block: int) -> None:
    """1,000 random trees of 2..2,000 nodes of mixed shapes (four blocks of 250)."""
    names = list(GENERATORS)
    per_block = N_SMALL_TREES // 4
    n_checked = 0
    for i in range(block * per_block, (block + 1) * per_block):
        rng = np.random.default_rng(1000 + i)
        name = names[i % len(names)]
        # Log-uniform sizes: mostly small, some up to 2,000 nodes.
        n = int(np.exp(rng.uniform(np.log(2), np.log(2000))))
        par = _relabel(rng, GENERATORS[name](rng, n))
        tree = _make_tree(rng, par)
        assert len(tree) == n and not tree.has_loops
        assert tree.parents.tolist() == par.tolist()
        assert tree.root == int(np.flatnonzero(par < 0)[0])
        _check_paths(tree, _nx_graph(par), _query_pairs(rng, tree, par, n_random=5))
        n_checked += 1
    assert n_checked == per_block


@pytest.mark.parametrize("name", ["recursive", "caterpillar", "vessel"])
def test_path_matches_networkx_on_100k_node_trees(name: str) -> None:
    rng = np.random.default_rng({"recursive": 1, "caterpillar": 2, "vessel": 3}[name])
    n = 100_000
    par = _relabel(rng, GENERATORS[name](rng, n))
    tree = _make_tree(rng, par)
    assert len(tree) == n
    _check_paths(tree, _nx_graph(par), _query_pairs(rng, tree, par, n_random=3))


def test_path_on_a_pure_chain_of_100k_nodes() -> None:
    """The deepest possible tree: one chain, root in the middle of the label range."""
    rng = np.random.default_rng(4)
    n = 100_000
    par = _relabel(rng, np.arange(-1, n - 1))
    tree = _make_tree(rng, par)
    order = [tree.root]
    child = np.empty(n, np.int64)
    child[par[par >= 0]] = np.flatnonzero(par >= 0)
    for _ in range(n - 1):
        order.append(int(child[order[-1]]))
    end = order[-1]
    assert tree.leaves.tolist() == [end]
    assert tree.path(tree.root, end).tolist() == order
    assert tree.path(end, tree.root).tolist() == order[::-1]
    assert tree.path(order[10], order[99_990]).tolist() == order[10:99_991]
    assert int(tree.depth[end]) == n - 1


def test_path_on_tiny_trees() -> None:
    single = VesselTree.from_arrays([[0.0, 0.0, 0.0]], [-1], [1.0])
    assert single.path(0, 0).tolist() == [0]
    assert single.leaves.tolist() == []
    assert single.lowest_common_ancestor(0, 0) == 0
    two = VesselTree.from_arrays([[0.0, 0, 0], [1.0, 0, 0]], [1, -1], [1.0, 1.0])
    assert two.root == 1
    assert two.path(0, 1).tolist() == [0, 1]
    assert two.path(1, 0).tolist() == [1, 0]
    with pytest.raises(IndexError):
        two.path(0, 2)
    with pytest.raises(IndexError):
        two.path(-1, 0)


def test_path_length_mm() -> None:
    pts = [[0.0, 0, 0], [3.0, 0, 0], [3.0, 4.0, 0]]
    tree = VesselTree.from_arrays(pts, [-1, 0, 1], [1.0, 1.0, 1.0])
    assert tree.path_length_mm(tree.path(0, 2)) == pytest.approx(7.0, abs=1e-12)
    assert tree.path_length_mm([1]) == 0.0


# ---------------------------------------------------------------------------- lowest common anc.
def test_lowest_common_ancestor_matches_networkx() -> None:
    names = list(GENERATORS)
    for i in range(40):
        rng = np.random.default_rng(5000 + i)
        n = int(rng.integers(2, 400))
        par = _relabel(rng, GENERATORS[names[i % len(names)]](rng, n))
        tree = _make_tree(rng, par)
        child = np.flatnonzero(par >= 0)
        dg = nx.DiGraph()
        dg.add_nodes_from(range(n))
        dg.add_edges_from(zip(par[child].tolist(), child.tolist(), strict=True))
        pairs = _query_pairs(rng, tree, par, n_random=6)
        for a, b in pairs:
            expected = nx.lowest_common_ancestor(dg, a, b)
            assert tree.lowest_common_ancestor(a, b) == expected, (a, b)
            path = tree.path(a, b)
            # The path runs through the LCA, its shallowest node.
            assert path[int(np.argmin(tree.depth[path]))] == expected


def test_lowest_common_ancestor_on_a_large_tree() -> None:
    rng = np.random.default_rng(6)
    n = 20_000
    par = _relabel(rng, _vessel(rng, n))
    tree = _make_tree(rng, par)
    child = np.flatnonzero(par >= 0)
    dg = nx.DiGraph(zip(par[child].tolist(), child.tolist(), strict=True))
    pairs = [tuple(int(x) for x in rng.integers(0, n, 2)) for _ in range(300)]
    expected = dict(nx.tree_all_pairs_lowest_common_ancestor(dg, root=tree.root, pairs=pairs))
    for a, b in pairs:
        assert tree.lowest_common_ancestor(a, b) == expected[(a, b)]


# ---------------------------------------------------------------------------- loops: Dijkstra
def _nx_weighted(points: np.ndarray, edges: np.ndarray) -> nx.Graph:
    g = nx.Graph()
    g.add_nodes_from(range(len(points)))
    for u, v in edges.tolist():
        g.add_edge(u, v, weight=float(np.linalg.norm(points[u] - points[v])))
    return g


def _check_dijkstra(tree: VesselTree, g: nx.Graph, pairs) -> None:
    for a, b in pairs:
        got = tree.path(a, b)
        expected = nx.dijkstra_path(g, a, b, weight="weight")
        expected_len = nx.path_weight(g, expected, weight="weight")
        assert tree.path_length_mm(got) == pytest.approx(expected_len, rel=0, abs=1e-9), (a, b)
        assert got.tolist() == expected, (a, b)


def _check_spanning_tree(tree: VesselTree, edges: np.ndarray, root: int) -> None:
    n = len(tree)
    graph_edges = {(min(u, v), max(u, v)) for u, v in edges.tolist()}
    child = np.flatnonzero(tree.parents >= 0)
    tree_edges = {(min(u, v), max(u, v)) for u, v in zip(tree.parents[child].tolist(),
                                                         child.tolist(), strict=True)}
    loop_edges = {(min(u, v), max(u, v)) for u, v in tree.loop_edges.tolist()}
    assert tree.root == root and len(child) == n - 1
    assert tree_edges <= graph_edges
    assert loop_edges == graph_edges - tree_edges
    assert len(tree.loop_edges) == len(graph_edges) - (n - 1)
    assert len(tree.edges) == len(graph_edges)


def test_from_graph_with_cycles_uses_dijkstra() -> None:
    for i in range(60):
        rng = np.random.default_rng(7000 + i)
        n = int(rng.integers(5, 600))
        par = _relabel(rng, list(GENERATORS.values())[i % len(GENERATORS)](rng, n))
        child = np.flatnonzero(par >= 0)
        edges = {(min(u, v), max(u, v))
                 for u, v in zip(par[child].tolist(), child.tolist(), strict=True)}
        n_extra = int(rng.integers(1, max(2, n // 10)))
        while n_extra:
            u, v = (int(x) for x in rng.integers(0, n, 2))
            if u != v and (min(u, v), max(u, v)) not in edges:
                edges.add((min(u, v), max(u, v)))
                n_extra -= 1
        e = np.array(sorted(edges))
        e = e[rng.permutation(len(e))]
        flip = rng.random(len(e)) < 0.5
        e[flip] = e[flip][:, ::-1]                       # either orientation
        points = rng.normal(scale=50.0, size=(n, 3))
        root = int(rng.integers(n))
        tree = VesselTree.from_graph(points, e, rng.uniform(0.5, 5, n), root=root)
        assert tree.has_loops
        _check_spanning_tree(tree, e, root)
        g = _nx_weighted(points, e)
        pairs = [tuple(int(x) for x in rng.integers(0, n, 2)) for _ in range(6)]
        pairs += [(root, int(rng.integers(n))), (3, 3)]
        _check_dijkstra(tree, g, pairs)


def _circle_of_willis(rng: np.random.Generator):
    """A ring of 6 arteries (about 12 nodes each) fed by three inflow vessels from a common
    root trunk, with six outflow branches; points jittered so that no two routes tie."""
    pts: list[np.ndarray] = []
    edges: list[tuple[int, int]] = []

    def add(p) -> int:
        pts.append(np.asarray(p, float) + rng.normal(scale=0.05, size=3))
        return len(pts) - 1

    def chain(start: int, end_xyz, k: int) -> int:
        a = pts[start]
        prev = start
        for t in np.linspace(0, 1, k + 1)[1:]:
            cur = add(a + t * (np.asarray(end_xyz, float) - a))
            edges.append((prev, cur))
            prev = cur
        return prev

    root = add([0.0, 0.0, -200.0])
    trunk = chain(root, [0.0, 0.0, -120.0], 10)
    angles = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    ring = [add([20 * np.cos(t), 20 * np.sin(t), 0.0]) for t in angles]
    edges += [(ring[j], ring[(j + 1) % len(ring)]) for j in range(len(ring))]
    for j in (0, 24, 48):                    # two carotids and the basilar
        feed = chain(trunk, [20 * np.cos(angles[j]), 20 * np.sin(angles[j]), -30.0], 15)
        edges.append((feed, ring[j]))
    outflow = []
    for j in range(6, 72, 12):               # ACA, MCA, PCA on each side
        r = ring[j]
        outflow.append(chain(r, 1.8 * pts[r] + np.array([0.0, 0.0, 20.0]), 20))
    return np.array(pts), np.array(edges), root, ring, outflow


def test_circle_of_willis_ring() -> None:
    rng = np.random.default_rng(8)
    points, edges, root, ring, outflow = _circle_of_willis(rng)
    n = len(points)
    tree = VesselTree.from_graph(points, edges, np.full(n, 1.5), root=root)
    assert tree.has_loops
    assert len(tree.loop_edges) == len(edges) - (n - 1) == 3   # ring + 3 feeders: 3 loops
    _check_spanning_tree(tree, edges, root)
    g = _nx_weighted(points, edges)
    assert set(outflow) <= set(tree.leaves.tolist())
    pairs = [(root, end) for end in outflow] + [(a, b) for a in outflow for b in outflow]
    pairs += [(ring[0], ring[36]), (ring[5], ring[60]), (ring[12], ring[12])]
    pairs += [tuple(int(x) for x in rng.integers(0, n, 2)) for _ in range(20)]
    _check_dijkstra(tree, g, pairs)
    # Across the point where the BFS fronts meet, the route runs along the ring (12 steps),
    # not down one feeder and up another as the spanning tree alone would.
    a, b = ring[30], ring[42]
    assert tree.path(a, b).tolist() == ring[30:43]
    child = np.flatnonzero(tree.parents >= 0)
    spanning = nx.Graph(zip(tree.parents[child].tolist(), child.tolist(), strict=True))
    assert len(nx.shortest_path(spanning, a, b)) > 13


def test_from_graph_without_loops_matches_from_arrays() -> None:
    rng = np.random.default_rng(9)
    n = 300
    par = _relabel(rng, _vessel(rng, n, 5, 30))
    child = np.flatnonzero(par >= 0)
    e = np.stack([child, par[child]], axis=1)
    e = np.concatenate([e, e[:20, ::-1], e[:5]])           # duplicates in both orientations
    points = rng.normal(scale=50.0, size=(n, 3))
    root = int(np.flatnonzero(par < 0)[0])
    tree = VesselTree.from_graph(points, e, np.ones(n), root=root)
    assert not tree.has_loops
    assert tree.loop_edges.shape == (0, 2)
    assert tree.parents.tolist() == par.tolist()
    g = _nx_graph(par)
    _check_paths(tree, g, _query_pairs(rng, tree, par, n_random=20))


def test_from_graph_rerooted_tree() -> None:
    """Rooting the same tree at another node flips the parents along the way."""
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 1, 0], [2, -1, 0]])
    e = [(0, 1), (1, 2), (2, 3), (2, 4)]
    tree = VesselTree.from_graph(pts, e, np.ones(5), root=3)
    assert tree.parents.tolist() == [1, 2, 3, -1, 2]
    assert tree.path(0, 4).tolist() == [0, 1, 2, 4]
    assert tree.leaves.tolist() == [0, 4]


# ---------------------------------------------------------------------------- validation
P3 = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
R3 = np.ones(3)


def _raises(field: str, fn, *args, **kwargs) -> InputError:
    with pytest.raises(InputError) as info:
        fn(*args, **kwargs)
    assert info.value.field == field
    assert field in str(info.value)
    assert "\n" not in str(info.value)
    return info.value


@pytest.mark.parametrize("points, parents, radii, field", [
    (np.zeros((3, 2)), [-1, 0, 1], R3, "points_mm"),                 # wrong width
    (np.zeros(3), [-1], [1.0], "points_mm"),                         # 1-D
    (np.zeros((2, 3, 1)), [-1, 0], [1.0, 1.0], "points_mm"),         # 3-D
    (np.zeros((0, 3)), [], [], "points_mm"),                         # empty
    (P3, [-1, 0], R3, "parents"),                                    # too short
    (P3, [[-1, 0, 1]], R3, "parents"),                               # 2-D
    (P3, [-1, 0, 1], np.ones(2), "radii_mm"),                        # too short
    (P3, [-1, 0, 1], np.ones((3, 1)), "radii_mm"),                   # 2-D
    (np.where(np.eye(3, dtype=bool), np.nan, P3), [-1, 0, 1], R3, "points_mm"),   # NaN point
    (P3 + [[0, 0, 0], [0, np.inf, 0], [0, 0, 0]], [-1, 0, 1], R3, "points_mm"),    # inf point
    (P3, [-1, 0, 1], [1.0, np.nan, 1.0], "radii_mm"),                # NaN radius
    (P3, [-1, 0, 1], [1.0, 0.0, 1.0], "radii_mm"),                   # zero radius
    (P3, [-1, 0, 1], [1.0, 1.0, -0.5], "radii_mm"),                  # negative radius
    (P3, [-1, -1, 1], R3, "parents"),                                # two roots
    (P3, [1, 2, 0], R3, "parents"),                                  # no root (all a cycle)
    (P3, [-1, 2, 1], R3, "parents"),                                 # cycle beside the root
    (P3, [-1, 0, 3], R3, "parents"),                                 # parent out of range
    (P3, [-1, 0, -2], R3, "parents"),                                # parent out of range
    (P3, [-1, 1, 1], R3, "parents"),                                 # self-parent
    (P3, [-1, 0.5, 1], R3, "parents"),                               # not an integer
    (P3, [-1, 0, np.nan], R3, "parents"),                            # NaN parent
    (np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0]]), [-1, 0, 1], R3, "points_mm"),  # zero edge
])
def test_from_arrays_rejects_bad_input(points, parents, radii, field) -> None:
    _raises(field, VesselTree.from_arrays, points, parents, radii)


def test_validation_messages_say_what_is_wrong() -> None:
    assert "one root" in str(_raises("parents", VesselTree.from_arrays, P3, [-1, -1, 1], R3))
    assert "found 0" in str(_raises("parents", VesselTree.from_arrays, P3, [1, 2, 0], R3))
    assert "cycle" in str(_raises("parents", VesselTree.from_arrays, P3, [-1, 2, 1], R3))
    assert "own parent" in str(_raises("parents", VesselTree.from_arrays, P3, [-1, 1, 1], R3))
    err = _raises("points_mm", VesselTree.from_arrays, [[0, 0, 0], [0, 0, 0]], [-1, 0], [1, 1])
    assert "zero-length" in str(err)
    assert "positive" in str(_raises("radii_mm", VesselTree.from_arrays, P3, [-1, 0, 1],
                                     [1, 0, 1]))


def test_constructor_rejects_out_of_range_loop_edges() -> None:
    _raises("loop_edges", VesselTree, P3, [-1, 0, 1], R3, loop_edges=[[0, 3]])
    _raises("loop_edges", VesselTree, P3, [-1, 0, 1], R3, loop_edges=[[-1, 2]])


@pytest.mark.parametrize("points, edges, radii, root, field", [
    (P3, [(0, 1)], R3, 0, "edges"),                                  # node 2 disconnected
    (np.vstack([P3, P3 + 5]), [(0, 1), (1, 2), (3, 4), (4, 5)], np.ones(6), 0, "edges"),
    (P3, [(0, 1), (1, 3)], R3, 0, "edges"),                          # index out of range
    (P3, [(0, 1), (-1, 2)], R3, 0, "edges"),                         # negative index
    (P3, [(0, 1), (1, 1), (1, 2)], R3, 0, "edges"),                  # self-loop
    (P3, np.zeros((0, 2), int), R3, 0, "edges"),                     # no edges
    (P3, [(0, 1, 2)], R3, 0, "edges"),                               # wrong shape
    (P3, [(0, 1), (1, 2)], R3, 3, "root"),                           # root out of range
    (P3, [(0, 1), (1, 2)], R3, -1, "root"),
    (P3[:, :2], [(0, 1), (1, 2)], R3, 0, "points_mm"),
    (np.where(np.eye(3, dtype=bool), np.nan, P3), [(0, 1), (1, 2)], R3, 0, "points_mm"),
    (P3, [(0, 1), (1, 2)], [1.0, -1.0, 1.0], 0, "radii_mm"),
    (P3, [(0, 1), (1, 2)], [1.0, 1.0], 0, "radii_mm"),
    (np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0]]), [(0, 1), (1, 2)], R3, 0, "points_mm"),
])
def test_from_graph_rejects_bad_input(points, edges, radii, root, field) -> None:
    _raises(field, VesselTree.from_graph, points, edges, radii, root)


def test_disconnected_graph_message() -> None:
    err = _raises("edges", VesselTree.from_graph, P3, [(0, 1)], R3, 0)
    assert "disconnected" in str(err)


def test_arrays_are_read_only_copies() -> None:
    pts = P3.copy()
    par = np.array([-1, 0, 1])
    tree = VesselTree.from_arrays(pts, par, R3)
    pts[1, 0] = 99.0
    assert tree.points_mm[1, 0] == 1.0
    par[1] = 2
    assert tree.parents.tolist() == [-1, 0, 1]
    for arr in (tree.points_mm, tree.parents, tree.radii_mm, tree.loop_edges, tree.depth,
                tree.branch_ids):
        assert not arr.flags.writeable


# ---------------------------------------------------------------------------- spatial queries
def test_nearest_node_matches_brute_force() -> None:
    rng = np.random.default_rng(10)
    n = 800
    par = _relabel(rng, _recursive(rng, n))
    tree = _make_tree(rng, par)
    q = rng.normal(scale=60.0, size=(300, 3))
    brute = np.argmin(np.linalg.norm(q[:, None] - tree.points_mm[None], axis=-1), axis=1)
    got = tree.nearest_node(q)
    assert got.shape == (300,) and got.dtype.kind == "i"
    assert got.tolist() == brute.tolist()
    single = tree.nearest_node(q[7])
    assert isinstance(single, int) and single == brute[7]
    assert tree.nearest_node(tree.points_mm[123]) == 123


def _bend_tree() -> VesselTree:
    """An L: along +x from (0,0,0) to (10,0,0) then along +y to (10,10,0), 1 mm spacing, plus a
    side branch from (5,0,0) towards -y that is not on the path."""
    xs = [[float(x), 0.0, 0.0] for x in range(11)]
    ys = [[10.0, float(y), 0.0] for y in range(1, 11)]
    side = [[5.0, -float(y), 0.0] for y in range(1, 6)]
    pts = np.array(xs + ys + side)
    par = list(range(-1, 20)) + [5, 21, 22, 23, 24]
    return VesselTree.from_arrays(pts, par, np.ones(len(pts)))


def test_on_path_near_a_bend_and_at_the_tolerance() -> None:
    tree = _bend_tree()
    path = tree.path(0, 20)
    assert path.tolist() == list(range(21))
    # (point, its distance from the path polyline in mm)
    cases = [
        ([5.0, 0.0, 0.0], 0.0),                  # on the centreline
        ([5.0, 1.0, 0.0], 1.0),
        ([5.0, 0.0, -1.0], 1.0),
        ([9.0, 1.0, 0.0], 1.0),                  # inside the bend: 1 mm from both legs
        ([9.5, 0.5, 0.0], 0.5),
        ([11.0, -1.0, 0.0], np.sqrt(2.0)),       # outside the corner
        ([11.0, 5.0, 0.0], 1.0),                 # beside the second leg
        ([12.0, 5.0, 0.0], 2.0),
        ([-1.0, 0.0, 0.0], 1.0),                 # beyond the start: round cap
        ([-1.0, 0.5, 0.0], np.sqrt(1.25)),
        ([10.0, 11.5, 0.0], 1.5),                # beyond the end
        ([5.0, -4.0, 0.0], 4.0),                 # on the side branch, off the path
    ]
    for xyz, d in cases:
        assert tree.on_path(xyz, path, d + 1e-9) is True, (xyz, d)
        if d > 0:
            assert tree.on_path(xyz, path, d - 1e-9) is False, (xyz, d)
    # Exactly at the tolerance counts as on the path (distances exact in binary here).
    assert tree.on_path([5.0, 1.0, 0.0], path, 1.0) is True
    assert tree.on_path([9.0, 1.0, 0.0], path, 1.0) is True
    assert tree.on_path([5.0, 1.0 + 1e-9, 0.0], path, 1.0) is False
    q = np.array([c[0] for c in cases])
    got = tree.on_path(q, path, 1.0)
    assert got.dtype == bool and got.shape == (len(cases),)
    assert got.tolist() == [d <= 1.0 for _, d in cases]
    # Through the side branch the same point is on the path.
    side_path = tree.path(0, 25)
    assert tree.on_path([5.0, -4.0, 0.0], side_path, 0.01)
    assert not tree.on_path([9.0, 1.0, 0.0], side_path, 0.999)


def test_on_path_matches_dense_sampling() -> None:
    """The polyline distance agrees with a finely sampled polyline."""
    rng = np.random.default_rng(11)
    par = _relabel(rng, _vessel(rng, 400, 5, 20))
    tree = _make_tree(rng, par)
    path = tree.path(*(int(x) for x in rng.choice(tree.leaves, 2, replace=False)))
    pts = tree.points_mm[path]
    t = np.linspace(0, 1, 2001)[:, None]
    dense = np.concatenate([a + t * (b - a) for a, b in zip(pts[:-1], pts[1:], strict=True)])
    q = pts[rng.integers(len(pts), size=200)] + rng.normal(scale=8.0, size=(200, 3))
    d, _ = cKDTree(dense).query(q)
    clear = np.abs(d - 5.0) > 0.5     # away from the boundary, where sampling error could flip
    assert clear.sum() > 100
    assert (tree.on_path(q, path, 5.0)[clear] == (d <= 5.0)[clear]).all()
    # A single-node path is a point.
    assert tree.on_path(pts[0] + [0, 0, 2.0], path[:1], 2.0)
    assert not tree.on_path(pts[0] + [0, 0, 2.01], path[:1], 2.0)


def test_branches_on_a_y() -> None:
    #    0 - 1 - 2 < 3 - 4
    #              < 5 - 6
    pts = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 2], [1, 0, 3], [2, 0, 4], [-1, 0, 3],
                    [-2, 0, 4]], float)
    tree = VesselTree.from_arrays(pts, [-1, 0, 1, 2, 3, 2, 5], np.ones(7))
    assert tree.bifurcations.tolist() == [2]
    assert tree.leaves.tolist() == [4, 6]
    assert tree.branch_ids.tolist() == [0, 0, 0, 1, 1, 2, 2]
    assert tree.branch_parent.tolist() == [-1, 0, 0]
    assert tree.n_branches == 3
    assert tree.branch_nodes(0).tolist() == [0, 1, 2]
    assert tree.branch_nodes(2).tolist() == [5, 6]
    assert tree.n_children.tolist() == [1, 1, 2, 1, 0, 1, 0]
    assert tree.children(2).tolist() == [3, 5]
    assert tree.depth.tolist() == [0, 1, 2, 3, 4, 3, 4]
    assert tree.lowest_common_ancestor(4, 6) == 2
    assert tree.path(4, 6).tolist() == [4, 3, 2, 5, 6]
    assert "3 branches" in repr(tree) and "1 bifurcations" in repr(tree)


def _trunk_with_side_branch() -> VesselTree:
    """A trunk of radius 5 up z (nodes 0-100) with a side branch of radius 2.5 leaving its
    node 50 along +y (nodes 101-120)."""
    trunk = np.array([[0.0, 0.0, z] for z in range(0, 101)])
    side = np.array([[0.0, y, 50.0] for y in range(1, 21)])
    par = np.concatenate([[-1], np.arange(100), [50], 101 + np.arange(19)])
    radii = np.concatenate([np.full(101, 5.0), np.full(20, 2.5)])
    return VesselTree.from_arrays(np.concatenate([trunk, side]), par, radii)


def test_lumen_branch_ids_give_a_side_branch_ostium_to_the_parent() -> None:
    # A trunk of radius 5 up z to a fork at z = 50, going on up (A); a side branch B of radius
    # 2.5 leaves along +y: its nodes at y = 1, 2 lie deeper inside the trunk's tube (clearance
    # -4, -3) than inside their own (-2.5), the rest are B's own (y = 3: -2 against -2.5).
    tree = _trunk_with_side_branch()
    ids, lumen = tree.branch_ids, tree.lumen_branch_ids
    b = ids[101]
    assert lumen[101] != b and lumen[102] != b
    assert lumen[101] in (ids[50], ids[51]) and lumen[102] in (ids[50], ids[51])
    others = np.setdiff1d(np.arange(len(tree)), [101, 102])
    assert np.array_equal(lumen[others], ids[others])


def test_branch_clearance_on_the_ostium_and_against_the_whole_lumen() -> None:
    # The tree of the test above: at the ostium a point is inside both the trunk's and the side
    # branch's lumen; far up the side branch only inside its own.
    tree = _trunk_with_side_branch()
    ids = tree.branch_ids
    b_side, b_above, b_below = ids[101], ids[60], ids[40]
    ostium, deep = np.array([0.0, 3.5, 50.0]), np.array([0.0, 15.0, 50.0])
    assert tree.branch_clearance_mm(ostium, b_side)[0] == pytest.approx(-2.5)
    assert tree.branch_clearance_mm(ostium, b_above)[0] == pytest.approx(-1.5)
    assert tree.branch_clearance_mm(deep, b_side)[0] == pytest.approx(-2.5)
    assert tree.branch_clearance_mm(deep, b_below)[0] == pytest.approx(10.0)
    # The whole lumen is the union of the branches' lumens.
    rng = np.random.default_rng(3)
    q = rng.uniform([-8, -8, 30], [8, 25, 70], (200, 3))
    per_branch = np.stack([tree.branch_clearance_mm(q, b) for b in range(tree.n_branches)])
    np.testing.assert_allclose(per_branch.min(0), tree.lumen_clearance_mm(q))
    held = ids[tree.containing_node(q)]
    np.testing.assert_allclose(per_branch[held, np.arange(len(q))], tree.lumen_clearance_mm(q))
    with pytest.raises(IndexError):
        tree.branch_clearance_mm(ostium, tree.n_branches)


def test_branches_when_the_root_bifurcates() -> None:
    #  3 - 2 - 1 - 0(root) - 4 - 5, and 5 forks into 6 and 7; labels out of depth order.
    pts = np.array([[-3, 0, 0], [-2, 0, 0], [-1, 0, 0], [0, 0, 0], [1, 0, 0], [2, 0, 0],
                    [3, 1, 0], [3, -1, 0]], float)
    par = [1, 2, 3, -1, 3, 4, 5, 5]
    tree = VesselTree.from_arrays(pts, par, np.ones(8))
    assert tree.root == 3
    assert tree.bifurcations.tolist() == [3, 5]
    assert tree.leaves.tolist() == [0, 6, 7]
    ids = tree.branch_ids
    assert ids[3] == 0 and (ids == 0).sum() == 1            # the root alone is branch 0
    assert ids[2] == ids[1] == ids[0] == 1                  # child 2 comes first in index order
    assert ids[4] == ids[5] == 2
    assert ids[6] == 3 and ids[7] == 4
    assert tree.branch_parent.tolist() == [-1, 0, 0, 2, 2]
    assert tree.branch_nodes(1).tolist() == [2, 1, 0]
    assert tree.path(0, 7).tolist() == [0, 1, 2, 3, 4, 5, 7]


def test_leaves_exclude_a_root_with_one_child() -> None:
    tree = VesselTree.from_arrays(P3, [-1, 0, 1], R3)
    assert tree.leaves.tolist() == [2]
    assert tree.bifurcations.tolist() == []
    assert tree.branch_ids.tolist() == [0, 0, 0]


def test_lumen_clearance_of_a_tube() -> None:
    x = np.arange(0.0, 51.0)
    pts = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    tree = VesselTree.from_arrays(pts, np.arange(-1, 50), np.full(51, 2.0))
    rng = np.random.default_rng(12)
    ang = rng.uniform(0, 2 * np.pi, 50)
    ax = rng.uniform(1.0, 49.0, 50)
    for rad, expected in [(0.0, -2.0), (1.0, -1.0), (2.0, 0.0), (3.5, 1.5), (7.0, 5.0)]:
        q = np.stack([ax, rad * np.cos(ang), rad * np.sin(ang)], axis=1)
        got = tree.lumen_clearance_mm(q)
        assert got.shape == (50,)
        np.testing.assert_allclose(got, expected, atol=1e-9)
    # Beyond the end the lumen closes with a round cap.
    np.testing.assert_allclose(tree.lumen_clearance_mm([[53.0, 0, 0], [-1.0, 0, 0]]),
                               [1.0, -1.0], atol=1e-9)


def test_lumen_clearance_of_a_tapered_y() -> None:
    # A trunk along z tapering from 3 to 2 mm, then two branches of 1.5 mm.
    z = np.arange(0.0, 21.0)
    trunk = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
    s = np.arange(1.0, 21.0)
    left = np.stack([-s * 0.6, np.zeros_like(s), 20 + s * 0.8], axis=1)
    right = np.stack([s * 0.6, np.zeros_like(s), 20 + s * 0.8], axis=1)
    pts = np.concatenate([trunk, left, right])
    par = list(range(-1, 20)) + [20] + list(range(21, 40)) + [20] + list(range(41, 60))
    radii = np.concatenate([np.linspace(3.0, 2.0, 21), np.full(40, 1.5)])
    tree = VesselTree.from_arrays(pts, par, radii)
    assert tree.bifurcations.tolist() == [20]
    # Mid-trunk, between nodes 10 and 11: radius 2.5 - 0.025 at z = 10.5.
    r = 3.0 - 10.5 / 20.0
    got = tree.lumen_clearance_mm([[0, 0, 10.5], [r, 0, 10.5], [0, r + 1, 10.5]])
    np.testing.assert_allclose(got, [-r, 0.0, 1.0], atol=1e-9)
    # Inside each branch (on its centreline) and outside between the branches.
    on_left, on_right = pts[30], pts[50]
    np.testing.assert_allclose(tree.lumen_clearance_mm([on_left, on_right]), [-1.5, -1.5],
                               atol=1e-9)
    between = (on_left + on_right) / 2       # (0, 0, 28): 4.8 mm from both branch axes
    d = tree.lumen_clearance_mm([between])[0]
    assert d == pytest.approx(4.8 - 1.5, abs=1e-9)
    brute = np.min(np.linalg.norm(pts - between, axis=1) - radii)
    assert d <= brute + 1e-9    # a segment is never farther than its nodes
    # The default k copes with a tree smaller than k.
    small = VesselTree.from_arrays(P3, [-1, 0, 1], R3)
    assert small.lumen_clearance_mm([[1.0, 0.5, 0.0]])[0] == pytest.approx(-0.5, abs=1e-12)


def test_resampled_covers_every_edge() -> None:
    tree = _bend_tree()
    pts = tree.resampled(0.25)
    assert np.isfinite(pts).all()
    # Every edge point is within 0.125 mm of a sample and samples lie on edges.
    t = np.linspace(0, 1, 41)[:, None]
    edge_pts = np.concatenate([tree.points_mm[a] + t * (tree.points_mm[b] - tree.points_mm[a])
                               for a, b in tree.edges])
    d = np.min(np.linalg.norm(edge_pts[:, None] - pts[None], axis=-1), axis=1)
    assert d.max() <= 0.125 + 1e-9


def test_heavy_path_decomposition_bounds_the_climb() -> None:
    """White-box: every root path crosses at most log2(N) + 1 heavy chains (the O(log N) query
    cost the module promises), and each chain is a contiguous run of positions, top first."""
    for seed, name in [(13, "recursive"), (14, "vessel"), (15, "caterpillar"), (16, "star")]:
        rng = np.random.default_rng(seed)
        n = 50_000
        par = _relabel(rng, GENERATORS[name](rng, n))
        tree = _make_tree(rng, par)
        head = np.asarray(tree._head_list)
        pos = np.asarray(tree._pos_list)
        child = np.flatnonzero(par >= 0)
        same = head[child] == head[par[child]]
        assert (pos[child[same]] == pos[par[child[same]]] + 1).all()   # contiguous chains
        assert (head[child[~same]] == child[~same]).all()              # light child: new chain
        # Chains crossed from each node up to the root, by dynamic programming in BFS order.
        chains = np.zeros(n, np.int64)
        chains[tree.root] = 1
        order = tree._bfs_order
        for v in order[1:].tolist():
            p = par[v]
            chains[v] = chains[p] + (head[v] != head[p])
        assert chains.max() <= int(np.log2(n)) + 1, name
