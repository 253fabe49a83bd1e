"""Occupancy grid, navigation graph and geodesic distances of a house, from the geometry MuJoCo collides with.

The grid is derived from the compiled model: every geom that collides (contype or conaffinity set), is not
part of the base and not the floor plane, and reaches into the base's height band, is an obstacle. For each
cell centre the exact 2-D distance to the nearest obstacle footprint is computed (boxes and cylinders at
their compiled poses), so `clearance` is a distance field, not a rasterisation: a cell is occupied where
clearance <= 0 and navigable where the base's disc plus a margin fits (clearance >= `inflation`).

The navigation graph is the 16-connected graph of navigable cells (the 8 neighbours and the 8 knight moves,
with Euclidean edge lengths; the knight moves bring the error of grid distances against straight lines from
8 % down to under 3 %). Geodesic distances to a goal come from a wavefront over that graph; shortest paths
descend it, then are shortened by line of sight ("string pulling") so that a reference path is a polyline of
a few waypoints whose length is close to the true geodesic.
"""

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from onevla.errors import SceneError
from onevla.sim.robots.diffdrive import BASE_BODY, CAMERA_HEIGHT, CHASSIS_RADIUS

RESOLUTION = 0.1  # [m] cell size
PLAN_MARGIN = 0.08  # [m] beyond the chassis radius, kept free by plans (the base is not a point)
HEIGHT_BAND = (0.02, CAMERA_HEIGHT + 0.05)  # [m] obstacles that reach into this band block the base
# 16-connected moves: (di, dj, length in cells)
MOVES = [
    (di, dj, float(np.hypot(di, dj)))
    for di in (-2, -1, 0, 1, 2)
    for dj in (-2, -1, 0, 1, 2)
    if (di, dj) != (0, 0) and (abs(di), abs(dj)) in ((0, 1), (1, 0), (1, 1), (1, 2), (2, 1))
]


