"""Golden navigation episodes: the house, episode and both instructions of a few fixed seeds must not move
silently (a change to the generators, the grid or the language shows up here).

To regenerate on purpose after such a change: `ONEVLA_REGEN_GOLDEN=1 .venv/bin/python -m pytest
tests/sim/test_nav_golden.py`, then review the diff of tests/sim/golden/nav_episodes.json and commit it.
"""

import json
import os
from pathlib import Path

from onevla.sim.nav.episodes import sample_episode
from onevla.sim.nav.instructions import STYLES, write_instruction

GOLDEN = Path(__file__).parent / "golden" / "nav_episodes.json"
CASES = [("train", 0), ("val_seen", 1), ("val_unseen", 2)]


def _summary(split: str, seed: int) -> dict:
    world, ep = sample_episode(split, seed)
    house = world.house
    return {
        "split": split,
        "seed": seed,
        "house": {
            "index": house.index,
            "attempt": house.attempt,
            "size": list(house.size),
            "rooms": [r.type for r in house.rooms],
            "doors": len(house.doors),
            "furniture": [f"{p.colour} {p.type}" for p in house.furniture],
        },
        "episode": {
            "start": list(ep.start),
            "goal": list(ep.goal),
            "reference_length": ep.reference_length,
            "attempt": ep.attempt,
        },
        "instructions": {style: write_instruction(style, world, ep, seed).text for style in STYLES},
    }


def test_golden_episodes_are_unchanged():
    got = [_summary(split, seed) for split, seed in CASES]
    if os.environ.get("ONEVLA_REGEN_GOLDEN"):
        GOLDEN.write_text(json.dumps(got, indent=1) + "\n")
    assert got == json.loads(GOLDEN.read_text())
