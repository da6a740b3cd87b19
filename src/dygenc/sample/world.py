"""The household world both sample generators draw from: STAR's objects, relationships and verbs,
the actions (verb-object pairs) each object affords (:data:`HOUSEHOLD`, a :class:`World`), scenes of
stations, and the person's frames over time. The question families and the dataset layouts live in
``star.py`` and ``agqa.py``; other worlds (the new rooms of ``rooms.py``) use the same scenes."""

from __future__ import annotations

import random
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

OBJECTS = (
    "person",
    "broom",
    "picture",
    "closet/cabinet",
    "blanket",
    "window",
    "table",
    "paper/notebook",
    "refrigerator",
    "pillow",
    "cup/glass/bottle",
    "shelf",
    "shoe",
    "medicine",
    "phone/camera",
    "box",
    "sandwich",
    "book",
    "bed",
    "clothes",
    "mirror",
    "sofa/couch",
    "floor",
    "bag",
    "dish",
    "laptop",
    "door",
    "towel",
    "food",
    "chair",
    "doorknob",
    "doorway",
    "groceries",
    "hands",
    "light",
    "vacuum",
    "television",
)
RELATIONSHIPS = (
    "on",
    "behind",
    "in_front_of",
    "on_the_side_of",
    "above",
    "beneath",
    "drinking_from",
    "have_it_on_the_back",
    "wearing",
    "holding",
    "lying_on",
    "covered_by",
    "carrying",
    "eating",
    "leaning_on",
    "sitting_on",
    "twisting",
    "writing_on",
    "standing_on",
    "touching",
    "wiping",
    "at",
    "under",
    "near",
)
# verb -> (base, past, participle, action-class phrase)
VERB_FORMS = {
    "close": ("close", "closed", "closed", "close a {}"),
    "drink": ("drink from", "drank from", "drunk from", "drink from a {}"),
    "eat": ("eat", "ate", "eaten", "eat a {}"),
    "grasp": ("grasp onto", "grasped onto", "grasped onto", "grasp onto a {}"),
    "hold": ("hold", "held", "held", "hold a {}"),
    "lie": ("lie on", "lay on", "lain on", "lie on a {}"),
    "open": ("open", "opened", "opened", "open a {}"),
    "put": ("put down", "put down", "put down", "put a {} somewhere"),
    "sit": ("sit on", "sat on", "sat on", "sit on a {}"),
    "stand": ("stand on", "stood on", "stood on", "stand on a {}"),
    "take": ("take", "took", "taken", "take a {} from somewhere"),
    "throw": ("throw", "threw", "thrown", "throw a {} somewhere"),
    "tidy": ("tidy up", "tidied up", "tidied up", "tidy up a {}"),
    "turn": ("turn on", "turned on", "turned on", "turn on a {}"),
    "walk": ("walk through", "walked through", "walked through", "walk through a {}"),
    "wash": ("wash", "washed", "washed", "wash a {}"),
    "watch": ("watch", "watched", "watched", "watch a {}"),
}
VERBS = tuple(VERB_FORMS)
GERUND = {
    "close": "closing",
    "drink": "drinking from",
    "eat": "eating",
    "grasp": "grasping onto",
    "hold": "holding",
    "lie": "lying on",
    "open": "opening",
    "put": "putting down",
    "sit": "sitting on",
    "stand": "standing on",
    "take": "taking",
    "throw": "throwing",
    "tidy": "tidying up",
    "turn": "turning on",
    "walk": "walking through",
    "wash": "washing",
    "watch": "watching",
}
PLURAL = {"clothes", "groceries", "hands"}  # names that take a plural verb
PORTABLE = (
    "broom",
    "picture",
    "blanket",
    "paper/notebook",
    "pillow",
    "cup/glass/bottle",
    "shoe",
    "medicine",
    "phone/camera",
    "box",
    "sandwich",
    "book",
    "clothes",
    "bag",
    "dish",
    "laptop",
    "towel",
    "food",
    "groceries",
    "vacuum",
)
FIXTURES = (
    "closet/cabinet",
    "window",
    "table",
    "refrigerator",
    "shelf",
    "bed",
    "mirror",
    "sofa/couch",
    "floor",
    "door",
    "chair",
    "doorknob",
    "doorway",
    "hands",
    "light",
    "television",
)
OPENABLE = ("door", "refrigerator", "closet/cabinet", "box", "laptop", "book", "window", "bag")
VERB_OBJECTS = {
    "open": OPENABLE,
    "close": OPENABLE,
    "take": PORTABLE,
    "put": PORTABLE,
    "hold": PORTABLE,
    "throw": ("blanket", "pillow", "shoe", "clothes", "bag", "towel", "box", "food", "paper/notebook", "broom", "book"),
    "tidy": ("closet/cabinet", "blanket", "clothes", "shelf", "table", "towel", "broom", "bed"),
    "wash": ("cup/glass/bottle", "dish", "clothes", "table", "window", "mirror", "towel", "hands"),
    "sit": ("chair", "sofa/couch", "bed", "table", "floor"),
    "lie": ("bed", "sofa/couch", "floor", "blanket"),
    "eat": ("sandwich", "food", "medicine"),
    "drink": ("cup/glass/bottle",),
    "watch": ("television", "picture", "laptop", "window", "mirror", "phone/camera", "book"),
    "turn": ("light", "television", "laptop", "phone/camera"),
    "grasp": ("doorknob",),
    "stand": ("chair", "floor"),
    "walk": ("doorway",),
}
CONTACT = {
    "open": "touching",
    "close": "touching",
    "take": "holding",
    "put": "holding",
    "hold": "holding",
    "throw": "holding",
    "tidy": "touching",
    "wash": "wiping",
    "sit": "sitting_on",
    "lie": "lying_on",
    "eat": "eating",
    "drink": "drinking_from",
    "turn": "touching",
    "grasp": "twisting",
    "stand": "standing_on",
    "watch": "in_front_of",
    "walk": "near",
}
SPATIAL = ("in_front_of", "near", "on_the_side_of")
SUPPORT = ("on", "beneath", "on_the_side_of", "above")

