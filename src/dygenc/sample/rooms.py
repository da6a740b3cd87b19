"""Rooms the household never has, for the ``test_novel_rooms`` split: a garage, a garden, an office
and a laundry, each with its own fixtures, portable things and affordances, beside a few household
objects (a table, a cup, a towel) that such rooms have too.

Unlike the relabelled splits, these are new scenes, not renamed household ones: an unknown verb acts
on unknown objects (*water the flower bed*), a known verb on unknown ones (*open the tumble dryer*),
an unknown verb on known ones (*fill the cup/glass/bottle*), in rooms with more stations and more
things on them. Nothing but this module and the ``sample`` command that writes the split reads these
words (``tests/test_rooms.py`` checks it), so no model, vocabulary or tuning choice ever sees them
before the split is asked.
"""

from __future__ import annotations

from dygenc.sample.world import CONTACT, HOUSEHOLD, VERB_FORMS, VERB_OBJECTS, World

SPLIT = "test_novel_rooms"

# verb -> (base, past, participle, action-class phrase), its gerund, the person's contact relation while it lasts
ROOM_VERBS = {
    "water": (("water", "watered", "watered", "water a {}"), "watering", "in_front_of"),
    "plug in": (("plug in", "plugged in", "plugged in", "plug in a {}"), "plugging in", "touching"),
    "empty": (("empty", "emptied", "emptied", "empty a {}"), "emptying", "holding"),
    "fill": (("fill", "filled", "filled", "fill a {}"), "filling", "holding"),
    "load": (("load", "loaded", "loaded", "load a {}"), "loading", "touching"),
    "repair": (("repair", "repaired", "repaired", "repair a {}"), "repairing", "touching"),
    "hang up": (("hang up", "hung up", "hung up", "hang up a {}"), "hanging up", "holding"),
    "push": (("push", "pushed", "pushed", "push a {} somewhere"), "pushing", "holding"),
    "trim": (("trim", "trimmed", "trimmed", "trim a {}"), "trimming", "touching"),
    "inflate": (("inflate", "inflated", "inflated", "inflate a {}"), "inflating", "touching"),
}
SEPARABLE = ("plug in", "hang up")  # "plug it in", "hang it up"
# room -> (fixtures, portable things) of its own
ROOMS = {
    "garage": (
        ("car", "tool rack", "chest freezer"),
        ("tire", "jerry can", "extension cord", "bicycle", "lawnmower", "wheelbarrow"),
    ),
    "garden": (
        ("flower bed", "hedge", "garden shed", "birdbath"),
        ("watering can", "rake", "shovel", "flowerpot", "garden hose", "seed tray"),
    ),
    "office": (
        ("filing cabinet", "copier", "water cooler", "shredder"),
        ("binder", "hole punch", "clipboard", "desk fan", "paper tray"),
    ),
    "laundry": (
        ("washing machine", "tumble dryer", "ironing board", "drying rack"),
        ("laundry basket", "detergent", "steam iron", "hanger", "lint roller"),
    ),
}
# household things any of these rooms may hold too
KNOWN_FIXTURES = ("table", "floor", "door", "shelf", "chair", "window")
KNOWN_PORTABLE = ("box", "towel", "cup/glass/bottle", "bag", "clothes", "phone/camera")
OPENABLE = ("car", "garden shed", "filing cabinet", "chest freezer", "washing machine", "tumble dryer", "copier")
WHEELED = ("bicycle", "lawnmower", "wheelbarrow")  # pushed, not carried
CARRIED = tuple(o for _, portable in ROOMS.values() for o in portable if o not in WHEELED)
# what each verb acts on in these rooms (household verbs keep their household objects as well)
AFFORDANCES = {
    "open": OPENABLE,
    "close": OPENABLE,
    "take": CARRIED,
    "put": CARRIED,
    "hold": ("jerry can", "watering can", "rake", "shovel", "garden hose", "binder", "clipboard", "steam iron",
             "hanger", "lint roller"),
    "wash": ("car", "flowerpot", "birdbath", "bicycle"),
    "sit": ("ironing board",),
    "water": ("flower bed", "hedge", "flowerpot", "seed tray", "birdbath"),
    "plug in": ("extension cord", "copier", "shredder", "washing machine", "tumble dryer", "steam iron",
                "water cooler", "chest freezer", "desk fan"),
    "empty": ("laundry basket", "watering can", "jerry can", "wheelbarrow", "shredder", "paper tray", "box", "bag",
              "cup/glass/bottle"),
    "fill": ("watering can", "jerry can", "wheelbarrow", "washing machine", "birdbath", "laundry basket",
             "paper tray", "flowerpot", "cup/glass/bottle", "box"),
    "load": ("washing machine", "tumble dryer", "copier", "car", "wheelbarrow", "drying rack"),
    "repair": ("bicycle", "lawnmower", "tire", "copier", "shredder", "desk fan", "hole punch", "chair", "door"),
    "hang up": ("clothes", "towel", "garden hose", "extension cord", "bag", "clipboard", "hanger"),
    "push": ("lawnmower", "wheelbarrow", "bicycle", "chair", "box"),
    "trim": ("hedge", "flower bed"),
    "inflate": ("tire", "bicycle"),
}  # fmt: skip


def room_world(room: str) -> World:
    """One room's world: its own fixtures and things with the household's that it may hold, and
    every verb that acts on something there."""
    own_fixtures, own_portable = ROOMS[room]
    fixtures, portable = own_fixtures + KNOWN_FIXTURES, own_portable + KNOWN_PORTABLE
    present = set(fixtures + portable)
    forms = dict(VERB_FORMS) | {verb: forms for verb, (forms, _, _) in ROOM_VERBS.items()}
    gerunds = dict(HOUSEHOLD.gerunds) | {verb: gerund for verb, (_, gerund, _) in ROOM_VERBS.items()}
    contact = dict(CONTACT) | {verb: relation for verb, (_, _, relation) in ROOM_VERBS.items()}
    verb_objects = {}
    for verb in forms:
        objects = tuple(o for o in VERB_OBJECTS.get(verb, ()) + AFFORDANCES.get(verb, ()) if o in present)
        if objects:
            verb_objects[verb] = tuple(dict.fromkeys(objects))
    verbs = {verb: forms[verb] for verb in verb_objects}
    return World(
        fixtures=fixtures,
        portable=portable,
        verb_forms=verbs,
        verb_objects=verb_objects,
        contact={verb: contact[verb] for verb in verbs},
        gerunds={verb: gerunds[verb] for verb in verbs},
        stations=(3, 5),
        items=(4, 8),
        separable=tuple(v for v in HOUSEHOLD.separable + SEPARABLE if v in verbs),
    )


NOVEL_ROOMS = tuple(room_world(room) for room in ROOMS)
