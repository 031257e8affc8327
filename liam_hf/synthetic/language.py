"""The synthetic world's language.

Names of the classes, goal and step templates, and the annotations of a trial (several per trial, each a goal
and one sentence per subgoal, like ALFRED's turk annotations).
"""

from __future__ import annotations

import numpy as np

NAMES: dict[str, list[str]] = {
    "CounterTop": ["counter", "countertop", "kitchen counter"],
    "DiningTable": ["dining table", "table", "kitchen table"],
    "CoffeeTable": ["coffee table", "low table"],
    "Cabinet": ["cabinet", "cupboard"],
    "Fridge": ["fridge", "refrigerator"],
    "Microwave": ["microwave", "microwave oven"],
    "Sink": ["sink", "sink basin", "kitchen sink"],
    "Shelf": ["shelf", "shelves"],
    "SideTable": ["side table", "end table", "nightstand"],
    "Desk": ["desk", "work desk"],
    "Sofa": ["sofa", "couch"],
    "ArmChair": ["armchair", "arm chair", "chair"],
    "Dresser": ["dresser", "chest of drawers"],
    "TVStand": ["tv stand", "television stand"],
    "Bed": ["bed"],
    "GarbageCan": ["trash can", "garbage can", "bin"],
    "FloorLamp": ["floor lamp", "lamp", "standing lamp"],
    "DeskLamp": ["desk lamp", "lamp", "table lamp"],
    "RemoteControl": ["remote", "remote control", "tv remote"],
    "CellPhone": ["cell phone", "phone", "mobile phone"],
    "KeyChain": ["keys", "key chain", "set of keys"],
    "Glassbottle": ["glass bottle", "bottle"],
    "WineBottle": ["wine bottle", "bottle of wine"],
    "Mug": ["mug", "coffee mug"],
    "AlarmClock": ["alarm clock", "clock"],
    "TissueBox": ["tissue box", "box of tissues"],
    "DishSponge": ["sponge", "dish sponge"],
    "BasketBall": ["basketball", "ball"],
    "TennisRacket": ["tennis racket", "racket"],
    "BaseballBat": ["baseball bat", "bat"],
    "Laptop": ["laptop", "computer"],
    "Newspaper": ["newspaper", "paper"],
    "SoapBottle": ["soap bottle", "bottle of soap"],
    "ButterKnife": ["butter knife"],
    "CreditCard": ["credit card", "card"],
    "Pot": ["pot", "cooking pot"],
    "Pan": ["pan", "frying pan"],
    "CD": ["cd", "disc"],
}
INSIDE_PREP = {"Cabinet", "Fridge", "Microwave", "Sink", "GarbageCan", "Box"}

GOAL_TEMPLATES = {
    "pick_and_place_simple": [
        "Put {a_obj} {prep} the "
        "{recep}.", "Place {a_obj} {prep} the {recep}.", "Move {a_obj} to the {recep}.",
        "Pick up {a_obj} and put it {prep} the {recep}.", "Take the {obj} from the {src} to the {recep}.",
        "Set {a_obj} {prep} the {recep}.",
    ],
    "sliced": [
        "Put a slice of {obj} {prep} the {recep}.", "Cut {a_obj} and place a slice {prep} the {recep}.",
        "Slice the {obj} and move a piece to the {recep}.", "Place a sliced {obj} {prep} the {recep}.",
    ],
    "pick_two_obj_and_place": [
        "Put two {objs} {prep} the {recep}.", "Place both {objs} {prep} the {recep}.",
        "Move two {objs} to the {recep}.", "Take two {objs} and put them {prep} the {recep}.",
    ],
    "look_at_obj_in_light": [
        "Examine {a_obj} by the light of the {lamp}.", "Look at {a_obj} under the {lamp}.",
        "Pick up {a_obj} and turn on the {lamp}.", "Hold {a_obj} and switch on the {lamp}.",
    ],
    "pick_heat_then_place_in_recep": [
        "Put a heated {obj} {prep} the {recep}.", "Heat {a_obj} and put it {prep} the {recep}.",
        "Warm up the {obj} in the microwave, then place it {prep} the {recep}.",
        "Place a hot {obj} {prep} the {recep}.",
    ],
    "pick_cool_then_place_in_recep": [
        "Put a chilled {obj} {prep} the {recep}.", "Cool {a_obj} and put it {prep} the {recep}.",
        "Chill the {obj} in the fridge, then place it {prep} the {recep}.",
        "Place a cold {obj} {prep} the {recep}.",
    ],
    "pick_clean_then_place_in_recep": [
        "Put a clean {obj} {prep} the {recep}.", "Wash {a_obj} and put it {prep} the {recep}.",
        "Rinse the {obj} in the sink, then place it {prep} the {recep}.",
        "Clean the {obj} and set it {prep} the {recep}.",
    ],
}  # fmt: skip
GOTO_TEMPLATES = {
    "ahead": ["Walk forward to the "
        "{dest}.", "Go straight to the {dest}.", "Head to the {dest} in front of you.",
              "Go to the {dest}."],
    "left": ["Turn left and go to the {dest}.", "Turn to your left and walk to the {dest}.",
             "Go left to the {dest}.", "Head to the {dest} on your left."],
    "right": ["Turn right and go to the {dest}.", "Turn to your right and walk to the {dest}.",
              "Go right to the {dest}.", "Head to the {dest} on your right."],
    "behind": ["Turn around and go to the {dest}.", "Turn around and walk to the {dest}.",
               "Go to the {dest} behind you.", "Turn back and head to the {dest}."],
}  # fmt: skip
STEP_TEMPLATES = {
    "pickup": ["Pick up the {obj} {prep2} the {recep}.", "Take the {obj} {prep2} the {recep}.",
               "Grab the {obj}.", "Pick up the {obj}."],
    "put": ["Put the {obj} {prep} the {recep}.", "Place the {obj} {prep} the {recep}.",
            "Set the {obj} down {prep} the {recep}.", "Leave the {obj} {prep} the {recep}."],
    "heat": ["Heat the {obj} in the microwave, then take it "
        "out.", "Warm the {obj} in the microwave and remove it.",
             "Put the {obj} in the microwave, turn it on, then take the {obj} out."],
    "cool": ["Chill the {obj} in the fridge, then take it "
        "out.", "Cool the {obj} in the refrigerator and remove it.",
             "Put the {obj} in the fridge, close it, then take the {obj} back out."],
    "clean": ["Rinse the {obj} in the sink, then pick it up.", "Wash the {obj} under the faucet and take it.",
              "Put the {obj} in the sink, run the water, then pick it up."],
    "toggle": ["Turn on the {lamp}.", "Switch on the {lamp}.", "Turn the {lamp} on."],
    "slice": ["Cut the {obj} with the knife.", "Slice the {obj}.", "Use the knife to slice the {obj}."],
    "pickup_slice": ["Pick up a slice of "
        "{obj}.", "Take a piece of the sliced {obj}.", "Grab a slice of {obj}."],
}  # fmt: skip


