"""LIAM processor and the ALFRED vocabularies (DESIGN section 6).

This file is copied beside saved weights as remote code, so it imports only
numpy, torch, transformers, open_clip and PIL.
"""

from __future__ import annotations

# --- Vocabularies (DESIGN 6.1, 6.2) -------------------------------------------------------------

#: The 14 action classes in the authors' order, so their checkpoints line up.
ACTIONS: tuple[str, ...] = (
    "LookDown_15",
    "LookUp_15",
    "RotateLeft_90",
    "RotateRight_90",
    "MoveAhead_25",
    "PickupObject",
    "PutObject",
    "SliceObject",
    "OpenObject",
    "CloseObject",
    "ToggleObjectOn",
    "ToggleObjectOff",
    "<<stop>>",
    "<<pad>>",
)
ACTION_TO_ID: dict[str, int] = {name: i for i, name in enumerate(ACTIONS)}
STOP_ACTION = "<<stop>>"
PAD_ACTION = "<<pad>>"
STOP_ACTION_ID = ACTION_TO_ID[STOP_ACTION]
PAD_ACTION_ID = ACTION_TO_ID[PAD_ACTION]
#: The 13 real classes that metrics average over (12 actions and stop; pad excluded).
NUM_REAL_ACTIONS = 13
#: Interaction actions (ids 5-11): the steps that carry an object.
INTERACTION_ACTIONS: frozenset[str] = frozenset(ACTIONS[5:12])

#: ALFRED api action name -> discrete name.
API_TO_DISCRETE: dict[str, str] = {
    "LookDown": "LookDown_15",
    "LookUp": "LookUp_15",
    "RotateLeft": "RotateLeft_90",
    "RotateRight": "RotateRight_90",
    "MoveAhead": "MoveAhead_25",
    **{name: name for name in ACTIONS[5:12]},
}

#: The 82 object classes, E.T.'s vocabulary and order ("NoObject" is E.T.'s "None").
OBJECTS: tuple[str, ...] = (
    "NoObject", "AlarmClock", "Apple", "ArmChair", "BaseballBat", "BasketBall", "Bathtub", "Bed", "Book",
    "Bowl", "Box", "Bread", "ButterKnife", "CD", "Cabinet", "Candle", "Cart", "CellPhone", "Cloth",
    "CoffeeMachine", "CoffeeTable", "CounterTop", "CreditCard", "Cup", "Desk", "DeskLamp", "DiningTable",
    "DishSponge", "Drawer", "Dresser", "Egg", "Faucet", "FloorLamp", "Fork", "Fridge", "GarbageCan",
    "Glassbottle", "HandTowel", "Kettle", "KeyChain", "Knife", "Ladle", "Laptop", "Lettuce", "Microwave",
    "Mug", "Newspaper", "Ottoman", "Pan", "Pen", "Pencil", "PepperShaker", "Pillow", "Plate", "Plunger",
    "Pot", "Potato", "RemoteControl", "Safe", "SaltShaker", "Shelf", "SideTable", "Sink", "SoapBar",
    "SoapBottle", "Sofa", "Spatula", "Spoon", "SprayBottle", "Statue", "StoveBurner", "TVStand",
    "TennisRacket", "TissueBox", "Toilet", "ToiletPaper", "ToiletPaperHanger", "Tomato", "Vase", "Watch",
    "WateringCan", "WineBottle",
)  # fmt: skip
OBJECT_TO_ID: dict[str, int] = {name: i for i, name in enumerate(OBJECTS)}
NO_OBJECT = "NoObject"


def action_id(name: str, where: str = "") -> int:
    """Id of an action given by its discrete (`LookDown_15`) or api (`LookDown`) name."""
    discrete = API_TO_DISCRETE.get(name, name)
    if discrete not in ACTION_TO_ID:
        place = f" in {where}" if where else ""
        raise ValueError(
            f"unknown action {name!r}{place}; expected one of {list(ACTIONS[:13])} "
            f"or an ALFRED api name {list(API_TO_DISCRETE)}"
        )
    return ACTION_TO_ID[discrete]


def object_id(name: str | None, where: str = "") -> int:
    """Id of an object class; `None` means no object."""
    if name is None:
        return OBJECT_TO_ID[NO_OBJECT]
    if name not in OBJECT_TO_ID:
        place = f" in {where}" if where else ""
        raise ValueError(f"unknown object class {name!r}{place}; expected one of the 82 classes of DESIGN 6.2")
    return OBJECT_TO_ID[name]
