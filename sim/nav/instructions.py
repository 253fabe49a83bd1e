"""Instructions written from an episode's reference path, in two styles:

- R2R-like: one to three sentences, about 30 words: the rooms left and entered, the turns at doorways, a
  landmark or two, where to stop (Anderson et al. 2018).
- RxR-like: long, dense and egocentric: what the agent sees from where it stands, colours of walls and
  floors, which side things pass on, counts, distances in metres, and a description of the goal
  (Ku et al. 2020).

Both come from the same analysis of the path (`analyse_path`): the rooms it runs through, the doorway and
the turn at each room change, the landmarks beside it (a piece whose footprint is within `NEAR_PATH` of the
path, in the room the path is in there) with the side they pass on. Wording is drawn from alternatives with
an rng seeded by the episode seed and the style. Every room or piece a text names is recorded in
`Instruction.refs`, so tests can check that each is on or beside the path.

Frames: world xy; "left" is counter-clockwise of the direction of travel.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from onevla.assets.furniture import FURNITURE, SAID_COLOUR
from onevla.errors import SceneError
from onevla.sim.contracts import MAX_INSTRUCTION_LEN
from onevla.sim.nav.episodes import NavEpisode, footprint_distance
from onevla.sim.nav.world import World

STYLES = ("r2r", "rxr")
NEAR_PATH = 1.2  # [m] a landmark this close to the path (footprint to path) is "beside the path"
SAMPLE = 0.1  # [m] spacing of the points the analysis samples the path at
TURN_MIN = math.radians(35)  # a heading change smaller than this is "straight on"


@dataclass
class Instruction:
    style: str
    text: str
    refs: list[tuple[str, int]] = field(default_factory=list)  # ("room" | "piece", index) of every name used

    def mentions(self) -> list[list]:
        return [list(r) for r in self.refs]


@dataclass
class Passing:
    piece: int
    s: float  # [m] arc length of the path point nearest to it
    side: str  # "left" | "right" | "ahead"
    distance: float  # [m] footprint to path


@dataclass
class Segment:
    """The part of the path inside one room."""

    room: int
    s0: float  # [m] arc length where the path enters the room
    s1: float  # [m] where it leaves
    turn_in: str | None  # heading change entering the room through the doorway: left | right | None
    passing: list[Passing] = field(default_factory=list)


@dataclass
class PathAnalysis:
    segments: list[Segment]
    start_turn: str  # how to face the path's first stretch: "ahead" | "left" | "right" | "around"
    start_angle: float  # [deg] the turn that faces it (positive: left)
    length: float  # [m] of the reference path
    final_turn: str | None  # the path's last bend before the goal: left | right | None


# --- analysis ---------------------------------------------------------------------------------------------
def _dense(path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], max(2, math.ceil(cum[-1] / SAMPLE) + 1))
    pts = np.stack([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])], axis=1)
    return pts, s


def _heading(pts: np.ndarray, k0: int, k1: int) -> float:
    d = pts[min(k1, len(pts) - 1)] - pts[max(k0, 0)]
    return math.atan2(d[1], d[0])


def _turn_word(delta: float) -> str | None:
    delta = (delta + math.pi) % (2 * math.pi) - math.pi
    if abs(delta) < TURN_MIN:
        return None
    return "left" if delta > 0 else "right"


def analyse_path(world: World, episode: NavEpisode) -> PathAnalysis:
    house = world.house
    pts, s = _dense(np.asarray(episode.reference_path, float))
    rooms = np.array([house.room_at(p) if house.room_at(p) is not None else -1 for p in pts])
    # Points on the wall line (inside no room) belong to the room before them.
    for k in range(len(rooms)):
        if rooms[k] < 0:
            rooms[k] = rooms[k - 1] if k else rooms[min(k + 1, len(rooms) - 1)]
    segments: list[Segment] = []
    lookaround = int(1.0 / SAMPLE)  # compare headings 1 m before and after a doorway
    for k, r in enumerate(rooms):
        if not segments or segments[-1].room != r:
            if segments:
                segments[-1].s1 = float(s[k])
            turn = (
                _turn_word(_heading(pts, k, k + lookaround) - _heading(pts, k - lookaround, k))
                if segments
                else None
            )
            segments.append(Segment(int(r), float(s[k]), float(s[-1]), turn))
    # Landmarks beside the path, each in the segment of its nearest path point.
    for piece in house.furniture:
        if not FURNITURE[piece.type].landmark:
            continue
        d = footprint_distance(piece, pts)
        k = int(np.argmin(d))
        if d[k] > NEAR_PATH or rooms[k] != piece.room:
            continue
        direction = pts[min(k + 2, len(pts) - 1)] - pts[max(k - 2, 0)]
        to_piece = np.array(piece.pos) - pts[k]
        cross = direction[0] * to_piece[1] - direction[1] * to_piece[0]
        ahead = k >= len(pts) - 3 or abs(cross) < 0.3 * np.linalg.norm(direction) * np.linalg.norm(to_piece)
        side = "ahead" if ahead and direction @ to_piece > 0 else ("left" if cross > 0 else "right")
        seg = next(g for g in segments if g.room == piece.room and g.s0 <= s[k] <= g.s1 + 1e-9)
        seg.passing.append(Passing(piece.index, float(s[k]), side, float(d[k])))
    for seg in segments:
        seg.passing.sort(key=lambda p: p.s)
    first = _heading(pts, 0, int(1.0 / SAMPLE))
    delta = (first - episode.start[2] + math.pi) % (2 * math.pi) - math.pi
    start_turn = (
        "ahead"
        if abs(delta) < math.radians(30)
        else "around"
        if abs(delta) > math.radians(135)
        else ("left" if delta > 0 else "right")
    )
    n = len(pts)
    final_turn = (
        _turn_word(
            _heading(pts, n - 1 - lookaround, n - 1)
            - _heading(pts, n - 1 - 3 * lookaround, n - 1 - lookaround)
        )
        if n > 3 * lookaround
        else None
    )
    return PathAnalysis(segments, start_turn, math.degrees(delta), float(s[-1]), final_turn)


# --- words ------------------------------------------------------------------------------------------------
def piece_name(world: World, index: int) -> str:
    """'the red sofa', 'the plant', 'the toilet': colour where the type comes in several."""
    piece = world.house.furniture[index]
    f = FURNITURE[piece.type]
    if piece.type == "plant" or len(f.colours) == 1:
        return f"the {piece.type}"
    return f"the {SAID_COLOUR[piece.colour]} {piece.type}"


class _Writer:
    def __init__(self, world: World, episode: NavEpisode, rng: np.random.Generator, style: str):
        self.world, self.episode, self.rng = world, episode, rng
        self.instruction = Instruction(style, "")

    def pick(self, options):
        return options[int(self.rng.integers(len(options)))]

    def room(self, index: int, article: str = "the") -> str:
        self.instruction.refs.append(("room", index))
        kind = self.world.house.rooms[index].type
        if article == "a" and kind[0] in "aeiou":
            article = "an"
        return f"{article} {kind}"

    def piece(self, index: int) -> str:
        self.instruction.refs.append(("piece", index))
        return piece_name(self.world, index)

    def goal_phrase(self) -> str:
        ep = self.episode
        if ep.goal_piece is not None:
            prep = self.pick(("next to", "by", "beside", "near", "in front of", "close to"))
            return (
                f"{self.pick(('stop', 'wait', 'halt', 'come to a stop'))} {prep} {self.piece(ep.goal_piece)}"
            )
        return self.pick(
            (
                f"stop once you are in the middle of {self.room(ep.goal_room)}",
                f"wait in the centre of {self.room(ep.goal_room)}",
                f"stop in the middle of {self.room(ep.goal_room)}",
            )
        )


def _sentence(text: str) -> str:
    text = text.strip()
    return text[0].upper() + text[1:] + ("" if text.endswith(".") else ".")


def _turn_prefix(w: _Writer, start_turn: str) -> str:
    if start_turn == "around":
        return w.pick(("turn around and ", "turn around, then ", "face the other way and "))
    if start_turn in ("left", "right"):
        return w.pick((f"turn {start_turn} and ", f"turn to your {start_turn}, then ", ""))
    return ""


def _r2r(w: _Writer, a: PathAnalysis) -> str:
    segs = a.segments
    sentences = []
    enter = ("enter", "go into", "walk into", "head into", "continue into")
    if len(segs) == 1:
        seg = segs[0]
        walk = w.pick(("walk", "go", "move", "head"))
        text = _turn_prefix(w, a.start_turn) + f"{walk} {w.pick(('across', 'through'))} {w.room(seg.room)}"
        mids = [p for p in seg.passing if p.piece != w.episode.goal_piece]
        if mids:
            text += f" {w.pick(('past', 'passing'))} {w.piece(mids[0].piece)}"
        sentences.append(text)
    else:
        first = segs[0]
        leave = w.pick(("exit", "leave", "walk out of", "go out of"))
        text = _turn_prefix(w, a.start_turn) + f"{leave} {w.room(first.room)}"
        second = segs[1]
        if second.turn_in:
            text += f" and {w.pick(('turn', 'go', 'bear'))} {second.turn_in} into {w.room(second.room)}"
        else:
            text += f" and {w.pick(enter)} {w.room(second.room)}"
        sentences.append(text)
        middle = segs[2:]
        mid_passing = [p for p in second.passing if p.piece != w.episode.goal_piece]
        if middle:
            parts = []
            if mid_passing and w.rng.uniform() < 0.8:
                parts.append(f"{w.pick(('walk past', 'go past', 'pass'))} {w.piece(mid_passing[0].piece)}")
            for seg in middle:
                turn = f"turn {seg.turn_in} into" if seg.turn_in else w.pick(enter)
                parts.append(f"{turn} {w.room(seg.room)}")
            sentences.append(
                " and ".join(parts[:1]) + (", then " + ", then ".join(parts[1:]) if len(parts) > 1 else "")
            )
        elif mid_passing and w.episode.goal_piece is not None and w.rng.uniform() < 0.5:
            sentences.append(f"{w.pick(('walk past', 'go past'))} {w.piece(mid_passing[0].piece)}")
    goal = w.goal_phrase()
    if len(sentences) >= 3:
        sentences[-1] += f" and {goal}"
    else:
        sentences.append(goal)
    return " ".join(_sentence(x) for x in sentences)


def _metres(d: float) -> str:
    if d < 1.5:
        return "about a metre"
    n = round(d)
    return (
        f"about {['zero', 'one', 'two', 'three', 'four', 'five', 'six', 'seven', 'eight', 'nine'][n]} metres"
        if n < 10
        else f"about {n} metres"
    )


def _rxr(w: _Writer, a: PathAnalysis, compact: bool = False) -> str:
    """`compact`: at most one landmark per room (for paths whose full description would not fit
    MAX_INSTRUCTION_LEN)."""
    house = w.world.house
    segs = a.segments
    out = []
    start_room = house.rooms[segs[0].room]
    out.append(
        f"{w.pick(('you are standing in', 'you start in', 'right now you are in'))} "
        f"{w.room(segs[0].room, 'a')} with {start_room.wall} walls and a {start_room.floor} floor"
    )
    if a.start_turn == "around":
        out.append(
            w.pick(
                (
                    "turn all the way around so that the wall behind you is now in front of you",
                    "turn around until you face the opposite direction",
                )
            )
        )
    elif a.start_turn in ("left", "right") and abs(a.start_angle) < 60:
        out.append(f"turn {w.pick(('slightly', 'a little'))} to your {a.start_turn}")
    elif a.start_turn in ("left", "right"):
        out.append(f"turn about {15 * round(abs(a.start_angle) / 15)} degrees to your {a.start_turn}")
    else:
        out.append(
            w.pick(
                ("the way you need to go is straight ahead of you", "you are already facing the right way")
            )
        )
    for k, seg in enumerate(segs):
        room = house.rooms[seg.room]
        length = seg.s1 - seg.s0
        if k > 0:
            door = w.pick(
                ("go through the doorway", "walk through the open doorway", "pass through the door")
            )
            into = f"into {w.room(seg.room, 'a')} with {room.wall} walls"
            turn = f", then turn {seg.turn_in}" if seg.turn_in else ""
            out.append(f"{door} {into}{turn}")
        passing = [p for p in seg.passing if p.piece != w.episode.goal_piece]
        counted = {}
        for p in passing:
            counted.setdefault(house.furniture[p.piece].type, []).append(p)
        walk = w.pick(("walk", "move", "go", "continue"))
        phrase = f"{walk} {_metres(length)} {w.pick(('forward', 'ahead', 'straight'))}"
        details = []
        for kind, ps in counted.items():
            if len(ps) == 1:
                p = ps[0]
                where = "in front of you" if p.side == "ahead" else f"on your {p.side}"
                details.append(f"{w.piece(p.piece)} {where}")
            else:
                for p in ps:
                    w.instruction.refs.append(("piece", p.piece))
                sides = {p.side for p in ps}
                where = (
                    f"on your {ps[0].side}" if len(sides) == 1 and ps[0].side != "ahead" else "along the way"
                )
                details.append(f"{['', '', 'two', 'three', 'four'][min(len(ps), 4)]} {kind}s {where}")
        if compact:
            details = details[:1]
        if details:
            phrase += (
                f", {w.pick(('passing', 'going past', 'keeping'))} "
                + ", ".join(details[:-1])
                + (" and " if len(details) > 1 else "")
                + details[-1]
            )
        if k == len(segs) - 1 and w.episode.goal_piece is None and length < 1.0:
            phrase = w.pick(("take a step or two inside", "walk just inside"))
        out.append(phrase)
    if a.final_turn:
        out.append(f"near the end the path bends to the {a.final_turn}")
    goal = w.episode.goal_piece
    if goal is not None:
        piece = house.furniture[goal]
        f = FURNITURE[piece.type]
        colour = SAID_COLOUR[piece.colour]
        desc = (
            f"the {piece.type} is {colour}"
            if len(f.colours) > 1 and piece.type != "plant"
            else f"you will see the {piece.type}"
        )
        out.append(
            f"{desc}; {w.goal_phrase()}, {w.pick(('that is your goal', 'you have arrived', 'you are done'))}"
        )
    else:
        out.append(
            f"{w.goal_phrase()}; "
            f"{w.pick(('that is where you should end', 'you have arrived', 'you are done'))}"
        )
    return " ".join(_sentence(x) for x in out)


def write_instruction(style: str, world: World, episode: NavEpisode, seed: int) -> Instruction:
    """The instruction of an episode in `style`, the same for the same (style, world, episode, seed)."""
    analysis = analyse_path(world, episode)
    for compact in (False, True):
        rng = np.random.default_rng([seed, STYLES.index(style), 4242])
        writer = _Writer(world, episode, rng, style)
        text = _r2r(writer, analysis) if style == "r2r" else _rxr(writer, analysis, compact)
        writer.instruction.text = " ".join(text.split())
        if len(writer.instruction.text) <= MAX_INSTRUCTION_LEN:
            return writer.instruction
    n = len(writer.instruction.text)
    raise SceneError(f"the {style} instruction of {episode.split} seed {episode.seed} has {n} characters, "
                     f"more than {MAX_INSTRUCTION_LEN}")  # fmt: skip