def _camel_words(name: str) -> str:
    """A class name in words: "RemoteControl" -> "remote control"."""
    out = []
    for ch in name:
        if ch.isupper() and out:
            out.append(" ")
        out.append(ch.lower())
    return "".join(out)


def names(cls: str) -> list[str]:
    """The ways an instruction may name a class."""
    return NAMES.get(cls, [_camel_words(cls)])


def _article(word: str) -> str:
    """The word with its indefinite article: "apple" -> "an apple"."""
    return ("an " if word[0] in "aeiou" else "a ") + word


def _plural(word: str) -> str:
    """English plural of a class name."""
    if word.endswith(("s", "sh", "ch", "x")):
        return word + "es"
    if word.endswith("y") and word[-2] not in "aeiou":
        return word[:-1] + "ies"
    if word.endswith("fe"):
        return word[:-2] + "ves"
    if word.endswith("o"):
        return word + "es"
    return word + "s"


def pick(rng: np.random.Generator, items: list):
    """One item, drawn uniformly (one ``rng.integers`` draw, so the generator's stream is fixed)."""
    return items[int(rng.integers(len(items)))]


def annotations(rng: np.random.Generator, task_type: str, pddl: dict, ann_steps: list, src_cls: str,
                sliced: bool, n: int = 3) -> list[dict]:  # fmt: skip
    """``n`` annotations of a trial: a goal from the task's templates and one sentence per subgoal.

    ``ann_steps`` are the subgoals as (kind, fields) pairs recorded by the expert.
    """
    anns = []
    for _ in range(n):
        obj = pick(rng, names(pddl["object_target"]))
        fields = {
            "obj": obj,
            "a_obj": _article(obj),
            "objs": _plural(obj),
            "src": pick(rng, names(src_cls)),
        }
        if pddl["parent_target"]:
            rc = pddl["parent_target"]
            fields["recep"] = pick(rng, names(rc))
            fields["prep"] = "in" if rc in INSIDE_PREP else "on"
        if pddl["toggle_target"]:
            fields["lamp"] = pick(rng, names(pddl["toggle_target"]))
        key = "sliced" if sliced else task_type
        goal = pick(rng, GOAL_TEMPLATES[key]).format(**fields)
        goal = goal[0].upper() + goal[1:]
        steps = []
        for kind, f in ann_steps:
            if kind == "goto":
                dest = f["dest"]
                text = pick(rng, GOTO_TEMPLATES[f["dir"]]).format(dest=pick(rng, names(dest)))
            else:
                g = {}
                if "obj" in f:
                    g["obj"] = obj if f["obj"] == pddl["object_target"] else pick(rng, names(f["obj"]))
                if "recep" in f:
                    g["recep"] = pick(rng, names(f["recep"]))
                    g["prep"] = "in" if f["recep"] in INSIDE_PREP else "on"
                    g["prep2"] = "from" if f["recep"] in INSIDE_PREP else "off"
                    if g["prep2"] == "off":
                        g["prep2"] = pick(rng, ["off", "from"])
                if "lamp" in f:
                    g["lamp"] = fields.get("lamp") or pick(rng, names(f["lamp"]))
                text = pick(rng, STEP_TEMPLATES[kind]).format(**g)
            steps.append(text[0].upper() + text[1:])
        anns.append({
            "assignment_id": f"SYNTH_{int(rng.integers(1 << 48)):012X}",
            "high_descs": steps,
            "task_desc": goal,
            "votes": [1, 1],
        })  # fmt: skip
    return anns
