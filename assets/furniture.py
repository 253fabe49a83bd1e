"""The furniture catalogue of the navigation houses: real-world sizes, primitive parts, colour options.

Pure data (no mujoco): `sim/nav/house.py` turns an entry into geoms. A piece's frame: origin at the centre of
its footprint on the floor, x along its width, y toward its front (the side facing into the room; a piece
against a wall has its back, -y, to the wall), z up, metres. Each part is (shape, half sizes, centre,
colour) with MuJoCo's size convention (box: half sizes; cylinder: radius, half height; sphere: radius;
ellipsoid: semi-axes), and colour either "main" (the piece's drawn colour) or a colour name of COLOURS.
The collision geometry of a piece is one box over its footprint and height (robust contacts, and the
occupancy grid is exact); the parts are what the camera sees.
"""

from dataclasses import dataclass

# Named colours (rgb in [0, 1]); instructions and VQA answers use these names.
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.75, 0.12, 0.12),
    "blue": (0.15, 0.3, 0.75),
    "green": (0.2, 0.55, 0.2),
    "yellow": (0.9, 0.78, 0.2),
    "orange": (0.92, 0.5, 0.12),
    "purple": (0.45, 0.2, 0.55),
    "pink": (0.92, 0.55, 0.65),
    "white": (0.93, 0.93, 0.9),
    "grey": (0.55, 0.55, 0.57),
    "black": (0.1, 0.1, 0.1),
    "brown": (0.45, 0.28, 0.14),
    "beige": (0.85, 0.78, 0.62),
    "teal": (0.1, 0.5, 0.5),
    # Fixed part colours (never a piece's drawn colour, so never named in language).
    "wood": (0.6, 0.42, 0.25),
    "steel": (0.72, 0.73, 0.75),
    "foliage": (0.18, 0.5, 0.15),
    "terracotta": (0.72, 0.36, 0.22),
    "screen": (0.04, 0.05, 0.08),
    "porcelain": (0.96, 0.96, 0.96),
}

BOX, CYL, SPHERE, ELLIPSOID = "box", "cylinder", "sphere", "ellipsoid"


@dataclass(frozen=True)
class Furniture:
    """One kind of furniture."""

    name: str  # as language says it ("sofa", "dining table")
    size: tuple[float, float, float]  # [m] full width (x), depth (y), height (z) of the footprint box
    parts: tuple[tuple, ...]  # (shape, half sizes, centre (x, y, z), colour key) in the piece's frame
    colours: tuple[str, ...]  # names of COLOURS it may be drawn in ("main" parts)
    against_wall: bool = True  # placed with its back to a wall; else free-standing in the room
    landmark: bool = True  # named in instructions (a chair among four is a poor landmark: False)


def _legs(w: float, d: float, h: float, r: float = 0.025, inset: float = 0.06, colour: str = "wood"):
    """Four cylinder legs of height h under a top of width w and depth d."""
    x, y = w / 2 - inset, d / 2 - inset
    return tuple((CYL, (r, h / 2, 0), (sx * x, sy * y, h / 2), colour) for sx in (-1, 1) for sy in (-1, 1))


