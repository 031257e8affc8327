"""The synthetic world's catalogue.

The agent's height, camera horizons, floor-plan numbering, task types, furniture, object pools and sizes,
what can be heated / cooled / cleaned / sliced, and the class colours.

Every table here is used by both the dataset generator and the environment, so the two agree. The grid
step, camera height and field of view are ALFRED's, defined once in ``liam_hf.data.maps``.
"""

from __future__ import annotations

import colorsys

from liam_hf.processing.processing_liam import OBJECT_TO_ID, OBJECTS

AGENT_Y = 0.900998
HORIZONS = (-30, -15, 0, 15, 30, 45, 60)
#: Synthetic floor plans are numbered from here (real ALFRED uses 1-430): kitchens 1001+, living
#: rooms 1201+, bedrooms 1301+; unseen ones start 50 above their kind's base.
FLOOR_PLAN_BASE = {"kitchen": 1001, "living": 1201, "bedroom": 1301}
UNSEEN_OFFSET = 50

TASK_TYPES: tuple[str, ...] = (
    "pick_and_place_simple",
    "pick_two_obj_and_place",
    "look_at_obj_in_light",
    "pick_heat_then_place_in_recep",
    "pick_cool_then_place_in_recep",
    "pick_clean_then_place_in_recep",
)
ROOM_TASKS = {
    "kitchen": (
        "pick_and_place_simple",
        "pick_and_place_simple",  # half of them sliced (SliceObject)
        "pick_two_obj_and_place",
        "pick_heat_then_place_in_recep",
        "pick_cool_then_place_in_recep",
        "pick_clean_then_place_in_recep",
    ),
    "living": ("pick_and_place_simple", "pick_two_obj_and_place", "look_at_obj_in_light"),
    "bedroom": ("pick_and_place_simple", "pick_two_obj_and_place", "look_at_obj_in_light"),
}

# --- Furniture: (length cells, depth cells, height m, kind, colour) --------------------------------
# kind: "surface" (objects on top), "inside" (openable, objects inside), "sink", "lamp" (floor lamp),
# "free" (a free-standing surface in the middle of the room).
FURNITURE: dict[str, tuple[tuple[int, int], int, float, str, tuple[int, int, int]]] = {
    "CounterTop": ((4, 7), 2, 0.90, "surface", (168, 150, 128)),
    "DiningTable": ((3, 4), 3, 0.75, "free", (120, 80, 50)),
    "CoffeeTable": ((3, 4), 2, 0.45, "free", (95, 70, 60)),
    "Cabinet": ((2, 3), 2, 0.80, "inside", (185, 160, 110)),
    "Fridge": ((3, 3), 3, 1.80, "inside", (225, 228, 232)),
    "Microwave": ((2, 2), 2, 1.25, "inside", (60, 60, 66)),
    "Sink": ((3, 3), 2, 0.86, "sink", (200, 200, 190)),
    "Shelf": ((3, 4), 1, 1.00, "surface", (140, 100, 70)),
    "SideTable": ((2, 2), 2, 0.60, "surface", (150, 110, 80)),
    "Desk": ((4, 5), 2, 0.75, "surface", (110, 90, 75)),
    "Sofa": ((5, 6), 3, 0.45, "surface", (90, 110, 150)),
    "ArmChair": ((3, 3), 3, 0.45, "surface", (150, 90, 90)),
    "Dresser": ((4, 4), 2, 0.90, "surface", (130, 95, 120)),
    "TVStand": ((4, 5), 2, 0.50, "surface", (70, 70, 80)),
    "Bed": ((6, 7), 7, 0.55, "surface", (210, 205, 230)),
    "GarbageCan": ((1, 1), 1, 0.40, "surface", (80, 90, 80)),
    "FloorLamp": ((1, 1), 1, 1.60, "lamp", (60, 55, 50)),
}
INSIDE_Y = {"Cabinet": 0.12, "Fridge": 0.85, "Microwave": 0.95}
ROOMS = {
    "kitchen": (
        ["CounterTop", "CounterTop", "Fridge", "Microwave", "Sink", "Cabinet"],
        ["DiningTable", "Shelf", "SideTable", "GarbageCan", "Cabinet"],
        (14, 19),
    ),
    "living": (
        ["Sofa", "CoffeeTable", "SideTable", "TVStand"],
        ["Shelf", "ArmChair", "FloorLamp", "Dresser", "Desk", "GarbageCan"],
        (14, 19),
    ),
    "bedroom": (
        ["Bed", "Desk", "Dresser"],
        ["Shelf", "SideTable", "ArmChair", "GarbageCan", "FloorLamp"],
        (15, 19),
    ),
}
OBJECT_POOLS = {
    "kitchen": [
        "Apple", "Tomato", "Potato", "Bread", "Lettuce", "Egg", "Mug", "Cup", "Bowl", "Plate", "Pan", "Pot",
        "Knife", "ButterKnife", "Fork", "Spoon", "Spatula", "Ladle", "Kettle", "SaltShaker", "PepperShaker",
        "DishSponge", "SoapBottle", "WineBottle", "Glassbottle", "Cloth",
    ],
    "living": [
        "AlarmClock", "Book", "CellPhone", "CreditCard", "KeyChain", "RemoteControl", "Pen", "Pencil",
        "Laptop", "Newspaper", "Pillow", "Statue", "Vase", "Watch", "TissueBox", "CD", "Box", "Bowl",
        "Candle", "WateringCan", "Mug", "Plate",
    ],
    "bedroom": [
        "AlarmClock", "Book", "CellPhone", "CreditCard", "KeyChain", "Pen", "Pencil", "Laptop", "Pillow",
        "CD", "BaseballBat", "BasketBall", "TennisRacket", "Watch", "Mug", "Bowl", "TissueBox", "Box",
        "Statue",
    ],
}  # fmt: skip
HEATABLE = {"Apple", "Tomato", "Potato", "Bread", "Egg", "Mug", "Cup", "Plate"}
COOLABLE = {"Apple", "Tomato", "Potato", "Bread", "Lettuce", "Egg", "Mug", "Cup", "Bowl", "Pan", "Pot",
            "Plate", "WineBottle"}  # fmt: skip
