"""Episodes and instructions from seeds: reproducible, solvable, collision-free reference paths, and text
that names only rooms on the path and landmarks beside it."""

import re

import mujoco
import numpy as np
import pytest

from onevla.assets.furniture import FURNITURE
from onevla.assets.rooms import ROOM_TYPES
from onevla.errors import SceneError
from onevla.sim.nav import episodes as episodes_module
from onevla.sim.nav.episodes import (
    MAX_ATTEMPTS,
    MAX_GEODESIC,
    MIN_GEODESIC,
    footprint_distance,
    sample_episode,
)
from onevla.sim.nav.instructions import NEAR_PATH, STYLES, write_instruction
from onevla.sim.nav.metrics import path_length, resample
from onevla.sim.robots.diffdrive import CHASSIS_RADIUS

SEEDS = range(24)


@pytest.fixture(scope="module")
def episodes():
    return [sample_episode("val_unseen", s) for s in SEEDS] + [sample_episode("train", s) for s in SEEDS[:8]]


def test_same_seed_gives_the_same_episode_and_instructions():
    for split in ("train", "val_seen", "val_unseen"):
        (w1, e1), (w2, e2) = sample_episode(split, 11), sample_episode(split, 11)
        assert e1.to_dict() == e2.to_dict()
        for style in STYLES:
            assert write_instruction(style, w1, e1, 11).text == write_instruction(style, w2, e2, 11).text
    assert sample_episode("train", 11)[1].to_dict() != sample_episode("train", 12)[1].to_dict()


def test_val_seen_uses_training_houses_with_new_episodes():
    (_, e_train), (w_seen, e_seen) = sample_episode("train", 5), sample_episode("val_seen", 5)
    assert w_seen.house.split == "train" and e_seen.house_index == e_train.house_index
    assert e_seen.to_dict() != e_train.to_dict()
    assert sample_episode("val_unseen", 5)[0].house.split == "val_unseen"


def test_reference_paths_are_collision_free_and_as_long_as_the_geodesic(episodes):
    """Every point of the reference path leaves room for the chassis, by the exact clearance and by MuJoCo's
    own contacts with the base teleported along it."""
    for world, ep in episodes:
        points = resample(ep.reference_path, 0.05)
        assert np.all(world.grid.clearance_at(points) >= CHASSIS_RADIUS), ep.seed
        model, data = world.model, mujoco.MjData(world.model)
        qadr, floor = model.joint("base_free").qposadr[0], model.geom("floor").id
        for xy in points[::4]:
            data.qpos[qadr : qadr + 7] = (*xy, 0.05, 1, 0, 0, 0)
            mujoco.mj_forward(model, data)
            assert all(floor in pair for pair in data.contact.geom[: data.ncon]), (ep.seed, xy)
        assert np.allclose(ep.reference_path[0], ep.start[:2]) and np.allclose(ep.reference_path[-1], ep.goal)
        assert MIN_GEODESIC <= ep.reference_length <= MAX_GEODESIC
        assert ep.reference_length <= path_length(ep.reference_path) + 1e-4  # stored to 0.1 mm


def _path_rooms(world, ep) -> set[int]:
    return {r for p in resample(ep.reference_path, 0.05) if (r := world.house.room_at(p)) is not None}


def _named_types(text: str) -> list[str]:
    """Furniture types a text names, longest names first ("coffee table" before "table")."""
    found, rest = [], text.lower()
    for name in sorted(FURNITURE, key=len, reverse=True):
        for _ in re.finditer(rf"\b{name}s?\b", rest):
            found.append(name)
        rest = re.sub(rf"\b{name}s?\b", " ", rest)
    return found