# What a perception model adds to an object's name (*blue cup*, *box with a lid*): a word before it,
# or a phrase after it that starts with "with"; none starts with a vowel, so "a" stays the article
COLOURS = ("red", "blue", "green", "white", "black", "grey", "yellow", "brown")
ATTRIBUTES = {
    "broom": ("wooden", "red", "green"),
    "picture": ("framed", "small", "large"),
    "closet/cabinet": ("wooden", "white", "tall"),
    "blanket": (*COLOURS, "woollen", "striped"),
    "window": ("large", "small", "round"),
    "table": ("wooden", "round", "small", "white"),
    "paper/notebook": ("white", "yellow", "lined"),
    "refrigerator": ("white", "silver", "tall"),
    "pillow": (*COLOURS, "striped"),
    "cup/glass/bottle": (*COLOURS, "plastic", "ceramic", "with a lid"),
    "shelf": ("wooden", "metal", "white"),
    "shoe": (*COLOURS, "leather"),
    "medicine": ("white", "small"),
    "phone/camera": ("black", "white", "silver"),
    "box": ("cardboard", "wooden", "with a lid"),
    "sandwich": ("cheese", "ham"),
    "book": (*COLOURS, "thick", "small"),
    "bed": ("double", "single", "wooden"),
    "clothes": ("dirty", "clean", "folded"),
    "mirror": ("round", "large", "small"),
    "sofa/couch": (*COLOURS, "leather"),
    "floor": ("wooden", "tiled"),
    "bag": (*COLOURS, "leather", "plastic", "canvas"),
    "dish": ("white", "ceramic", "dirty", "clean"),
    "laptop": ("silver", "black", "grey"),
    "door": ("wooden", "white", "front"),
    "towel": (*COLOURS, "striped"),
    "food": ("fresh", "leftover"),
    "chair": ("wooden", "plastic", "folding"),
    "doorknob": ("metal", "brass", "round"),
    "doorway": ("wide", "narrow"),
    "light": ("ceiling", "bright", "small"),
    "vacuum": ("red", "grey", "cordless"),
    "television": ("black", "large", "small"),
}


@dataclass(frozen=True)
class Action:
    verb: str
    obj: str
    forms: tuple[str, str, str, str]  # the verb's (base, past, participle, action-class phrase)

    def phrase(self, form: int) -> str:
        return f"{self.forms[form]} the {self.obj}"


