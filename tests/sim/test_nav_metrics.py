"""VLN-CE's metrics on hand-computed trajectories (sim/nav/metrics.py)."""

import math

import numpy as np
import pytest

from onevla.sim.nav import metrics as M


def test_path_length_sums_straight_steps():
    assert M.path_length(np.array([[0, 0], [3, 4], [3, 6]])) == pytest.approx(7.0)
    assert M.path_length(np.array([[1, 1]])) == 0.0


def test_success_and_oracle_success_use_the_radius():
    distances = [3.0, 0.9, 2.0]  # geodesic distance after each step; the episode ended at 2.0 m
    assert not M.success(distances[-1], radius=1.0)
    assert M.oracle_success(distances, radius=1.0)
    assert not M.oracle_success(distances, radius=0.5)
    assert M.success(1.0, radius=1.0)  # on the radius counts


def test_spl_is_success_weighted_by_the_shorter_of_shortest_and_travelled():
    assert M.spl(True, shortest=4.0, travelled=5.0) == pytest.approx(0.8)
    assert M.spl(True, shortest=4.0, travelled=3.0) == pytest.approx(1.0)  # l / max(l, p)
    assert M.spl(False, shortest=4.0, travelled=4.0) == 0.0


def test_ndtw_of_the_reference_itself_is_one():
    ref = np.array([[0, 0], [1, 0], [2, 0]], float)
    assert M.dtw(ref, ref) == 0.0
    assert M.ndtw(ref, ref) == 1.0


def test_ndtw_of_a_parallel_trajectory_by_hand():
    """Q runs 1 m beside R: DTW = 1 + 1, nDTW = exp(-2 / (|R| * d_th)) = exp(-1) with d_th = 1."""
    ref = np.array([[0, 0], [1, 0]], float)
    query = np.array([[0, 1], [1, 1]], float)
    assert M.dtw(query, ref) == pytest.approx(2.0)
    assert M.ndtw(query, ref, radius=1.0) == pytest.approx(math.exp(-1.0))
    assert M.ndtw(query, ref, radius=2.0) == pytest.approx(math.exp(-0.5))


def test_dtw_warps_time_by_hand():
    """Q skips R's middle point: costs Q0 = (0, 1, 2), Q1 = (2, 1, 0); the best alignment is Q0-R0, Q1-R1,
    Q1-R2 with cost 0 + 1 + 0 = 1, so nDTW = exp(-1 / 3)."""
    ref = np.array([[0, 0], [1, 0], [2, 0]], float)
    query = np.array([[0, 0], [2, 0]], float)
    assert M.dtw(query, ref) == pytest.approx(1.0)
    assert M.ndtw(query, ref, radius=1.0) == pytest.approx(math.exp(-1 / 3))
    assert M.sdtw(True, query, ref, radius=1.0) == pytest.approx(math.exp(-1 / 3))
    assert M.sdtw(False, query, ref, radius=1.0) == 0.0


def test_incremental_dtw_equals_the_full_matrix():
    rng = np.random.default_rng(0)
    ref, query = rng.uniform(0, 5, (9, 2)), rng.uniform(0, 5, (13, 2))
    # The textbook recursion over the whole (N, M) matrix.
    cost = np.linalg.norm(query[:, None] - ref[None], axis=2)
    D = np.full((len(query) + 1, len(ref) + 1), np.inf)
    D[0, 0] = 0
    for i in range(1, len(query) + 1):
        for j in range(1, len(ref) + 1):
            D[i, j] = cost[i - 1, j - 1] + min(D[i - 1, j], D[i, j - 1], D[i - 1, j - 1])
    assert M.dtw(query, ref) == pytest.approx(D[-1, -1])


def test_resample_spaces_points_along_the_path():
    points = M.resample(np.array([[0, 0], [1, 0], [1, 1]], float), spacing=0.25)
    assert len(points) == 9
    assert (
        np.allclose(points[0], [0, 0]) and np.allclose(points[-1], [1, 1]) and np.allclose(points[4], [1, 0])
    )
    assert np.allclose(np.linalg.norm(np.diff(points, axis=0), axis=1), 0.25)


def test_default_success_radius_is_reported_and_fits_the_houses():
    from onevla.sim.nav.house import MIN_ROOM

    assert M.SUCCESS_RADIUS == 1.0 and M.SUCCESS_RADIUS < MIN_ROOM / 2  # inside the goal's room