def test_instructions_name_only_rooms_on_the_path_and_landmarks_beside_it(episodes):
    for world, ep in episodes:
        rooms_on_path = _path_rooms(world, ep)
        dense = resample(ep.reference_path, 0.05)
        near = {p.index for p in world.house.furniture if footprint_distance(p, dense).min() <= NEAR_PATH}
        for style in STYLES:
            ins = write_instruction(style, world, ep, ep.seed)
            for kind, index in ins.refs:
                if kind == "room":
                    assert index in rooms_on_path, (style, ep.seed, world.house.rooms[index].type)
                else:
                    assert index in near, (style, ep.seed, world.house.furniture[index].type)
            # The text itself: every furniture type and room type it says is one of those.
            near_types = {world.house.furniture[i].type for i in near}
            for name in _named_types(ins.text):
                assert name in near_types, (style, ep.seed, name, ins.text)
            path_types = {world.house.rooms[r].type for r in rooms_on_path}
            for room_type in ROOM_TYPES:
                if re.search(rf"\b{room_type}\b", ins.text.lower()):
                    assert room_type in path_types, (style, ep.seed, room_type, ins.text)


def test_r2r_is_short_and_rxr_long_and_dense(episodes):
    r2r = [write_instruction("r2r", w, e, e.seed).text for w, e in episodes]
    rxr = [write_instruction("rxr", w, e, e.seed).text for w, e in episodes]
    for text in r2r:
        assert 1 <= text.count(".") <= 3 and 8 <= len(text.split()) <= 55, text
    assert 20 <= np.mean([len(t.split()) for t in r2r]) <= 40
    assert np.mean([len(t.split()) for t in rxr]) >= 2.5 * np.mean([len(t.split()) for t in r2r])
    assert any("metre" in t for t in rxr) and any(" walls" in t for t in rxr)
    assert any(re.search(r"on your (left|right)", t) for t in rxr)


def test_wording_varies_across_episodes(episodes):
    r2r = [write_instruction("r2r", w, e, e.seed).text for w, e in episodes]
    openings = {" ".join(t.split()[:2]) for t in r2r}
    stops = {t.split(".")[-2].split()[0] for t in r2r if t.count(".") >= 1}
    assert len(set(r2r)) == len(r2r)
    assert len(openings) >= 5 and len(stops) >= 3


def test_a_rejected_draw_is_redrawn_and_the_redraw_is_recorded(monkeypatch):
    """The first candidate is rejected (a SceneError from the draw); the sampler draws again, the episode
    records one redraw, and it is a valid one: start and goal joined by a collision-free reference path of
    geodesic length within the bounds."""
    real_draw, attempts = episodes_module._draw, []

    def first_rejected(world, split, seed, house_index, attempt, rng):
        attempts.append(attempt)
        if len(attempts) == 1:
            raise SceneError("rejected by the test")
        return real_draw(world, split, seed, house_index, attempt, rng)

    monkeypatch.setattr(episodes_module, "_draw", first_rejected)
    world, ep = sample_episode("val_unseen", 0)
    assert attempts == [0, 1] and ep.attempt == 1 and ep.to_dict()["attempt"] == 1
    assert ep.split == "val_unseen" and ep.seed == 0
    assert np.allclose(ep.reference_path[0], ep.start[:2]) and np.allclose(ep.reference_path[-1], ep.goal)
    assert MIN_GEODESIC <= ep.reference_length <= MAX_GEODESIC
    assert np.all(world.grid.clearance_at(resample(ep.reference_path, 0.05)) >= CHASSIS_RADIUS)


def test_sampler_that_never_finds_a_valid_draw_names_the_seed_and_the_draws(monkeypatch):
    calls = []

    def always_rejected(world, split, seed, house_index, attempt, rng):
        calls.append(attempt)
        raise SceneError(f"rejected draw {attempt}")

    monkeypatch.setattr(episodes_module, "_draw", always_rejected)
    with pytest.raises(SceneError) as exc:
        sample_episode("train", 7)
    message = str(exc.value)
    assert calls == list(range(MAX_ATTEMPTS))
    assert "train seed 7" in message and f"after {MAX_ATTEMPTS} draws" in message
    assert f"rejected draw {MAX_ATTEMPTS - 1}" in message  # the last reasons are kept