CLEANABLE = {"Mug", "Cup", "Bowl", "Plate", "Pan", "Pot", "Knife", "ButterKnife", "Fork", "Spoon",
             "Spatula", "Ladle", "Apple", "Tomato", "Potato", "Lettuce", "Cloth", "DishSponge"}  # fmt: skip
SLICEABLE = {"Apple", "Tomato", "Potato", "Bread", "Lettuce"}


# Object sizes (width x, height y, depth z), enlarged a little so they stay visible at 300 px.
SIZES: dict[str, tuple[float, float, float]] = {
    "Apple": (0.13, 0.13, 0.13), "Tomato": (0.13, 0.10, 0.13), "Potato": (0.16, 0.09, 0.11),
    "Bread": (0.30, 0.14, 0.14), "Lettuce": (0.20, 0.17, 0.20), "Egg": (0.08, 0.11, 0.08),
    "Mug": (0.12, 0.14, 0.12), "Cup": (0.09, 0.16, 0.09), "Bowl": (0.22, 0.08, 0.22),
    "Plate": (0.28, 0.03, 0.28), "Pan": (0.34, 0.06, 0.24), "Pot": (0.26, 0.20, 0.26),
    "Knife": (0.34, 0.03, 0.06), "ButterKnife": (0.26, 0.03, 0.05), "Fork": (0.22, 0.03, 0.05),
    "Spoon": (0.22, 0.03, 0.06), "Spatula": (0.32, 0.04, 0.09), "Ladle": (0.30, 0.08, 0.10),
    "Kettle": (0.20, 0.24, 0.18), "SaltShaker": (0.06, 0.14, 0.06), "PepperShaker": (0.06, 0.16, 0.06),
    "DishSponge": (0.14, 0.05, 0.09), "SoapBottle": (0.09, 0.22, 0.09), "WineBottle": (0.09, 0.36, 0.09),
    "Glassbottle": (0.10, 0.30, 0.10), "Cloth": (0.24, 0.03, 0.20), "AlarmClock": (0.16, 0.13, 0.08),
    "Book": (0.22, 0.05, 0.28), "CellPhone": (0.08, 0.02, 0.15), "CreditCard": (0.09, 0.01, 0.06),
    "KeyChain": (0.08, 0.02, 0.08), "RemoteControl": (0.06, 0.03, 0.20), "Pen": (0.16, 0.02, 0.03),
    "Pencil": (0.18, 0.02, 0.02), "Laptop": (0.36, 0.04, 0.26), "Newspaper": (0.32, 0.03, 0.24),
    "Pillow": (0.40, 0.14, 0.30), "Statue": (0.10, 0.30, 0.10), "Vase": (0.14, 0.30, 0.14),
    "Watch": (0.06, 0.02, 0.06), "TissueBox": (0.22, 0.12, 0.12), "CD": (0.13, 0.01, 0.13),
    "Box": (0.34, 0.24, 0.26), "Candle": (0.07, 0.16, 0.07), "WateringCan": (0.26, 0.24, 0.14),
    "BaseballBat": (0.70, 0.07, 0.07), "BasketBall": (0.24, 0.24, 0.24), "TennisRacket": (0.62, 0.04, 0.26),
    "DeskLamp": (0.14, 0.42, 0.14),
}  # fmt: skip
DEFAULT_SIZE = (0.14, 0.14, 0.14)  #: the size of a class missing from SIZES


def class_colors(cls: str) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """A class-distinctive (body, top) colour pair, fixed by the class's vocabulary index."""
    idx = OBJECT_TO_ID.get(cls, len(OBJECTS))
    hue = (idx * 0.618034) % 1.0
    sat = (0.95, 0.7, 0.85)[idx % 3]
    val = (0.95, 0.75, 0.55)[(idx // 3) % 3]
    body = tuple(int(c * 255) for c in colorsys.hsv_to_rgb(hue, sat, val))
    top = tuple(int(c * 255) for c in colorsys.hsv_to_rgb((hue + 0.45) % 1.0, 0.9, 0.95 - 0.3 * (idx % 2)))
    return body, top  # type: ignore[return-value]


def fmt_id(cls: str, x: float, y: float, z: float, suffix: str = "") -> str:
    """An ALFRED object id: ``Class|+x.xx|+y.yy|+z.zz`` (plus ``|suffix``)."""
    oid = f"{cls}|{x:+06.2f}|{y:+06.2f}|{z:+06.2f}"
    return oid + (f"|{suffix}" if suffix else "")


def hsv(h: float, s: float, v: float) -> tuple[int, int, int]:
    """An RGB colour (0-255) from hue (wrapped to [0, 1)), saturation and value."""
    return tuple(int(c * 255) for c in colorsys.hsv_to_rgb(h % 1.0, s, v))  # type: ignore[return-value]


def darken(c: tuple[int, int, int], f: float) -> tuple[int, int, int]:
    """A colour darkened by the factor f."""
    return (int(c[0] * f), int(c[1] * f), int(c[2] * f))
