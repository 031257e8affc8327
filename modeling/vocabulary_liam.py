"""The vocabularies and label conventions LIAM is built on (docs/design.md 6).

The one home of the ALFRED action and object lists, the special actions, the label ignore index and the
language granularities. `LiamConfig` carries the vocabularies of a model (saved in config.json), the
processor carries the same lists in its saved settings, and both default to the ones here; every count
and special id is derived from the names. Copied beside saved weights as remote code (it is imported by
both `configuration_liam.py` and `processing_liam.py`), so it holds only constants and their checks, and
imports only the standard library.
"""

from __future__ import annotations

from collections.abc import Sequence

#: The end-of-episode action and the padding action; the action vocabulary ends with them, pad last.
STOP_ACTION = "<<stop>>"
PAD_ACTION = "<<pad>>"

#: The navigation actions (the discrete names carry their magnitude), in the authors' order.
NAVIGATION_ACTIONS: tuple[str, ...] = (
    "LookDown_15",
    "LookUp_15",
    "RotateLeft_90",
    "RotateRight_90",
    "MoveAhead_25",
)
#: The interaction actions: the steps that act on an object (the object loss counts these by default).
INTERACTION_ACTIONS: tuple[str, ...] = (
    "PickupObject",
    "PutObject",
    "SliceObject",
    "OpenObject",
    "CloseObject",
    "ToggleObjectOn",
    "ToggleObjectOff",
)
#: The 12 actions an agent executes in ALFRED, in the authors' order (so their checkpoints line up).
EXECUTABLE_ACTIONS: tuple[str, ...] = (*NAVIGATION_ACTIONS, *INTERACTION_ACTIONS)
#: The action vocabulary: the executable actions, then stop, then pad (ids are positions).
ACTIONS: tuple[str, ...] = (*EXECUTABLE_ACTIONS, STOP_ACTION, PAD_ACTION)
#: ALFRED api action name -> discrete name (the navigation actions carry their magnitude).
API_TO_DISCRETE: dict[str, str] = {
    "LookDown": "LookDown_15",
    "LookUp": "LookUp_15",
    "RotateLeft": "RotateLeft_90",
    "RotateRight": "RotateRight_90",
    "MoveAhead": "MoveAhead_25",
    **{name: name for name in INTERACTION_ACTIONS},
}

#: The object class of steps without an object (E.T.'s "None"); first in the object vocabulary.
NO_OBJECT = "NoObject"
#: The 82 object classes, E.T.'s vocabulary and order.
OBJECTS: tuple[str, ...] = (
    NO_OBJECT, "AlarmClock", "Apple", "ArmChair", "BaseballBat", "BasketBall", "Bathtub", "Bed", "Book",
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

#: Label value that the losses ignore (padding steps, steps without a target), as torch's cross-entropy.
IGNORE_INDEX = -100

#: How the language is cut into tokens of the fusion Transformer (docs/design.md 1.2).
LANGUAGE_GRANULARITIES: tuple[str, ...] = ("word", "sentence", "token")


def check_action_vocabulary(action_names: tuple[str, ...] | list[str], where: str) -> None:
    """Raise unless `action_names` are distinct names ending with stop, then pad (the ids rely on it)."""
    names = list(action_names)
    if len(set(names)) != len(names) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"{where}: action_names must be distinct strings; got {names}")
    if names[-2:] != [STOP_ACTION, PAD_ACTION]:
        raise ValueError(
            f"{where}: action_names must end with {STOP_ACTION!r}, then {PAD_ACTION!r} (pad last: the real "
            f"actions are the ids below it); got {names[-2:]}"
        )


def check_object_vocabulary(object_names: tuple[str, ...] | list[str], where: str) -> None:
    """Raise unless `object_names` are distinct names starting with NoObject."""
    names = list(object_names)
    if len(set(names)) != len(names) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"{where}: object_names must be distinct strings; got {names}")
    if not names or names[0] != NO_OBJECT:
        raise ValueError(f"{where}: object_names must start with {NO_OBJECT!r}; got {names[:1]}")


def checked_vocabularies(
    action_names: Sequence[str] | None, object_names: Sequence[str] | None, where: str
) -> tuple[list[str], list[str]]:
    """The action and object lists of a model or processor (ALFRED's where None), checked.

    `LiamConfig` and `LiamProcessor` both read their vocabularies through here, so they default and fail
    alike; `where` names the owner in the error.
    """
    actions = list(ACTIONS if action_names is None else action_names)
    objects = list(OBJECTS if object_names is None else object_names)
    check_action_vocabulary(actions, where)
    check_object_vocabulary(objects, where)
    return actions, objects
