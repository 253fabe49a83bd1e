"""The navigation envs: gymnasium contract, determinism, bad actions, the commands on the dynamics, the
collision behaviour, the step cap and early stops."""

import math

import gymnasium as gym
import numpy as np
import pytest

from onevla.errors import ActionError, ConfigError, EpisodeEndedError
from onevla.sim import contracts as C
from onevla.sim.nav.episodes import NavEpisode
from onevla.sim.nav.house import DOOR_WIDTH, WALL_HALF, Door, House, Room
from onevla.sim.nav.world import build_world
from onevla.sim.robots.diffdrive import CHASSIS_RADIUS

FAST = {"image_size": 56}


def command(index: int) -> np.ndarray:
    """A unified action whose argmax over dims 0-3 is `index`, with junk in the manipulation dims."""
    a = np.full(C.ACTION_DIM, 0.3, dtype=np.float32)
    a[C.NAV_SLICE] = 0.1
    a[index] = 0.9
    return a


@pytest.fixture(scope="module")
def env():
    e = gym.make("OneVLA/Nav-R2R-v0", **FAST)
    yield e
    e.close()


def test_observation_follows_the_contract(env):
    obs, info = env.reset(seed=3)
    assert set(obs) == set(C.OBS_KEYS) and obs[C.OBS_TASK] == C.TASK_NAVI
    assert (
        obs[C.OBS_IMAGES][C.CAM_EGO].shape == (56, 56, 3) and obs[C.OBS_IMAGES][C.CAM_EGO].dtype == np.uint8
    )
    assert obs[C.OBS_STATE].shape == (C.STATE_DIM,) and not obs[C.OBS_STATE].any()  # nav state: zeros
    assert obs[C.OBS_INSTRUCTION] and len(obs[C.OBS_INSTRUCTION]) <= C.MAX_INSTRUCTION_LEN
    for key in C.NAV_METRIC_KEYS:
        assert key in info
    assert not info[C.INFO_SUCCESS] and info[C.INFO_ELAPSED_STEPS] == 0


def _rollout(e, seed: int, actions) -> list:
    obs, info = e.reset(seed=seed)
    out = [(obs[C.OBS_IMAGES][C.CAM_EGO].copy(), info)]
    for a in actions:
        obs, r, term, trunc, info = e.step(a)
        out.append((obs[C.OBS_IMAGES][C.CAM_EGO].copy(), r, term, trunc, info))
    return out


def test_same_seed_in_two_envs_gives_identical_episodes():
    rng = np.random.default_rng(0)
    actions = [command(int(k)) for k in rng.integers(0, 3, 25)]
    a, b = (gym.make("OneVLA/Nav-RxR-v0", **FAST) for _ in range(2))
    try:
        for x, y in zip(_rollout(a, 9, actions), _rollout(b, 9, actions), strict=True):
            assert np.array_equal(x[0], y[0]) and x[1:] == y[1:]
    finally:
        a.close()
        b.close()


def test_reset_is_a_function_of_the_seed_alone(env):
    first = _rollout(env, 42, [command(0)] * 3)
    _rollout(env, 7, [command(1)] * 2)
    again = _rollout(env, 42, [command(0)] * 3)
    for x, y in zip(first, again, strict=True):
        assert np.array_equal(x[0], y[0]) and x[1:] == y[1:]


@pytest.mark.parametrize("bad", [np.full(11, np.nan), np.array([1, 0, 0, np.inf, *[0] * 7])])
def test_non_finite_action_is_rejected_before_the_simulator(env, bad):
    env.reset(seed=1)
    base = env.unwrapped
    before = base.physics_state()
    with pytest.raises(ActionError, match="non-finite"):
        env.step(bad)
    assert np.array_equal(before, base.physics_state())


@pytest.mark.parametrize("shape", [(4,), (10,), (1, 11)])
def test_wrong_shape_action_names_expected_and_given(env, shape):
    env.reset(seed=1)
    with pytest.raises(ActionError) as exc:
        env.step(np.zeros(shape, dtype=np.float32))
    assert "(11,)" in str(exc.value) and str(shape) in str(exc.value)


def test_commands_move_the_base_on_the_dynamics(env):
    """FORWARD 0.25 m and TURN 15 degrees within the controller's tolerances; manipulation dims ignored;
    STOP ends the episode without moving."""
    env.reset(seed=0)
    base = env.unwrapped
    base.place_base(*_open_spot(base), 0.3)
    x0, y0, yaw0 = base.pose()
    env.step(command(C.NAV_FORWARD_INDEX))
    x1, y1, yaw1 = base.pose()
    assert math.hypot(x1 - x0, y1 - y0) == pytest.approx(0.25, abs=0.005)
    assert math.atan2(y1 - y0, x1 - x0) == pytest.approx(yaw0, abs=math.radians(1))
    env.step(command(C.NAV_TURN_LEFT_INDEX))
    assert math.degrees(base.pose()[2] - yaw1) == pytest.approx(15, abs=0.5)
    _, yaw2 = base.pose()[:2], base.pose()[2]
    env.step(command(C.NAV_TURN_RIGHT_INDEX))
    assert math.degrees(base.pose()[2] - yaw2) == pytest.approx(-15, abs=0.5)
    pose = base.pose()
    _, _, terminated, truncated, info = env.step(command(C.NAV_STOP_INDEX))
    assert terminated and not truncated and info[C.INFO_STOPPED] and base.pose() == pose