@dataclass
class NavGrid:
    """Occupancy and clearance of one house on a regular grid. Cell (i, j) has its centre at
    origin + ((j + 0.5) * res, (i + 0.5) * res): rows are y, columns x."""

    origin: np.ndarray  # (2,) [m] world xy of the grid's lower-left corner
    res: float  # [m]
    clearance: np.ndarray  # (H, W) [m] distance from each cell centre to the nearest obstacle (<= 0 inside)
    inflation: float  # [m] clearance a navigable cell needs
    obstacles: list  # (kind, centre (2,), R (2, 2) world-from-geom, half sizes (2,) or radius) per obstacle

    @property
    def navigable(self) -> np.ndarray:
        return self.clearance >= self.inflation

    @property
    def occupied(self) -> np.ndarray:
        return self.clearance <= 0.0

    def cell(self, xy) -> tuple[int, int]:
        j, i = np.floor((np.asarray(xy, float) - self.origin) / self.res).astype(int)
        return int(i), int(j)

    def centre(self, i: int, j: int) -> np.ndarray:
        return self.origin + (np.array([j, i]) + 0.5) * self.res

    def inside(self, i: int, j: int) -> bool:
        return 0 <= i < self.clearance.shape[0] and 0 <= j < self.clearance.shape[1]

    def clearance_at(self, xy: np.ndarray) -> np.ndarray:
        """Exact distance [m] from points (N, 2) (or one point) to the nearest obstacle footprint."""
        return _clearance(np.atleast_2d(np.asarray(xy, float)), self.obstacles).reshape(np.shape(xy)[:-1])

    def segment_navigable(self, a, b, step: float = 0.05) -> bool:
        """Whether every point of the segment a -> b lies in a navigable cell (the fast check plans use; the
        plan margin covers the cell discretisation)."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        points = a + np.linspace(0, 1, n)[:, None] * (b - a)
        jj, ii = np.floor((points - self.origin) / self.res).astype(int).T
        H, W = self.clearance.shape
        if ii.min() < 0 or jj.min() < 0 or ii.max() >= H or jj.max() >= W:
            return False
        return bool(np.all(self.clearance[ii, jj] >= self.inflation))

    # --- geodesic distances ---------------------------------------------------------------------------
    def distance_field(self, goal_xy, inflation: float | None = None) -> np.ndarray:
        """Geodesic distance [m] from every navigable cell to `goal_xy` over the navigation graph (inf where
        unreachable). The goal's cell must be navigable (SceneError otherwise). `inflation`: the clearance a
        cell needs instead of the grid's (0: every free cell, the geodesic of a point)."""
        i, j = self.cell(goal_xy)
        nav = self.navigable if inflation is None else self.clearance >= inflation
        if not (self.inside(i, j) and nav[i, j]):
            raise SceneError(f"goal {np.round(goal_xy, 2).tolist()} is not on a navigable cell")
        D = np.full(nav.shape, np.inf)
        D[i, j] = np.linalg.norm(self.centre(i, j) - np.asarray(goal_xy))
        return _wavefront(D, nav, self.res)

    def geodesic(self, field: np.ndarray, xy) -> float:
        """Geodesic distance [m] from a point to the goal of `field`: the best neighbouring cell's distance
        plus the straight line to its centre (a wider search when the point is off the navigable cells)."""
        x, y = float(xy[0]), float(xy[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            return math.inf
        j = math.floor((x - self.origin[0]) / self.res)
        i = math.floor((y - self.origin[1]) / self.res)
        H, W = field.shape
        if 1 <= i < H - 1 and 1 <= j < W - 1:  # the common case, in plain floats (called every step)
            best = math.inf
            for a in (i - 1, i, i + 1):
                cy = self.origin[1] + (a + 0.5) * self.res
                for b in (j - 1, j, j + 1):
                    value = field[a, b]
                    if value < math.inf:
                        cx = self.origin[0] + (b + 0.5) * self.res
                        best = min(best, float(value) + math.hypot(cx - x, cy - y))
            if best < math.inf:
                return best
        for r in (1, 3, 6):
            i0, i1 = max(i - r, 0), min(i + r + 1, field.shape[0])
            j0, j1 = max(j - r, 0), min(j + r + 1, field.shape[1])
            if i0 >= i1 or j0 >= j1:  # more than r cells off the grid (a negative end would wrap around)
                continue
            block = field[i0:i1, j0:j1]
            if np.isfinite(block).any():
                ii, jj = np.mgrid[i0:i1, j0:j1]
                centres = self.origin + (np.stack([jj, ii], -1) + 0.5) * self.res
                total = block + np.linalg.norm(centres - np.asarray(xy, float), axis=-1)
                return float(total.min())
        return float("inf")

    def geodesic_points(self, field: np.ndarray, points: np.ndarray) -> np.ndarray:
        """`geodesic` for many points (N, 2) at once, over their 3x3 cell neighbourhoods (inf where none of
        those cells is reachable).  (N,)"""
        points = np.asarray(points, float)
        j, i = np.floor((points - self.origin) / self.res).astype(int).T
        H, W = field.shape
        best = np.full(len(points), np.inf)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                ok = (a >= 0) & (a < H) & (b >= 0) & (b < W)
                a, b = np.clip(a, 0, H - 1), np.clip(b, 0, W - 1)
                centres = self.origin + (np.stack([b, a], -1) + 0.5) * self.res
                value = np.where(ok, field[a, b], np.inf) + np.linalg.norm(centres - points, axis=1)
                np.minimum(best, value, out=best)
        return best

    def shortest_path(self, field: np.ndarray, start_xy, goal_xy) -> np.ndarray:
        """The shortest path start -> goal as a polyline (K, 2) [m]: descend `field` over the graph from the
        start's cell, then keep only the waypoints line of sight needs. SceneError if unreachable."""
        i, j = self.cell(start_xy)
        if not (self.inside(i, j) and np.isfinite(field[i, j])):
            raise SceneError(
                f"no path from {np.round(start_xy, 2).tolist()} to {np.round(goal_xy, 2).tolist()}"
            )
        cells = [(i, j)]
        H, W = field.shape
        while True:
            best, nxt = field[i, j], None
            for di, dj, _ in MOVES:
                a, b = i + di, j + dj
                if 0 <= a < H and 0 <= b < W and field[a, b] < best - 1e-12:
                    best, nxt = field[a, b], (a, b)
            if nxt is None:
                break
            i, j = nxt
            cells.append(nxt)
        points = (
            [np.asarray(start_xy, float)]
            + [self.centre(*c) for c in cells[1:]]
            + [np.asarray(goal_xy, float)]
        )
        return self._string_pull(points)

    def _string_pull(self, points: list[np.ndarray]) -> np.ndarray:
        out = [points[0]]
        k = 0
        while k < len(points) - 1:
            far = k + 1
            while far + 1 < len(points) and self.segment_navigable(points[k], points[far + 1]):
                far += 1
            out.append(points[far])
            k = far
        return np.array(out)


def _wavefront(D: np.ndarray, nav: np.ndarray, res: float) -> np.ndarray:
    """Relax D over the 16-connected graph of `nav` cells until no distance shrinks."""
    H, W = D.shape
    D[~nav] = np.inf
    while True:
        before = D.copy()
        for di, dj, length in MOVES:
            # D[i, j] <- min(D[i, j], D[i + di, j + dj] + length), between navigable cells only (a value
            # never passes through a blocked cell, not even within one sweep)
            src = D[max(di, 0) : H + min(di, 0), max(dj, 0) : W + min(dj, 0)]
            dst = D[max(-di, 0) : H + min(-di, 0), max(-dj, 0) : W + min(-dj, 0)]
            nav_dst = nav[max(-di, 0) : H + min(-di, 0), max(-dj, 0) : W + min(-dj, 0)]
            np.minimum(dst, np.where(nav_dst, src + length * res, np.inf), out=dst)
        if np.array_equal(D, before):
            return D


def _clearance(points: np.ndarray, obstacles: list) -> np.ndarray:
    """Distance (N,) from each point to the nearest obstacle footprint (negative depth inside boxes)."""
    best = np.full(len(points), np.inf)
    for kind, centre, R, half in obstacles:
        local = (points - centre) @ R  # into the geom's frame
        if kind == "box":
            q = np.abs(local) - half
            outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
            d = outside + np.minimum(np.max(q, axis=1), 0.0)
        else:
            d = np.linalg.norm(local, axis=1) - half
        np.minimum(best, d, out=best)
    return best


def obstacles_of(model: mujoco.MjModel, data: mujoco.MjData) -> list:
    """Footprints of the geoms the base can collide with (after mj_forward), in world xy."""
    base = model.body(BASE_BODY).id
    robot = {b for b in range(model.nbody) if _descends(model, b, base)}
    out = []
    for g in range(model.ngeom):
        if not (model.geom_contype[g] or model.geom_conaffinity[g]) or model.geom_bodyid[g] in robot:
            continue
        kind = model.geom_type[g]
        R = data.geom_xmat[g].reshape(3, 3)
        pos = data.geom_xpos[g]
        size = model.geom_size[g]
        if kind == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            half_z = np.abs(R[2]) @ size  # vertical half extent of the (possibly rotated) box
            entry = ("box", pos[:2].copy(), R[:2, :2].copy(), size[:2].copy())
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            half_z = size[1]
            entry = ("disc", pos[:2].copy(), np.eye(2), float(size[0]))
        else:
            raise SceneError(
                f"geom {model.geom(g).name or g}: type {kind} has no footprint in the occupancy grid"
            )
        if pos[2] + half_z < HEIGHT_BAND[0] or pos[2] - half_z > HEIGHT_BAND[1]:
            continue  # lintels above the doorways, things under the floor
        out.append(entry)
    return out


def _descends(model, body: int, root: int) -> bool:
    while body != 0:
        if body == root:
            return True
        body = model.body_parentid[body]
    return False


def build_grid(model: mujoco.MjModel, size: tuple[float, float], inflation: float | None = None) -> NavGrid:
    """The grid of a house model covering its footprint `size` [m] (plus a cell of border)."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    obstacles = obstacles_of(model, data)
    origin = np.array([-RESOLUTION, -RESOLUTION])
    W = int(np.ceil((size[0] + 2 * RESOLUTION) / RESOLUTION))
    H = int(np.ceil((size[1] + 2 * RESOLUTION) / RESOLUTION))
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    centres = origin + (np.stack([jj, ii], -1).reshape(-1, 2) + 0.5) * RESOLUTION
    clearance = _clearance(centres, obstacles).reshape(H, W)
    inflation = CHASSIS_RADIUS + PLAN_MARGIN if inflation is None else inflation
    return NavGrid(origin, RESOLUTION, clearance, inflation, obstacles)
