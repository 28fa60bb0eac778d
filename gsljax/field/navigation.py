"""The simulated robot's world for navigation: trees (circles) and walls (segments) in metres, the shortest
collision-free path between two points among them, and the robot's own collision test.

Walls come from a floor's :class:`gsljax.physics.obstacles.Obstacles` (docs/model.md §2): each closed face
between two cells of the model's grid is a segment one cell long (:func:`wall_segments`), so the robot drives
through the doors the gas flows through. The path search (:class:`PathSearch`) runs on its own finer occupancy
grid (cells of ``resolution_m``), each cell occupied when its centre is within the robot's radius and a margin of
a tree or a wall; 8-connected, by SciPy's Dijkstra (``pip install 'gsljax[robot]'``).
"""

from __future__ import annotations

import math

import numpy as np

from gsljax.physics.obstacles import Obstacles


def wall_segments(obstacles: Obstacles | None, cell_size: float) -> np.ndarray:
    """``(k, 4)`` the closed faces of ``obstacles`` (a wall, or a blocked cell on either side) as segments
    ``(x0, y0, x1, y1)`` in metres, the grid's cells ``cell_size`` m a side from the origin; ``(0, 4)`` for
    ``None``. The area's own sides are not included."""
    if obstacles is None:
        return np.zeros((0, 4))
    b = np.asarray(obstacles.blocked, bool)
    wx = np.asarray(obstacles.wall_x, bool) | b[:-1, :] | b[1:, :]  # the face x + 1 between (x, y) and (x + 1, y)
    wy = np.asarray(obstacles.wall_y, bool) | b[:, :-1] | b[:, 1:]
    h = float(cell_size)
    segs = [(h * (x + 1), h * y, h * (x + 1), h * (y + 1)) for x, y in np.argwhere(wx)]
    segs += [(h * x, h * (y + 1), h * (x + 1), h * (y + 1)) for x, y in np.argwhere(wy)]
    return np.asarray(segs, float).reshape(-1, 4)


def segment_distance(points, segments: np.ndarray) -> np.ndarray:
    """``(n, k)`` the distance (m) from each of ``points`` ``(n, 2)`` to each of ``segments`` ``(k, 4)``."""
    p = np.asarray(points, float).reshape(-1, 1, 2)
    a, b = segments[None, :, :2], segments[None, :, 2:]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
    return np.hypot(*(p - (a + t[..., None] * ab)).transpose(2, 0, 1))