def test_turn_angle_of_30_degrees_is_an_option():
    e = gym.make("OneVLA/Nav-R2R-v0", turn_deg=30, **FAST)
    try:
        e.reset(seed=0)
        yaw = e.unwrapped.pose()[2]
        e.step(command(C.NAV_TURN_LEFT_INDEX))
        assert math.degrees(e.unwrapped.pose()[2] - yaw) == pytest.approx(30, abs=0.5)
    finally:
        e.close()


def _open_spot(base) -> tuple[float, float]:
    """A point with a metre of free floor around it in the current house."""
    grid = base.world.grid
    cells = np.argwhere((grid.clearance >= 1.0) & (base.world.room_of_cell >= 0))
    return tuple(grid.centre(*cells[len(cells) // 2]))


def test_random_commands_never_take_the_base_through_a_wall(env):
    """A few hundred random commands: the chassis never sinks into an obstacle, and every change of room
    happens through a doorway."""
    rng = np.random.default_rng(1)
    for seed in (2, 5):
        env.reset(seed=seed)
        base = env.unwrapped
        house, grid = base.world.house, base.world.grid
        prev = np.array(base.pose()[:2])
        for _ in range(150):
            env.step(command(int(rng.choice(3, p=[0.7, 0.15, 0.15]))))
            xy = np.array(base.pose()[:2])
            assert float(grid.clearance_at(xy)) >= CHASSIS_RADIUS - 0.015, (seed, xy)
            r0, r1 = house.room_at(prev), house.room_at(xy)
            if r0 is not None and r1 is not None and r0 != r1:
                door = next(d for d in house.doors if set(d.rooms) == {r0, r1})
                mid = (prev + xy) / 2
                assert np.linalg.norm(mid - np.array(door.centre)) < DOOR_WIDTH, (seed, prev, xy)
            prev = xy
        assert base._track.collisions > 0  # the walk met walls, so the check above meant something


@pytest.fixture(scope="module")
def hall():
    """A hand-built house: an empty 8 x 5 m hall with a doorway into a 4 x 5 m office."""
    house = House("train", 0, 0, 0, (12.0, 5.0),
                  (Room(0, "hallway", (0, 0, 8, 5), "grey tile", "white"),
                   Room(1, "office", (8, 0, 12, 5), "dark wood", "grey")),
                  (Door((0, 1), (8.0, 2.5), 1),))  # fmt: skip
    episode = NavEpisode("train", 0, 0, 0, (2.0, 2.5, 0.0), (10.0, 2.5), 1, None,
                         np.array([[2.0, 2.5], [10.0, 2.5]]), 8.0)  # fmt: skip
    return build_world(house), episode


def _drive_at_wall(env, hall, incidence_deg: float, distance: float, steps: int = 6):
    """Drive FORWARD at the hall's south wall from `distance` [m] (centre to the wall's face), meeting it at
    `incidence_deg` (90: head on). -> (along-wall travel [m], smallest centre-to-face gap [m], collisions)"""
    base = env.unwrapped
    base.start_episode(*hall)
    base.place_base(2.0, WALL_HALF + distance, -math.radians(incidence_deg))
    gaps = []
    for _ in range(steps):
        _, _, _, _, info = env.step(command(C.NAV_FORWARD_INDEX))
        gaps.append(base.pose()[1] - WALL_HALF)
    return base.pose()[0] - 2.0, min(gaps), info[C.INFO_COLLISIONS]


def test_base_stops_against_a_wall_met_head_on(env, hall):
    along, gap, collisions = _drive_at_wall(env, hall, 90, 0.6)
    assert abs(along) < 0.02 and gap == pytest.approx(CHASSIS_RADIUS, abs=0.01) and collisions >= 3


def test_base_slides_along_a_wall_met_at_a_shallow_angle(env, hall):
    along, gap, collisions = _drive_at_wall(env, hall, 20, 0.35)
    assert along > 0.6 and gap > CHASSIS_RADIUS - 0.01 and collisions >= 1


def test_step_cap_and_early_stop_options():
    def run(**kwargs):
        e = gym.make("OneVLA/Nav-R2R-v0", **FAST, **kwargs)
        try:
            e.reset(seed=4)
            for k in range(1, 40):
                _, _, term, trunc, info = e.step(command(C.NAV_TURN_LEFT_INDEX))  # spins: no progress
                if term or trunc:
                    return k, term, trunc, info
        finally:
            e.close()
        return None

    assert run(max_steps=5)[:3] == (5, False, True)
    k, term, trunc, info = run(force_stop_after=7)
    assert (k, term, trunc) == (7, True, False) and info[C.INFO_FORCED_STOP] and info[C.INFO_STOPPED]
    k, term, _, info = run(stop_after_no_progress=4)
    assert (k, term) == (4, True) and info[C.INFO_FORCED_STOP]
    cap, _, trunc, _ = run(relative_cap=1.0)
    assert trunc and cap >= 12  # about the reference length in FORWARD steps (episodes are 3 m or more)


@pytest.mark.parametrize(
    ("field", "value", "valid"),
    [("style", "cvdn", "r2r"), ("split", "test", "val_unseen"), ("turn_deg", 20, "30"),
     ("image_size", 100, "28"), ("cameras", ("wrist",), "ego"), ("max_steps", 0, "positive"),
     ("force_stop_after", 0, "positive"), ("relative_cap", 0.5, ">= 1"), ("success_radius", 0, "positive")],
)  # fmt: skip
def test_bad_config_value_is_a_config_error(field, value, valid):
    with pytest.raises(ConfigError) as exc:
        gym.make("OneVLA/Nav-R2R-v0", **{field: value})
    assert field in str(exc.value) and valid in str(exc.value)


def _nav(p_forward, p_left, p_right, p_stop) -> np.ndarray:
    """A unified action with these dims 0-3 and junk in the manipulation dims."""
    return np.array([p_forward, p_left, p_right, p_stop, *[0.02] * 7], dtype=np.float32)


@pytest.mark.parametrize(
    ("action", "why"),
    [(np.zeros(C.ACTION_DIM, np.float32), "all are zero"),  # the manipulation no-op: not FORWARD
     (_nav(1, 1, 0, 0), "tie"), (_nav(0.25, 0.25, 0.25, 0.25), "tie"), (_nav(0, 0.3, 0, 0.3), "tie"),
     (_nav(-0.5, 0, 0, 0.2), "negative"), (_nav(-1, -2, -3, -4), "negative")],
    ids=["zeros", "two_hot", "uniform", "tie_turn_stop", "negative", "logits"],
)  # fmt: skip
def test_action_without_one_largest_nav_score_is_rejected_before_anything_moves(env, action, why):
    env.reset(seed=1)
    base = env.unwrapped
    env.step(command(C.NAV_TURN_LEFT_INDEX))  # some history, so "unchanged" is not just the reset state
    before, steps = base.physics_state(), base._track.steps
    with pytest.raises(ActionError) as exc:
        env.step(action)
    message = str(exc.value)
    assert why in message and "one strictly largest" in message and "non-negative" in message
    given = zip(C.ACTION_NAMES[C.NAV_SLICE], action[C.NAV_SLICE].tolist(), strict=True)
    assert all(f"{name}={value:g}" in message for name, value in given)  # the dims and their values
    assert np.array_equal(before, base.physics_state()) and base._track.steps == steps


def test_nav_scores_run_their_largest_as_given_not_after_clipping(env):
    """Scores above 1 are not clipped into a tie first: (2, 3, 0, 0) turns left (clipped, it was FORWARD)."""
    env.reset(seed=0)
    *_, info = env.step(_nav(2, 3, 0, 0))
    assert info[C.INFO_COMMAND] == "turn_left"


def test_every_nav_action_producer_satisfies_the_rule(env):
    """The expert's one-hots (its DART-style random commands too), an integer one-hot, and samples of the
    action space all select a command; so the env never refuses them."""
    from onevla.sim.nav.expert import NavExpert, NavExpertConfig, one_hot

    for k in range(len(C.NAV_COMMANDS)):
        assert C.nav_command(one_hot(k)) == k
        assert C.nav_command(one_hot(k).astype(np.int64)) == k
    env.reset(seed=2)
    expert = NavExpert(env.unwrapped, NavExpertConfig(p_random=0.5))
    expert.reset(2)
    steps = [expert.act() for _ in range(20)]
    assert all(C.nav_command(s.action) == int(s.action.argmax()) for s in steps)
    assert any(not np.array_equal(s.action, s.label) for s in steps)  # random commands were among them
    space = env.action_space
    space.seed(0)
    assert all(C.nav_command(a) == int(a[C.NAV_SLICE].argmax()) for a in (space.sample() for _ in range(200)))


def test_step_after_stop_raises_and_leaves_state_and_metrics_untouched(env):
    env.reset(seed=3)
    base = env.unwrapped
    env.step(command(C.NAV_FORWARD_INDEX))
    *_, terminated, _, info = env.step(command(C.NAV_STOP_INDEX))
    assert terminated
    before = base.physics_state()
    for action in (command(C.NAV_FORWARD_INDEX), command(C.NAV_STOP_INDEX)):
        with pytest.raises(EpisodeEndedError, match=r"terminated at step 2.*reset\(\)"):
            env.step(action)
    assert np.array_equal(before, base.physics_state())
    assert base._info(done=True) == info  # the metrics are those of the end
    env.reset(seed=3)
    env.step(command(C.NAV_FORWARD_INDEX))  # a reset starts a new episode that steps again


@pytest.mark.parametrize("blow_up", ["velocity", "nan_position"])
def test_navigation_divergence_ends_the_episode_as_failed_and_later_steps_raise(make_env, blow_up):
    """A blown-up physics step (the base flung at 1e6 m/s, or a NaN in its position; MuJoCo resets its data
    and counts a warning) ends the episode: terminated, not truncated, failed as diverged, never a success,
    its metrics those of the last sane pose (the reset base lands anywhere, even off the house's grid);
    after it `step` raises and moves nothing."""
    env = make_env("OneVLA/Nav-R2R-v0", cameras=(C.CAM_EGO,))
    forward = np.zeros(C.ACTION_DIM, dtype=np.float32)
    forward[C.NAV_FORWARD_INDEX] = 1.0  # one-hot on the navigation dims 0-3
    env.reset(seed=0)
    *_, terminated, truncated, sane = env.step(forward)
    assert not terminated and not truncated and sane[C.INFO_FAILURE_REASON] is None
    base = env.unwrapped
    if blow_up == "velocity":
        dof = base.model.joint("base_free").dofadr[0]
        base.data.qvel[dof : dof + 6] = 1e6  # the base's free-joint velocities: far beyond anything stable
    else:
        base.data.qpos[base.model.joint("base_free").qposadr[0]] = np.nan
    _, reward, terminated, truncated, info = env.step(forward)
    assert terminated and not truncated
    assert info[C.INFO_FAILURE_REASON] == C.FAIL_DIVERGED
    assert not info[C.INFO_SUCCESS] and reward == 0.0 and info[C.INFO_SDTW] == 0.0
    assert info[C.INFO_ELAPSED_STEPS] == 2
    for key in (C.INFO_PATH_LENGTH, C.INFO_DISTANCE_TO_GOAL, C.INFO_ORACLE_SUCCESS, C.INFO_NDTW):
        assert info[key] == sane[key], key
    before = base.physics_state()
    with pytest.raises(EpisodeEndedError, match=r"terminated at step 2.*reset\(\)"):
        env.step(forward)
    assert np.array_equal(before, base.physics_state(), equal_nan=True)


@pytest.mark.parametrize("xy", [(-1.0, -1.0), (-0.5, 0.3), (-13.5, 2.07), (1e9, 1e9), (np.nan, 0.0)])
def test_geodesic_of_a_point_off_the_grid_is_a_number_not_an_error(make_env, xy):
    env = make_env("OneVLA/Nav-R2R-v0", cameras=(C.CAM_EGO,))
    env.reset(seed=0)
    base = env.unwrapped
    distance = base.distance_to_goal(xy)
    assert distance > 0 and (np.isfinite(distance) or distance == np.inf)


# Found in closed loop, each a policy pushing the base into walls until the episode's NE was inf, and the
# table's mean NE with it: RxR val_unseen seed 2, a corner whose gaps are wider than the chassis but narrower
# than the plans' margin; seed 11, a room corner reached through a gap the 10 cm grid measures narrower than
# the chassis (the final pose of that episode under the navi-1200 checkpoint of studies/navigation.toml).
@pytest.mark.parametrize("seed, pocket", [(2, (0.235, 6.422)), (11, (7.1947, 2.7152))])
def test_a_pocket_the_dynamics_reach_off_the_navigation_graph_has_a_finite_distance(make_env, seed, pocket):
    env = make_env("OneVLA/Nav-RxR-v0", split="val_unseen", cameras=(C.CAM_EGO,))
    env.reset(seed=seed)
    base = env.unwrapped
    grid = base.world.grid
    assert grid.geodesic(base.goal_field, pocket) == np.inf  # off the navigation graph ...
    assert 0.0 < grid.clearance_at(np.array(pocket)) < grid.inflation  # ... in free space
    straight = math.dist(pocket, base.layout.episode.goal)
    assert straight <= base.distance_to_goal(pocket) < 3 * straight
    # on the graph, the distance is the graph's, as before
    start = base.layout.episode.start[:2]
    assert base.distance_to_goal(start) == grid.geodesic(base.goal_field, start)
