"""VLN-CE's navigation metrics, implemented once (the env's info carries them; eval reads them from there).

Definitions (Anderson et al. 2018 "On Evaluation of Embodied Navigation Agents"; Ilharco et al. 2019
"General Evaluation for Instruction Conditioned Navigation using Dynamic Time Warping"; Krantz et al. 2020
VLN-CE):
- NE: the geodesic distance from where the episode ended to the goal.
- SR: NE <= the success radius (VLN-CE judges at the end of the episode: STOP, or the step cap, which
  acts as STOP).
- OSR: some position of the trajectory was within the success radius of the goal.
- TL: the length of the trajectory, the sum of the straight steps between successive positions.
- SPL = S * l / max(l, p), with l the shortest-path (geodesic) length start -> goal and p = TL.
- nDTW = exp(-DTW(Q, R) / (|R| * d_th)), DTW with Euclidean point distances between the trajectory Q and
  the reference path R sampled as points, |R| the number of reference points, d_th the success radius.
- SDTW = S * nDTW.

Success radius: VLN-CE uses 3 m in Matterport homes, about a room's width there. Our rooms are 2.4-5 m
across, so 3 m would count a stop in the neighbouring room as a success. `SUCCESS_RADIUS` = 1.0 m keeps a
successful stop inside the goal's room and beside its landmark (a landmark goal lies 0.35-0.9 m from the
piece), and is four FORWARD steps: the same ratio to the agent's step as 3 m to R2R's typical room.
"""

import math

import numpy as np

SUCCESS_RADIUS = 1.0  # [m] (see the module docstring)
REFERENCE_SPACING = 0.25  # [m] the reference path is sampled every FORWARD step for nDTW


def path_length(points: np.ndarray) -> float:
    """TL: the length [m] of a polyline (N, 2) (0 for fewer than two points)."""
    points = np.asarray(points, float)
    if len(points) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def success(final_distance: float, radius: float = SUCCESS_RADIUS) -> bool:
    """SR of one episode: ended within `radius` [m] (geodesic) of the goal."""
    return bool(final_distance <= radius)


def oracle_success(distances, radius: float = SUCCESS_RADIUS) -> bool:
    """OSR of one episode: some position was within `radius` of the goal (distances: geodesic, per step)."""
    return bool(np.min(np.asarray(distances, float)) <= radius)


def spl(is_success: bool, shortest: float, travelled: float) -> float:
    """S * l / max(l, p). `shortest` (l) and `travelled` (p) in metres."""
    if not is_success:
        return 0.0
    return float(shortest / max(shortest, travelled)) if shortest > 0 else 1.0


def dtw(query: np.ndarray, reference: np.ndarray) -> float:
    """Dynamic time warping distance [m] between point sequences (N, 2) and (M, 2), Euclidean costs."""
    acc = DTWAccumulator(reference)
    for q in np.asarray(query, float):
        acc.add(q)
    return acc.dtw


def ndtw(query: np.ndarray, reference: np.ndarray, radius: float = SUCCESS_RADIUS) -> float:
    """nDTW = exp(-DTW / (|R| * radius))."""
    return float(math.exp(-dtw(query, reference) / (len(reference) * radius)))


def sdtw(is_success: bool, query: np.ndarray, reference: np.ndarray, radius: float = SUCCESS_RADIUS) -> float:
    return float(is_success) * ndtw(query, reference, radius)


def resample(path: np.ndarray, spacing: float = REFERENCE_SPACING) -> np.ndarray:
    """Points every `spacing` [m] along a polyline (K, 2), its first and last vertices included.  (M, 2)"""
    path = np.asarray(path, float)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    total = float(seg.sum())
    if total == 0:
        return path[:1].copy()
    n = max(1, math.ceil(total / spacing))
    return point_along(path, np.linspace(0.0, total, n + 1))


def point_along(path: np.ndarray, distances) -> np.ndarray:
    """The points `distances` [m] along a polyline (K, 2) from its first vertex, its last one beyond its
    end.  (len(distances), 2)"""
    path = np.asarray(path, float)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s = np.asarray(distances, float)
    return np.stack([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])], axis=1)


class DTWAccumulator:
    """DTW against a fixed reference, one query point at a time (the env adds a point per step): keeps the
    last row of the cost matrix, so each point costs O(|R|) and the full matrix is never stored."""

    def __init__(self, reference: np.ndarray):
        self.reference = np.asarray(reference, float)
        self.row: list[float] | None = None  # accumulated costs D[i, :] of the last query point

    def add(self, point) -> None:
        cost = np.linalg.norm(self.reference - np.asarray(point, float), axis=1).tolist()
        row = [0.0] * len(cost)
        prev = self.row
        if prev is None:  # D[0, j] = c[0, j] + D[0, j - 1]
            acc = 0.0
            for j, c in enumerate(cost):
                acc += c
                row[j] = acc
        else:  # D[i, j] = c[i, j] + min(D[i-1, j], D[i, j-1], D[i-1, j-1])
            row[0] = cost[0] + prev[0]
            for j in range(1, len(cost)):
                row[j] = cost[j] + min(prev[j], row[j - 1], prev[j - 1])
        self.row = row

    @property
    def dtw(self) -> float:
        return float("inf") if self.row is None else float(self.row[-1])

    def ndtw(self, radius: float = SUCCESS_RADIUS) -> float:
        return 0.0 if self.row is None else float(math.exp(-self.dtw / (len(self.reference) * radius)))
