"""Room types of the navigation houses: the furniture each holds and its floor and wall colours.

Pure data (no mujoco). `required` furniture is always placed (when it fits), `optional` pieces are drawn;
floors and walls take one of their colour names (rgb below), so a room type is recognisable by its colours as
well as by its furniture.
"""

from dataclasses import dataclass

# Floor and wall colours (rgb in [0, 1]); named so that RxR-style instructions can say them.
SURFACE_COLOURS: dict[str, tuple[float, float, float]] = {
    "light wood": (0.72, 0.56, 0.38),
    "dark wood": (0.42, 0.28, 0.17),
    "grey tile": (0.6, 0.62, 0.64),
    "white tile": (0.86, 0.87, 0.86),
    "blue tile": (0.45, 0.6, 0.75),
    "red carpet": (0.55, 0.2, 0.2),
    "green carpet": (0.3, 0.45, 0.3),
    "beige carpet": (0.78, 0.7, 0.56),
    "white": (0.9, 0.9, 0.88),
    "cream": (0.93, 0.88, 0.74),
    "pale blue": (0.7, 0.8, 0.9),
    "pale green": (0.75, 0.87, 0.72),
    "yellow": (0.92, 0.85, 0.5),
    "pink": (0.9, 0.72, 0.75),
    "lilac": (0.78, 0.7, 0.86),
    "grey": (0.65, 0.65, 0.67),
    "orange": (0.9, 0.66, 0.45),
}


@dataclass(frozen=True)
class RoomType:
    name: str  # as language says it
    required: tuple[str, ...]  # furniture names (assets/furniture.py), placed first
    optional: tuple[str, ...]  # drawn from, after the required ones
    floors: tuple[str, ...]  # SURFACE_COLOURS names
    walls: tuple[str, ...]
    weight: float = 1.0  # how often the type is drawn for a house


ROOM_TYPES: dict[str, RoomType] = {
    r.name: r
    for r in (
        RoomType("living room", ("sofa", "tv"), ("armchair", "coffee table", "plant", "lamp", "bookshelf"),
                 ("light wood", "beige carpet", "red carpet"), ("cream", "white", "pale green"), 2.0),
        RoomType("kitchen", ("fridge", "counter"), ("stove", "sink", "dining table", "plant"),
                 ("white tile", "grey tile"), ("white", "yellow", "pale blue"), 2.0),
        RoomType("bedroom", ("bed",), ("wardrobe", "lamp", "cabinet", "plant", "desk"),
                 ("beige carpet", "light wood", "green carpet"), ("lilac", "pale blue", "pink", "cream"),
                 2.0),
        RoomType("bathroom", ("toilet", "sink"), ("bathtub", "cabinet", "plant"),
                 ("blue tile", "white tile"), ("white", "pale blue"), 1.5),
        RoomType("office", ("desk",), ("bookshelf", "chair", "lamp", "plant", "cabinet"),
                 ("dark wood", "grey tile"), ("grey", "white", "pale green"), 1.0),
        RoomType("dining room", ("dining table",), ("cabinet", "plant", "lamp", "bookshelf"),
                 ("dark wood", "light wood"), ("orange", "cream", "yellow"), 1.0),
        RoomType("hallway", (), ("coat rack", "plant", "cabinet", "bookshelf"),
                 ("grey tile", "dark wood"), ("white", "grey"), 1.0),
        RoomType("laundry room", ("washing machine",), ("sink", "cabinet", "bookshelf"),
                 ("grey tile", "white tile"), ("pale blue", "white"), 0.7),
        RoomType("playroom", (), ("armchair", "bookshelf", "coffee table", "lamp", "plant"),
                 ("green carpet", "red carpet"), ("yellow", "pink", "orange"), 0.7),
    )
}  # fmt: skip
