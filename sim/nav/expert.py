"""A shortest-path expert for the navigation envs: it follows the geodesic to the goal with the discrete
commands, emits unified actions (a one-hot over dims 0-3) and says why at each step.

Privileged: it reads the base's pose and the goal's geodesic distance field from the env (as Habitat's
ShortestPathFollower does). Each step it looks `lookahead` metres down the field from where it stands,
takes the farthest point of that descent it can drive to in a straight line, and turns toward it until the
heading is within half a turn; then FORWARD, unless the 0.25 m ahead would bring the chassis within
`safety` of an obstacle or not closer to the goal, in which case it turns instead. It stops within
`stop_distance` of the goal (well inside the success radius).

Perturbation (DART-style, Laskey et al. 2017, as the Bridge expert's): with probability `p_random` the
executed command is a random FORWARD/TURN (never STOP, which would end the episode), while the label stays the
expert's clean command; the next step corrects from wherever the random command left the base.
"""

import math
from dataclasses import dataclass

import numpy as np

from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.sim.nav.instructions import piece_name
from onevla.sim.nav.navgrid import MOVES
from onevla.sim.robots.diffdrive import CHASSIS_RADIUS

_TURN_WORD = {C.NAV_TURN_LEFT_INDEX: "left", C.NAV_TURN_RIGHT_INDEX: "right"}


@dataclass(frozen=True)
class NavExpertConfig:
    """How the expert follows the path and how it is perturbed while recording."""

    lookahead: float = 1.0  # [m] of geodesic descent it aims along
    stop_distance: float = 0.2  # [m] geodesic distance to the goal at which it stops
    safety: float = 0.03  # [m] clearance beyond the chassis radius a FORWARD step must keep
    p_random: float = 0.0  # probability of executing a random command instead (labels stay clean)

    def __post_init__(self):
        for name in ("lookahead", "stop_distance"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"NavExpertConfig.{name} must be positive; got {getattr(self, name)}")
        if self.safety < 0:
            raise ConfigError(f"NavExpertConfig.safety must be >= 0; got {self.safety}")
        if not 0 <= self.p_random < 1:
            raise ConfigError(f"NavExpertConfig.p_random must be in [0, 1); got {self.p_random}")


@dataclass
class NavExpertStep:
    """One step: the executed action, the clean label, the command's name as phase, and the reasoning."""

    action: np.ndarray  # (11,) float32 one-hot over dims 0-3, executed (random with probability p_random)
    label: np.ndarray  # (11,) float32 the expert's clean one-hot
    phase: str  # the label's command name (NAV_COMMANDS); "done" once it stops
    cot: str
    command: int  # the label's command index


def one_hot(command: int) -> np.ndarray:
    a = np.zeros(C.ACTION_DIM, dtype=np.float32)
    a[command] = 1.0
    return a