@dataclass(frozen=True)
class World:
    """A vocabulary of places and what can be done there: fixtures (where stations are), portable
    items (spread over the stations), each verb's forms and gerund, the objects it acts on and the
    person's contact relation while it lasts. Scenes, frames and both datasets' question families
    are built on any world; the sample's own is :data:`HOUSEHOLD`."""

    fixtures: tuple[str, ...]
    portable: tuple[str, ...]
    verb_forms: dict[str, tuple[str, str, str, str]]
    verb_objects: dict[str, tuple[str, ...]]
    contact: dict[str, str]
    gerunds: dict[str, str]
    stations: tuple[int, int] = (2, 4)  # fixtures per scene
    items: tuple[int, int] = (3, 6)  # portable items per scene
    separable: tuple[str, ...] = ()  # verbs whose particle follows their object: "put it down", "turn it on"

    @property
    def verbs(self) -> tuple[str, ...]:
        return tuple(self.verb_forms)

    @cached_property
    def actions(self) -> tuple[Action, ...]:
        return tuple(self.action(v, o) for v in self.verbs for o in self.verb_objects[v])

    @cached_property
    def object_verbs(self) -> dict[str, list[str]]:
        """object -> the verbs that act on it, in verb order."""
        out: dict[str, list[str]] = defaultdict(list)
        for a in self.actions:
            out[a.obj].append(a.verb)
        return out

    def action(self, verb: str, obj: str) -> Action:
        return Action(verb, obj, self.verb_forms[verb])

    def it_phrase(self, verb: str) -> str:
        """The verb's base form acting on "it": "open it", "sit on it", "put it down"."""
        base = self.verb_forms[verb][0]
        if verb in self.separable:
            head, particle = base.rsplit(" ", 1)
            return f"{head} it {particle}"
        return f"{base} it"


HOUSEHOLD = World(FIXTURES, PORTABLE, VERB_FORMS, VERB_OBJECTS, CONTACT, GERUND, separable=("put", "tidy", "turn"))
ACTIONS = HOUSEHOLD.actions
OBJECT_VERBS = HOUSEHOLD.object_verbs


@dataclass
class Scene:
    stations: list[list[str]]  # objects reachable from one spot
    routine: bool
    plan: list[Action]

    def station_of(self, obj: str) -> int:
        return next(i for i, objs in enumerate(self.stations) if obj in objs)

    @property
    def objects(self) -> list[str]:
        return [o for objs in self.stations for o in objs]


def make_scene(rng: random.Random, world: World = HOUSEHOLD) -> Scene:
    """Random stations of ``world`` and an action plan over them (a repeated routine for Prediction
    episodes)."""
    while True:
        fixtures = rng.sample(world.fixtures, rng.randint(*world.stations))
        items = rng.sample(world.portable, rng.randint(*world.items))
        stations = [[f] for f in fixtures]
        for item in items:
            rng.choice(stations).append(item)
        objects = {o for s in stations for o in s}
        candidates = [a for a in world.actions if a.obj in objects]
        if len(candidates) >= 6:
            break
    routine = rng.random() < 0.5
    if routine:
        pattern = rng.sample(candidates, rng.randint(2, 3))
        prefix = [a for a in rng.sample(candidates, rng.randint(0, 2)) if a not in pattern]
        plan = prefix + pattern + pattern[:-1]
        plan.append(pattern[-1])  # the action the clip stops before (the Prediction answer)
    else:
        plan = []
        for _ in range(rng.randint(2, 6)):
            choice = rng.choice([a for a in candidates if not plan or a != plan[-1]])
            plan.append(choice)
    return Scene(stations=stations, routine=routine, plan=plan)


@dataclass
class FrameState:
    station: int | None  # None while walking between stations
    action: Action | None
    spatial: dict[str, str]  # station object -> person's spatial relation to it


def simulate(scene: Scene, rng: random.Random, spatial: Sequence[str] = SPATIAL) -> list[FrameState]:
    """Graph states over time; the last action of a routine episode is not performed (the clip
    ends before it). ``spatial`` holds the person's spatial relations to station objects (another
    dataset's vocabulary of the same length draws the same random numbers)."""
    performed = scene.plan[:-1] if scene.routine else scene.plan
    states: list[FrameState] = []
    station: int | None = None
    relations: dict[str, str] = {}

    def stay(action: Action | None, count: int) -> None:
        for _ in range(count):
            if rng.random() < 0.3 and relations:  # the person shifts a little
                obj = rng.choice(sorted(relations))
                relations[obj] = rng.choice(spatial)
            states.append(FrameState(station, action, dict(relations)))

    for action in performed:
        target = scene.station_of(action.obj)
        if target != station:
            if station is not None:
                station, relations = None, {}
                stay(None, 1)
            station = target
            relations = {o: rng.choice(spatial) for o in scene.stations[station]}
        stay(None, rng.randint(0, 1))
        stay(action, rng.randint(1, 2))
    stay(None, 1)
    return states


def new_video_id(rng: random.Random, taken: set[str]) -> str:
    """A fresh 5-character video id, as Charades names its videos, added to ``taken``."""
    alphabet = "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZ"
    while True:
        vid = "".join(rng.choice(alphabet) for _ in range(5))
        if vid not in taken:
            taken.add(vid)
            return vid