FURNITURE: dict[str, Furniture] = {
    f.name: f
    for f in (
        Furniture("bed", (1.6, 2.0, 1.0), (
            (BOX, (0.8, 1.0, 0.2), (0, 0, 0.2), "wood"),
            (BOX, (0.78, 0.95, 0.08), (0, 0.02, 0.46), "main"),  # blanket
            (BOX, (0.8, 0.05, 0.5), (0, -0.97, 0.5), "wood"),  # headboard
            (BOX, (0.6, 0.15, 0.06), (0, -0.75, 0.58), "white"),  # pillow
        ), ("blue", "red", "purple", "green", "yellow", "pink", "grey")),
        Furniture("sofa", (2.0, 0.9, 0.85), (
            (BOX, (1.0, 0.4, 0.21), (0, 0.05, 0.21), "main"),
            (BOX, (1.0, 0.1, 0.42), (0, -0.35, 0.42), "main"),
            (BOX, (0.1, 0.45, 0.32), (-0.9, 0, 0.32), "main"),
            (BOX, (0.1, 0.45, 0.32), (0.9, 0, 0.32), "main"),
        ), ("red", "blue", "green", "grey", "brown", "orange", "teal")),
        Furniture("armchair", (0.9, 0.85, 0.85), (
            (BOX, (0.45, 0.38, 0.22), (0, 0.04, 0.22), "main"),
            (BOX, (0.45, 0.08, 0.42), (0, -0.34, 0.42), "main"),
            (BOX, (0.08, 0.42, 0.32), (-0.37, 0, 0.32), "main"),
            (BOX, (0.08, 0.42, 0.32), (0.37, 0, 0.32), "main"),
        ), ("red", "blue", "green", "yellow", "brown")),
        Furniture("coffee table", (1.1, 0.6, 0.45), (
            (BOX, (0.55, 0.3, 0.03), (0, 0, 0.42), "main"), *_legs(1.1, 0.6, 0.39),
        ), ("brown", "white", "black"), against_wall=False),
        Furniture("dining table", (1.6, 0.9, 0.76), (
            (BOX, (0.8, 0.45, 0.03), (0, 0, 0.73), "main"), *_legs(1.6, 0.9, 0.7, r=0.035),
        ), ("brown", "white", "black", "beige"), against_wall=False),
        Furniture("chair", (0.45, 0.45, 0.95), (
            (BOX, (0.22, 0.22, 0.03), (0, 0, 0.45), "main"),
            (BOX, (0.22, 0.02, 0.25), (0, -0.21, 0.72), "main"),
            *_legs(0.45, 0.45, 0.42, r=0.018, inset=0.04),
        ), ("brown", "white", "black", "red", "yellow"), against_wall=False, landmark=False),
        Furniture("fridge", (0.75, 0.7, 1.85), (
            (BOX, (0.375, 0.35, 0.925), (0, 0, 0.925), "main"),
            (BOX, (0.02, 0.02, 0.3), (0.3, 0.36, 1.2), "steel"),
            (BOX, (0.37, 0.005, 0.005), (0, 0.352, 1.1), "black"),
        ), ("white", "steel_grey", "black", "red")),
        Furniture("counter", (1.8, 0.6, 0.92), (
            (BOX, (0.9, 0.28, 0.43), (0, -0.02, 0.43), "main"),
            (BOX, (0.9, 0.3, 0.03), (0, 0, 0.89), "grey"),
        ), ("white", "wood", "teal", "blue", "black")),
        Furniture("sink", (0.7, 0.55, 1.05), (
            (BOX, (0.35, 0.26, 0.4), (0, -0.01, 0.4), "main"),
            (BOX, (0.35, 0.275, 0.03), (0, 0, 0.83), "porcelain"),
            (CYL, (0.015, 0.1, 0), (0, -0.2, 0.95), "steel"),
        ), ("white", "wood", "blue")),
        Furniture("stove", (0.7, 0.6, 0.92), (
            (BOX, (0.35, 0.3, 0.44), (0, 0, 0.44), "main"),
            (BOX, (0.35, 0.3, 0.02), (0, 0, 0.9), "black"),
        ), ("white", "black", "steel_grey")),
        Furniture("toilet", (0.45, 0.7, 0.8), (
            (CYL, (0.19, 0.2, 0), (0, 0.12, 0.2), "porcelain"),
            (BOX, (0.21, 0.1, 0.4), (0, -0.25, 0.4), "porcelain"),
        ), ("white",)),
        Furniture("bathtub", (1.7, 0.8, 0.58), (
            (BOX, (0.85, 0.4, 0.29), (0, 0, 0.29), "main"),
            (BOX, (0.75, 0.3, 0.02), (0, 0, 0.58), "steel"),
        ), ("white", "blue", "pink")),
        Furniture("desk", (1.3, 0.65, 0.76), (
            (BOX, (0.65, 0.325, 0.025), (0, 0, 0.735), "main"), *_legs(1.3, 0.65, 0.71),
            (BOX, (0.28, 0.02, 0.18), (0, -0.15, 1.0), "screen"),
        ), ("brown", "white", "black", "grey")),
        Furniture("bookshelf", (1.0, 0.35, 1.9), (
            (BOX, (0.5, 0.175, 0.95), (0, 0, 0.95), "main"),
            (BOX, (0.42, 0.02, 0.12), (0, 0.18, 0.6), "red"),
            (BOX, (0.42, 0.02, 0.12), (0, 0.18, 1.0), "blue"),
            (BOX, (0.42, 0.02, 0.12), (0, 0.18, 1.4), "yellow"),
        ), ("brown", "white", "black")),
        Furniture("wardrobe", (1.2, 0.6, 2.0), (
            (BOX, (0.6, 0.3, 1.0), (0, 0, 1.0), "main"),
            (BOX, (0.005, 0.005, 0.6), (0, 0.302, 1.1), "black"),
        ), ("brown", "white", "grey", "beige")),
        Furniture("plant", (0.5, 0.5, 1.2), (
            (CYL, (0.18, 0.2, 0), (0, 0, 0.2), "main"),  # the pot
            (ELLIPSOID, (0.25, 0.25, 0.42), (0, 0, 0.78), "foliage"),
        ), ("terracotta_red", "white", "blue", "black"), against_wall=False),
        Furniture("tv", (1.5, 0.45, 1.25), (
            (BOX, (0.75, 0.22, 0.25), (0, 0, 0.25), "main"),  # the stand
            (BOX, (0.65, 0.03, 0.38), (0, -0.05, 0.88), "screen"),
        ), ("black", "white", "brown")),
        Furniture("lamp", (0.45, 0.45, 1.6), (
            (CYL, (0.18, 0.02, 0), (0, 0, 0.02), "black"),
            (CYL, (0.02, 0.65, 0), (0, 0, 0.7), "steel"),
            (CYL, (0.2, 0.16, 0), (0, 0, 1.42), "main"),  # the shade
        ), ("yellow", "white", "orange", "pink", "teal")),
        Furniture("washing machine", (0.65, 0.65, 0.88), (
            (BOX, (0.325, 0.325, 0.44), (0, 0, 0.44), "main"),
            (CYL, (0.2, 0.01, 0), (0, 0.33, 0.45), "screen"),
        ), ("white", "grey")),
        Furniture("cabinet", (1.0, 0.45, 0.9), (
            (BOX, (0.5, 0.225, 0.45), (0, 0, 0.45), "main"),
            (BOX, (0.005, 0.005, 0.2), (0, 0.228, 0.6), "steel"),
        ), ("brown", "white", "grey", "blue")),
        Furniture("coat rack", (0.5, 0.5, 1.8), (
            (CYL, (0.2, 0.02, 0), (0, 0, 0.02), "wood"),
            (CYL, (0.025, 0.9, 0), (0, 0, 0.9), "main"),
            (SPHERE, (0.06, 0, 0), (0, 0, 1.8), "main"),
        ), ("brown", "black", "white"), against_wall=False),
    )
}  # fmt: skip

# Two more drawable colours used by pieces above: named as people would say them.
COLOURS["steel_grey"] = COLOURS["steel"]
COLOURS["terracotta_red"] = COLOURS["terracotta"]
# How a drawn colour is said ("steel_grey" -> "grey").
SAID_COLOUR = {name: name.replace("steel_", "").replace("terracotta_", "") for name in COLOURS}
SAID_COLOUR["wood"] = "brown"  # a wood-finished counter or sink is "the brown counter"

# (furniture, colour) pairs that only the `val_unseen` houses use: training never shows them.
UNSEEN_COMBOS: frozenset[tuple[str, str]] = frozenset({
    ("sofa", "teal"), ("bed", "pink"), ("fridge", "red"), ("armchair", "yellow"), ("lamp", "teal"),
    ("bathtub", "pink"), ("cabinet", "blue"), ("counter", "blue"),
})  # fmt: skip