class NavExpert:
    """Shortest-path follower on a `NavEnv` (pass `env.unwrapped`)."""

    def __init__(self, env, config: NavExpertConfig = NavExpertConfig()):
        self.env = env
        self.config = config
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 8191])

    # --- geometry -------------------------------------------------------------------------------------
    def _descent(self, xy: np.ndarray, length: float) -> list[np.ndarray]:
        """Points every cell down the goal's distance field from `xy`, about `length` metres of them."""
        grid, field = self.env.world.grid, self.env.goal_field
        i, j = grid.cell(xy)
        H, W = field.shape
        if not grid.inside(i, j) or not np.isfinite(field[i, j]):  # off the graph: nearest reachable cell
            block = [
                (field[a, b] + math.hypot(a - i, b - j) * grid.res, a, b)
                for a in range(max(i - 4, 0), min(i + 5, H))
                for b in range(max(j - 4, 0), min(j + 5, W))
                if np.isfinite(field[a, b])
            ]
            if not block:
                return []
            _, i, j = min(block)
        points, travelled = [grid.centre(i, j)], 0.0
        while travelled < length:
            best, nxt = field[i, j], None
            for di, dj, step in MOVES:
                a, b = i + di, j + dj
                if 0 <= a < H and 0 <= b < W and field[a, b] < best - 1e-12:
                    best, nxt, hop = field[a, b], (a, b), step
            if nxt is None:
                break
            i, j = nxt
            travelled += hop * grid.res
            points.append(grid.centre(i, j))
        return points

    def _aim(self, xy: np.ndarray) -> np.ndarray:
        """The point it steers toward: the goal if in reach and sight, else the farthest visible point of
        the descent."""
        env = self.env
        goal = np.asarray(env.layout.episode.goal)
        if env.distance_to_goal(xy) <= self.config.lookahead and self._visible(xy, goal):
            return goal
        points = self._descent(xy, self.config.lookahead)
        if not points:
            return goal
        target = points[0]
        for p in points[1:]:
            if self._visible(xy, p):
                target = p
        return target if np.linalg.norm(target - xy) > 0.05 else (points[-1] if len(points) > 1 else goal)

    def _visible(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Line of sight for the base's disc; the first 0.1 m is exempt (it may start near a wall)."""
        d = b - a
        n = np.linalg.norm(d)
        if n < 0.1:
            return True
        return self.env.world.grid.segment_navigable(a + d * (0.1 / n), b)

    # --- policy ---------------------------------------------------------------------------------------
    def plan(self) -> tuple[int, str]:
        """The clean command and its reasoning at the current state.

        The heading it wants points at the farthest point of the geodesic descent it can see within
        `lookahead` (the path's next corner, or the goal). Among the headings k turns away (k = -K .. K, a
        full circle) it takes the one nearest that direction whose FORWARD step keeps the chassis `safety`
        from every obstacle and gets closer to the goal: FORWARD if that is the current heading, else a turn
        toward it. Both depend on the position only, so a turn toward it never flips back."""
        env = self.env
        x, y, yaw = env.pose()
        xy = np.array([x, y])
        dist = env.distance_to_goal(xy)
        where = self._where(xy, dist)
        if dist <= self.config.stop_distance:
            return C.NAV_STOP_INDEX, f"{where} I am at the goal, so I stop."
        target = self._aim(xy)
        want = math.atan2(target[1] - y, target[0] - x)
        turn, step = env.controller.turn, env.commands.forward
        K = math.ceil(math.pi / turn)
        ks = np.arange(-K, K + 1)
        headings = yaw + ks * turn
        unit = np.stack([np.cos(headings), np.sin(headings)], axis=1)
        ahead, mid = xy + step * unit, xy + 0.5 * step * unit
        grid = env.world.grid
        clear = grid.clearance_at(np.concatenate([mid, ahead])).reshape(2, -1).min(axis=0)
        left = grid.geodesic_points(env.goal_field, ahead)
        off = np.abs((headings - want + np.pi) % (2 * np.pi) - np.pi)
        cost = off + 1e-3 * np.abs(ks)  # ties: fewer turns
        safe = clear >= CHASSIS_RADIUS + self.config.safety
        improving = safe & (left < dist - 0.02)
        if not improving.any() and dist <= 0.5 * env.config.success_radius:
            return (
                C.NAV_STOP_INDEX,
                f"{where} No step brings me closer; I am close enough to the goal, so I stop.",
            )
        allowed = improving if improving.any() else safe
        if not allowed.any():
            return (
                C.NAV_TURN_LEFT_INDEX,
                f"{where} Every way forward is blocked, so I turn left to look for one.",
            )
        best = int(np.argmin(np.where(allowed, cost, np.inf)))
        k = int(ks[best])
        if k == 0:
            return C.NAV_FORWARD_INDEX, f"{where} The path continues straight ahead, so I move forward."
        side = C.NAV_TURN_LEFT_INDEX if k > 0 else C.NAV_TURN_RIGHT_INDEX
        deg = round(abs(k) * math.degrees(turn))
        return (
            side,
            f"{where} The way on is {deg} degrees to my {_TURN_WORD[side]}, so I turn {_TURN_WORD[side]}.",
        )

    def _where(self, xy: np.ndarray, dist: float) -> str:
        env = self.env
        house, episode = env.world.house, env.layout.episode
        room = house.room_at(xy)
        here = f"I am in the {house.rooms[room].type}." if room is not None else "I am in a doorway."
        goal = (
            piece_name(env.world, episode.goal_piece)
            if episode.goal_piece is not None
            else f"the middle of the {house.rooms[episode.goal_room].type}"
        )
        text = f"{here} The goal, {goal}, is {dist:.1f} m away."
        ahead = self._descent(xy, 2.5)
        nxt = next((r for p in ahead if (r := house.room_at(p)) is not None and r != room), None)
        if nxt is not None:
            text += f" The next doorway leads into the {house.rooms[nxt].type}."
        return text

    def act(self, obs: dict | None = None) -> NavExpertStep:
        """The next action. `obs` is unused (the expert is privileged) but accepted like a policy's."""
        command, cot = self.plan()
        label = one_hot(command)
        executed = command
        if (
            self.config.p_random > 0
            and command != C.NAV_STOP_INDEX
            and self.rng.uniform() < self.config.p_random
        ):
            executed = int(self.rng.integers(3))  # FORWARD, TURN_LEFT or TURN_RIGHT
        phase = "done" if command == C.NAV_STOP_INDEX else C.NAV_COMMANDS[command]
        return NavExpertStep(action=one_hot(executed), label=label, phase=phase, cot=cot, command=command)
