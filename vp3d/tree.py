"""The vessel tree: centerline points with parent pointers, radii, and the paper's planner.

A :class:`VesselTree` is the pre-operative map of VascularPilot3D: ``N`` centerline points in mm,
each with a radius and a pointer to its parent (towards the entry, ``-1`` at the root). Routes are
planned the paper's way, by climbing both end nodes to their lowest common ancestor. The climb
runs over a heavy-path decomposition, so every root path crosses ``O(log N)`` contiguous chains and
a query costs ``O(log N)`` Python steps plus one ``numpy`` concatenation, whatever the tree's shape.

Real vessel graphs can hold loops (the circle of Willis, collaterals), which a parent-pointer tree
cannot express. :meth:`VesselTree.from_graph` keeps a breadth-first spanning tree as the parents and
the remaining edges as :attr:`VesselTree.loop_edges`; a tree with loop edges plans with Dijkstra
(edge length in mm) instead of failing, since the ancestor climb is only correct on loop-free trees.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from vp3d.errors import InputError

__all__ = ["VesselTree"]

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]


def _as_points(value: ArrayLike, field: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"expected shape (N, 3), got {arr.shape}", field=field)
    if len(arr) == 0:
        raise InputError("is empty", field=field)
    if not np.isfinite(arr).all():
        raise InputError("contains NaN or infinite values", field=field)
    return arr


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, order="C")  # a copy: never freeze (or alias) the caller's array
    arr.setflags(write=False)
    return arr


class VesselTree:
    """Centerline points (mm) with parent pointers and radii (mm); immutable.

    Build with :meth:`from_arrays` (parents given) or :meth:`from_graph` (undirected edges and a
    root). Node indices are those of the input arrays. Construction validates everything and raises
    :class:`~vp3d.errors.InputError` naming the field: shapes, NaN, non-positive radii, a parent
    index out of range, more or fewer than one root, parent cycles, a disconnected graph, and
    zero-length edges.
    """

    def __init__(
        self,
        points_mm: ArrayLike,
        parents: ArrayLike,
        radii_mm: ArrayLike,
        loop_edges: ArrayLike | None = None,
    ):
        points = _as_points(points_mm, "points_mm")
        n = len(points)
        par = np.asarray(parents)
        if par.shape != (n,):
            raise InputError(f"expected shape ({n},) to match points_mm, got {par.shape}",
                             field="parents")
        if not np.issubdtype(par.dtype, np.integer):
            if not (np.isfinite(par).all() and np.all(par == np.round(par))):
                raise InputError("must be integers", field="parents")
        par = par.astype(np.int64)
        radii = np.asarray(radii_mm, dtype=np.float64)
        if radii.shape != (n,):
            raise InputError(f"expected shape ({n},) to match points_mm, got {radii.shape}",
                             field="radii_mm")
        if not np.isfinite(radii).all():
            raise InputError("contains NaN or infinite values", field="radii_mm")
        if (radii <= 0).any():
            raise InputError(f"must be positive (node {int(np.argmin(radii))} has "
                             f"{radii.min():g} mm)", field="radii_mm")
        if ((par < -1) | (par >= n)).any():
            bad = int(np.flatnonzero((par < -1) | (par >= n))[0])
            raise InputError(f"node {bad} points to {par[bad]}, outside [-1, {n - 1}]",
                             field="parents")
        roots = np.flatnonzero(par == -1)
        if len(roots) != 1:
            raise InputError(f"need exactly one root (-1), found {len(roots)}", field="parents")
        if (par == np.arange(n)).any():
            raise InputError(f"node {int(np.flatnonzero(par == np.arange(n))[0])} is its own "
                             "parent", field="parents")
        child = np.flatnonzero(par >= 0)
        seg = np.linalg.norm(points[child] - points[par[child]], axis=1)
        if (seg <= 1e-9).any():
            bad = int(child[np.argmin(seg)])
            raise InputError(f"node {bad} coincides with its parent {par[bad]} (zero-length edge)",
                             field="points_mm")
        loops = np.zeros((0, 2), np.int64) if loop_edges is None else np.asarray(loop_edges)
        loops = loops.reshape(-1, 2).astype(np.int64)
        if ((loops < 0) | (loops >= n)).any():
            raise InputError("node index out of range", field="loop_edges")

        self._points = _readonly(points)
        self._parents = _readonly(par)
        self._radii = _readonly(radii)
        self._loops = _readonly(loops)
        self._root = int(roots[0])
        self._build_topology()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(cls, points_mm: ArrayLike, parents: ArrayLike,
                    radii_mm: ArrayLike) -> VesselTree:
        """A loop-free tree: points (N, 3) mm, parents (N,) with -1 at the root, radii (N,) mm."""
        return cls(points_mm, parents, radii_mm)

    @classmethod
    def from_graph(cls, points_mm: ArrayLike, edges: ArrayLike, radii_mm: ArrayLike,
                   root: int) -> VesselTree:
        """A tree from an undirected centerline graph, rooted at ``root`` (the entry node).

        Parents come from a breadth-first search from the root; edges the search does not use
        close loops and are kept as :attr:`loop_edges` (planning then uses Dijkstra).
        """
        points = _as_points(points_mm, "points_mm")
        n = len(points)
        e = np.asarray(edges)
        if e.ndim != 2 or e.shape[1] != 2 or len(e) == 0:
            raise InputError(f"expected shape (E, 2) with E > 0, got {e.shape}", field="edges")
        e = e.astype(np.int64)
        if ((e < 0) | (e >= n)).any():
            raise InputError(f"node index outside [0, {n - 1}]", field="edges")
        if (e[:, 0] == e[:, 1]).any():
            raise InputError("self-loop edge", field="edges")
        if not 0 <= int(root) < n:
            raise InputError(f"root {root} outside [0, {n - 1}]", field="root")
        e = np.unique(np.sort(e, axis=1), axis=0)
        adj = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
        order, pred = csgraph.breadth_first_order(adj, int(root), directed=False)
        if len(order) != n:
            raise InputError(f"graph is disconnected: {n - len(order)} of {n} nodes are not "
                             f"reachable from the root", field="edges")
        parents = np.where(pred < 0, -1, pred).astype(np.int64)
        parents[int(root)] = -1
        tree_edges = {(min(int(c), int(p)), max(int(c), int(p)))
                      for c, p in enumerate(parents) if p >= 0}
        loops = np.array([pair for pair in map(tuple, e.tolist()) if pair not in tree_edges],
                         dtype=np.int64).reshape(-1, 2)
        return cls(points, parents, radii_mm, loop_edges=loops)

    def _build_topology(self) -> None:
        n, par, root = len(self._parents), self._parents, self._root
        child = np.flatnonzero(par >= 0)
        adj = sparse.csr_matrix((np.ones(len(child)), (par[child], child)), shape=(n, n))
        order = csgraph.breadth_first_order(adj, root, directed=True, return_predecessors=False)
        if len(order) != n:
            raise InputError(f"parent pointers hold a cycle: {n - len(order)} nodes never reach "
                             "the root", field="parents")
        # Children in CSR form, in index order.
        by_parent = child[np.argsort(par[child], kind="stable")]
        counts = np.bincount(par[child], minlength=n)
        starts = np.concatenate([[0], np.cumsum(counts)])
        self._child_index = _readonly(by_parent.astype(np.int64))
        self._child_start = _readonly(starts.astype(np.int64))
        self._n_children = _readonly(counts.astype(np.int64))

        parent_list = par.tolist()
        order_list = order.tolist()
        depth = [0] * n
        for v in order_list[1:]:
            depth[v] = depth[parent_list[v]] + 1
        size = [1] * n
        for v in reversed(order_list[1:]):
            size[parent_list[v]] += size[v]
        # Heavy-path decomposition: each chain occupies a contiguous run of `pos`.
        heavy = [-1] * n
        best = [0] * n
        for v in order_list[1:]:
            p = parent_list[v]
            if size[v] > best[p]:
                best[p], heavy[p] = size[v], v
        children_of = self._child_lists()
        head = [0] * n
        pos = [0] * n
        cursor = 0
        stack = [root]
        while stack:
            h = stack.pop()
            v = h
            while v != -1:
                head[v], pos[v] = h, cursor
                cursor += 1
                hv = heavy[v]
                stack.extend(c for c in children_of[v] if c != hv)
                v = hv
        chain_order = np.empty(n, np.int64)
        chain_order[np.asarray(pos)] = np.arange(n)
        self._depth = _readonly(np.asarray(depth, np.int64))
        self._head_list, self._pos_list, self._depth_list = head, pos, depth
        self._parent_list = parent_list
        self._chain_order = _readonly(chain_order)
        self._bfs_order = _readonly(order.astype(np.int64))

    def _child_lists(self) -> list[list[int]]:
        idx, start = self._child_index.tolist(), self._child_start.tolist()
        return [idx[start[v]:start[v + 1]] for v in range(len(self._parents))]

    # ------------------------------------------------------------------ data
    @property
    def points_mm(self) -> FloatArray:
        """(N, 3) centerline points in mm (read-only)."""
        return self._points

    @property
    def parents(self) -> IntArray:
        """(N,) parent index of each node, -1 at the root (read-only)."""
        return self._parents

    @property
    def radii_mm(self) -> FloatArray:
        """(N,) lumen radius at each node in mm (read-only)."""
        return self._radii

    @property
    def loop_edges(self) -> IntArray:
        """(E, 2) undirected edges that close loops; empty for a loop-free tree."""
        return self._loops

    @property
    def has_loops(self) -> bool:
        """True when the vessel graph holds loops (planning falls back to Dijkstra)."""
        return len(self._loops) > 0

    @property
    def root(self) -> int:
        """The root node (the entry of the access vessel)."""
        return self._root

    def __len__(self) -> int:
        return len(self._parents)

    def __repr__(self) -> str:
        return (f"VesselTree({len(self)} nodes, {len(self.bifurcations)} bifurcations, "
                f"{self.n_branches} branches, {len(self._loops)} loop edges)")

    @property
    def depth(self) -> IntArray:
        """(N,) number of edges from the root."""
        return self._depth

    def children(self, node: int) -> IntArray:
        """Children of ``node`` in index order."""
        s = self._child_start
        return self._child_index[s[node]:s[node + 1]]

    @property
    def n_children(self) -> IntArray:
        """(N,) number of children of each node."""
        return self._n_children

    @property
    def bifurcations(self) -> IntArray:
        """Nodes with two or more children (where the wire must choose)."""
        return np.flatnonzero(self._n_children >= 2)

    @property
    def leaves(self) -> IntArray:
        """Nodes without children (vessel ends), the root excluded."""
        leaves = np.flatnonzero(self._n_children == 0)
        return leaves[leaves != self._root]

    @property
    def edges(self) -> IntArray:
        """(N - 1 + E, 2) undirected edges: (parent, child) for the tree, then the loop edges."""
        child = np.flatnonzero(self._parents >= 0)
        return np.concatenate([np.stack([self._parents[child], child], axis=1), self._loops])

    @cached_property
    def _branches(self) -> tuple[IntArray, IntArray]:
        par = self._parent_list
        starts = (self._parents < 0) | (self._n_children[np.maximum(self._parents, 0)] >= 2)
        ids = [0] * len(par)
        first: list[int] = []
        for v in self._bfs_order.tolist():
            if starts[v]:
                ids[v] = len(first)
                first.append(v)
            else:
                ids[v] = ids[par[v]]
        bid = np.asarray(ids, np.int64)
        first_arr = np.asarray(first, np.int64)
        branch_parent = np.where(self._parents[first_arr] < 0, -1,
                                 bid[np.maximum(self._parents[first_arr], 0)])
        return _readonly(bid), _readonly(branch_parent.astype(np.int64))

    @property
    def branch_ids(self) -> IntArray:
        """(N,) branch of each node. A branch runs from the root or from a child of a bifurcation
        down to the next bifurcation or end (the bifurcation node closes its branch); ids follow
        breadth-first order, so branch 0 starts at the root."""
        return self._branches[0]

    @cached_property
    def lumen_branch_ids(self) -> IntArray:
        """(N,) the branch whose lumen holds each node's point deepest (:meth:`containing_node`
        of the node itself, the rule that names the branch of any point): the node's own
        branch, except for a side branch's first nodes, which lie inside the parent's lumen
        at its ostium and belong to the parent's (or a sibling's) there."""
        return _readonly(self.branch_ids[self.containing_node(self._points)])

    @property
    def branch_parent(self) -> IntArray:
        """(B,) parent branch of each branch, -1 for branch 0."""
        return self._branches[1]

    @property
    def n_branches(self) -> int:
        return len(self._branches[1])

    def branch_nodes(self, branch: int) -> IntArray:
        """Nodes of ``branch`` from its proximal start to its distal end."""
        nodes = np.flatnonzero(self.branch_ids == branch)
        return nodes[np.argsort(self._depth[nodes], kind="stable")]

    # ------------------------------------------------------------------ planning
    def _check_node(self, node: int, name: str) -> int:
        node = int(node)
        if not 0 <= node < len(self._parents):
            raise IndexError(f"{name}={node} outside [0, {len(self._parents) - 1}]")
        return node

    def path(self, a: int, b: int) -> IntArray:
        """Node indices from ``a`` to ``b`` inclusive.

        Loop-free trees climb both nodes to their lowest common ancestor (the paper's planner)
        over the heavy-path chains; trees with loop edges use Dijkstra over edge lengths in mm.
        """
        a, b = self._check_node(a, "a"), self._check_node(b, "b")
        if self.has_loops:
            return self._dijkstra_path(a, b)
        head, pos, depth, par = self._head_list, self._pos_list, self._depth_list, self._parent_list
        order = self._chain_order
        up: list[IntArray] = []    # from a upwards
        down: list[IntArray] = []  # from b upwards, reversed at the end
        while head[a] != head[b]:
            if depth[head[a]] >= depth[head[b]]:
                up.append(order[pos[head[a]]:pos[a] + 1][::-1])
                a = par[head[a]]
            else:
                down.append(order[pos[head[b]]:pos[b] + 1])
                b = par[head[b]]
        if pos[a] >= pos[b]:
            up.append(order[pos[b]:pos[a] + 1][::-1])
        else:
            down.append(order[pos[a]:pos[b] + 1])
        return np.concatenate(up + down[::-1])

    def lowest_common_ancestor(self, a: int, b: int) -> int:
        """The deepest node that is an ancestor of (or equal to) both ``a`` and ``b``."""
        a, b = self._check_node(a, "a"), self._check_node(b, "b")
        head, pos, depth, par = self._head_list, self._pos_list, self._depth_list, self._parent_list
        while head[a] != head[b]:
            if depth[head[a]] >= depth[head[b]]:
                a = par[head[a]]
            else:
                b = par[head[b]]
        return a if pos[a] <= pos[b] else b

    @cached_property
    def _graph(self) -> sparse.csr_matrix:
        e = self.edges
        w = np.linalg.norm(self._points[e[:, 0]] - self._points[e[:, 1]], axis=1)
        n = len(self)
        g = sparse.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
        return g.maximum(g.T).tocsr()

    def _dijkstra_path(self, a: int, b: int) -> IntArray:
        _, pred = csgraph.dijkstra(self._graph, directed=False, indices=a,
                                   return_predecessors=True)
        nodes = [b]
        while nodes[-1] != a:
            nodes.append(int(pred[nodes[-1]]))
        return np.asarray(nodes[::-1], np.int64)

    def path_length_mm(self, path: ArrayLike) -> float:
        """Length of a node path along the centerline in mm."""
        pts = self._points[np.asarray(path, np.int64)]
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())

    # ------------------------------------------------------------------ spatial queries
    @cached_property
    def _kdtree(self) -> cKDTree:
        return cKDTree(self._points)

    def nearest_node(self, xyz_mm: ArrayLike) -> int | IntArray:
        """Index of the centerline node nearest ``xyz_mm`` ((3,) gives an int, (M, 3) an array)."""
        q = np.asarray(xyz_mm, dtype=np.float64)
        _, idx = self._kdtree.query(q)
        return int(idx) if q.ndim == 1 else idx.astype(np.int64)

    def on_path(self, xyz_mm: ArrayLike, path: ArrayLike,
                tol_mm: float) -> bool | NDArray[np.bool_]:
        """The paper's M(.): is the point within ``tol_mm`` of the path's centerline polyline?"""
        q = np.asarray(xyz_mm, dtype=np.float64)
        pts = self._points[np.asarray(path, np.int64)]
        d = _distance_to_polyline(q.reshape(-1, 3), pts)
        inside = d <= tol_mm
        return bool(inside[0]) if q.ndim == 1 else inside

    @cached_property
    def _edge_geometry(self) -> tuple[IntArray, IntArray, float]:
        e = self.edges
        longest = float(np.linalg.norm(self._points[e[:, 0]] - self._points[e[:, 1]], axis=1).max()
                        ) if len(e) else 0.0
        return e[:, 0], e[:, 1], longest

    def lumen_clearance_mm(self, xyz_mm: ArrayLike) -> FloatArray:
        """Signed distance of points to the tubular lumen (negative inside), in mm.

        The lumen is the union of tapered tubes around the tree's edges (loop edges included).
        Exact: every edge that could be closer than the nearest node's tube is examined (those
        with an end within ``d_nearest - r_nearest + r_max + longest edge`` of the point).
        """
        return self._tube_query(xyz_mm)[0]

    def containing_node(self, xyz_mm: ArrayLike) -> IntArray:
        """For each point, the child node of the edge whose tube holds it deepest (most
        negative clearance): the vessel a point is in, robust at ostia where a side branch's
        first nodes lie inside its parent's lumen. (M,) node indices."""
        return self._tube_query(xyz_mm)[1]

    def _tube_query(self, xyz_mm: ArrayLike) -> tuple[FloatArray, IntArray]:
        q = np.asarray(xyz_mm, dtype=np.float64).reshape(-1, 3)
        ea, eb, longest = self._edge_geometry
        if len(ea) == 0:
            return (np.linalg.norm(q - self._points[0], axis=1) - self._radii[0],
                    np.zeros(len(q), np.int64))
        d1, n1 = self._kdtree.query(q)
        reach = d1 - self._radii[n1] + self._radii.max() + longest
        by_node = self._edges_by_node  # an edge is listed under both of its ends
        clearance = np.empty(len(q))
        node = np.empty(len(q), np.int64)
        for i, nodes in enumerate(self._kdtree.query_ball_point(q, reach)):
            edges = np.unique(np.concatenate([by_node[n] for n in nodes]))
            c = self._edge_clearance(q[i], edges)
            best = int(np.argmin(c))
            clearance[i], node[i] = c[best], eb[edges[best]]
        return clearance, node

    def _edge_clearance(self, point: FloatArray, edges: IntArray) -> FloatArray:
        """Signed distance of one point to each of ``edges``' tapered tubes (mm)."""
        ea, eb, _ = self._edge_geometry
        pa, pb = self._points[ea[edges]], self._points[eb[edges]]
        seg = pb - pa
        len2 = np.maximum((seg * seg).sum(-1), 1e-12)
        t = np.clip(((point - pa) * seg).sum(-1) / len2, 0.0, 1.0)
        dist = np.linalg.norm(point - (pa + t[:, None] * seg), axis=-1)
        return dist - (self._radii[ea[edges]] * (1 - t) + self._radii[eb[edges]] * t)

    def branch_clearance_mm(self, xyz_mm: ArrayLike, branch: int) -> FloatArray:
        """Signed distance of points to one branch's lumen (negative inside), in mm: the
        tubes of the edges whose child node is on ``branch``, the edge from its fork included,
        the tubes for which :meth:`containing_node` names that branch. (M,)"""
        branch = int(branch)
        if not 0 <= branch < self.n_branches:
            raise IndexError(f"branch={branch} outside [0, {self.n_branches - 1}]")
        q = np.asarray(xyz_mm, dtype=np.float64).reshape(-1, 3)
        edges = np.flatnonzero(self.branch_ids[self._edge_geometry[1]] == branch)
        if len(edges) == 0:   # the root's branch of a one-node tree
            return np.linalg.norm(q - self._points[0], axis=1) - self._radii[0]
        return np.array([self._edge_clearance(p, edges).min() for p in q])

    @cached_property
    def _edges_by_node(self) -> list[IntArray]:
        ea, eb, _ = self._edge_geometry
        ends = np.concatenate([ea, eb])
        ids = np.concatenate([np.arange(len(ea))] * 2)
        order = np.argsort(ends, kind="stable")
        splits = np.searchsorted(ends[order], np.arange(1, len(self)))
        return np.split(ids[order], splits)

    def resampled(self, spacing_mm: float) -> FloatArray:
        """Points along every edge, at most ``spacing_mm`` apart (for rendering and meshing)."""
        e = self.edges
        a, b = self._points[e[:, 0]], self._points[e[:, 1]]
        n = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / spacing_mm).astype(int), 1)
        t = np.concatenate([np.arange(k) / k for k in n])
        rep = np.repeat(np.arange(len(e)), n)
        return np.concatenate([a[rep] + t[:, None] * (b - a)[rep], self._points])


def _distance_to_polyline(q: FloatArray, pts: FloatArray) -> FloatArray:
    """Distance of each query point (M, 3) to the polyline through ``pts`` (K, 3)."""
    if len(pts) == 1:
        return np.linalg.norm(q - pts[0], axis=1)
    a, b = pts[:-1], pts[1:]
    seg = b - a
    len2 = np.maximum((seg * seg).sum(-1), 1e-12)
    t = np.clip(((q[:, None, :] - a[None]) * seg[None]).sum(-1) / len2[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * seg[None]
    return np.linalg.norm(q[:, None, :] - closest, axis=-1).min(axis=1)