def clearance(points, trees: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """``(n,)`` each point's distance (m) to the nearest tree's edge or wall (``inf`` with neither)."""
    p = np.asarray(points, float).reshape(-1, 2)
    out = np.full(len(p), np.inf)
    if len(trees):
        d = np.hypot(p[:, None, 0] - trees[None, :, 0], p[:, None, 1] - trees[None, :, 1]) - trees[None, :, 2]
        out = np.minimum(out, d.min(1))
    if len(walls):
        out = np.minimum(out, segment_distance(p, walls).min(1))
    return out


class PathSearch:
    """Shortest collision-free paths among ``trees`` ``(n, 3)`` ``(x, y, r)`` and ``walls`` ``(k, 4)``
    (:func:`wall_segments`) in a ``size`` m square: on an occupancy grid of ``resolution`` m cells, a cell
    occupied when its centre is within ``inflate`` m of a tree's edge or a wall; 8-connected, by SciPy's
    Dijkstra."""

    def __init__(self, size: float, trees: np.ndarray, inflate: float, resolution: float, walls=None):
        from scipy.sparse import coo_matrix

        self.res = float(resolution)
        self.n = int(math.ceil(size / self.res))
        c = (np.arange(self.n) + 0.5) * self.res
        gx, gy = np.meshgrid(c, c, indexing="ij")
        walls = np.zeros((0, 4)) if walls is None else np.asarray(walls, float).reshape(-1, 4)
        centres = np.stack([gx.ravel(), gy.ravel()], -1)
        occ = (clearance(centres, np.asarray(trees, float).reshape(-1, 3), walls) < inflate).reshape(self.n, self.n)
        self.occupied = occ
        self.inflate = float(inflate)
        self._centres = centres
        idx = np.arange(self.n * self.n).reshape(self.n, self.n)
        rows, cols, w = [], [], []
        for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
            a = idx[max(0, -dx) : self.n - max(0, dx), max(0, -dy) : self.n - max(0, dy)]
            b = idx[max(0, dx) : self.n - max(0, -dx), max(0, dy) : self.n - max(0, -dy)]
            ok = ~occ.ravel()[a.ravel()] & ~occ.ravel()[b.ravel()]
            rows.append(a.ravel()[ok])
            cols.append(b.ravel()[ok])
            w.append(np.full(ok.sum(), self.res * math.hypot(dx, dy)))
        r, cl, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        m = self.n * self.n
        self.graph = coo_matrix((np.concatenate([ww, ww]), (np.concatenate([r, cl]), np.concatenate([cl, r]))),
                                shape=(m, m)).tocsr()  # fmt: skip

    def _node(self, p) -> tuple[int, int]:
        i = np.clip((np.asarray(p) / self.res).astype(int), 0, self.n - 1)
        return int(i[0]), int(i[1])

    def free(self, p) -> bool:
        return not self.occupied[self._node(p)]

    def path(self, start, goal, avoid=None) -> np.ndarray | None:
        """Waypoints ``(k, 2)`` from near ``start`` to ``goal`` (metres), or ``None`` if there is none.
        ``avoid``: circles ``(m, 3)`` ``(x, y, r)`` kept clear as trees are, for this path only (other robots)."""
        from scipy.sparse import diags
        from scipy.sparse.csgraph import dijkstra

        occupied, graph = self.occupied, self.graph
        if avoid is not None and len(avoid):
            near = clearance(self._centres, np.asarray(avoid, float).reshape(-1, 3), np.zeros((0, 4))) < self.inflate
            occupied = occupied | near.reshape(self.n, self.n)
            keep = diags((~occupied).ravel().astype(float))
            graph = (keep @ graph @ keep).tocsr()
            graph.eliminate_zeros()
        g = self._node(goal)
        if occupied[g]:
            return None
        s = self._node(start)
        if occupied[s]:  # the robot brushed the inflated margin: start from the nearest free cell
            free = np.argwhere(~occupied)
            s = tuple(free[np.argmin(((free - np.array(s)) ** 2).sum(-1))])
        si, gi = s[0] * self.n + s[1], g[0] * self.n + g[1]
        dist, pred = dijkstra(graph, indices=si, return_predecessors=True)
        if not np.isfinite(dist[gi]):
            return None
        nodes = [gi]
        while nodes[-1] != si:
            nodes.append(pred[nodes[-1]])
        nodes = np.array(nodes[::-1])
        pts = (np.stack([nodes // self.n, nodes % self.n], -1) + 0.5) * self.res
        pts[-1] = goal
        if not occupied[self._node(start)]:
            pts[0] = start  # from where the robot is, not from its path-search cell's centre
        return self._shortcut(pts, occupied)

    def _segment_free(self, a, b, occupied) -> bool:
        steps = max(2, int(np.ceil(np.hypot(*(b - a)) / (self.res / 2))) + 1)
        pts = a + np.linspace(0.0, 1.0, steps)[:, None] * (b - a)
        i = np.clip((pts / self.res).astype(int), 0, self.n - 1)
        return not occupied[i[:, 0], i[:, 1]].any()

    def _shortcut(self, pts: np.ndarray, occupied) -> np.ndarray:
        """The grid path with every corner dropped that a straight segment through cells free in ``occupied`` can
        skip (line of sight)."""
        out, i = [pts[0]], 0
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1 and not self._segment_free(pts[i], pts[j], occupied):
                j -= 1
            out.append(pts[j])
            i = j
        # Densified (a point every half cell) so that the follower's lookahead slides along each segment.
        dense = [out[0]]
        for a, b in zip(out[:-1], out[1:], strict=True):
            k = max(1, int(np.ceil(np.hypot(*(b - a)) / (self.res / 2))))
            dense.extend(a + np.arange(1, k + 1)[:, None] / k * (b - a))
        return np.asarray(dense)
