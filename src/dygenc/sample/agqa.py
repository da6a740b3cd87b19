"""AGQA 2.0 in its exact layout, at any size, from the household world of the STAR-format sample.

Written into the output folder (replaced atomically)::

    AGQA_balanced/{split}_balanced.txt          one JSON object: question id -> question record
    AGQA_scene_graphs/AGQA_{split}_stsgs.pkl    video id -> {vertex id -> vertex} (pickle protocol 2)
    ENG.txt                                     class id -> English (JSON)

A video is a scene of :mod:`dygenc.sample.star` (stations, a plan of verb-object actions, the
person walking between stations) labelled with Action Genome's classes as AGQA numbers them:
``o1`` the person and ``o2``... the objects, ``r1``-``r3`` attention, ``r4``-``r9`` spatial and
``r10``-``r26`` contact relations, ``v000``... the verbs, ``c000``... the verb-object actions.
Every object in a frame has an attention, a spatial and a contact relation to the person, and a
verb while it is acted on. Video lengths follow AGQA 2.0's (median 28 frames, 5th-95th percentile
10-60).

Scene-graph vertices, as in AGQA's pickles (links are the vertex dicts themselves):

- frame ``"000105"``: ``id``, ``secs``, ``type: frame``, ``metadata`` (the split), ``objects``
  (``{"names": [class ids], "vertices": [object vertices]}``), ``attention`` / ``contact`` /
  ``spatial`` / ``verb`` (the frame's relation vertices), ``actions``, ``prev`` / ``next``;
- object ``"o12/000105"``: ``class``, its relation vertices per kind, ``visible``, ``bbox`` (a tuple
  of four floats, ``None`` when not visible), ``metadata`` (``{"tag", "set"}``), ``frame_num``,
  ``secs``, ``prev`` / ``next`` (the same object in its previous / next frame);
- relation ``"r15/000105"`` (one per class and frame): ``type`` (its kind), ``class``,
  ``objects``, ``metadata``, ``frame``, ``secs``, ``prev`` / ``next``;
- action ``"c012/1"`` (class / occurrence): ``type: action``, ``charades``, ``phrase``,
  ``start``, ``end``, ``length`` (seconds), ``objects``, its object's relation vertices per kind,
  ``all_f`` (its frame ids).

Questions follow AGQA's templates (:data:`TEMPLATES`) with its reasoning (``global``), semantic,
structural and answer-type categories. Each answer is computed from the frames' relations, only
over the frames the question's ``sg_grounding`` names (``"X-X"``: the whole video), and answers are
balanced: yes / no (or before / after) half each, open answers spread evenly over the candidates a video offers.
Questions about a few held-out relation-object compositions (:data:`NOVEL_COMPOSITIONS`) are
asked only in the test split, marked ``novel_comp: 1``.

Questions per video and the train / test ratio are AGQA 2.0's (:data:`AGQA_SIZES`), so the full
size is ``--train-questions 1600872 --test-questions 669195`` (7,787 + 1,814 videos). Videos are
generated one at a time from their own seed and written as they come, so memory stays bounded at
any size; questions are shuffled within chunks of videos, so a video's questions are not
contiguous in the file.
"""

from __future__ import annotations

import contextlib
import heapq
import json
import pickle
import random
import sys
import threading
from collections import defaultdict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import IO, Any

from dygenc.errors import ParamsError
from dygenc.io import atomic_dir
from dygenc.sample.phrasing import reword
from dygenc.sample.world import (
    HOUSEHOLD,
    OBJECTS,
    PLURAL,
    Action,
    Scene,
    World,
    make_scene,
    new_video_id,
    simulate,
)

AGQA_SIZES = {"train": (1_600_872, 7_787), "test": (669_195, 1_814)}  # AGQA 2.0 balanced: questions, videos
FPS = 24.0
CHUNK_VIDEOS = 32  # questions are shuffled within this many consecutive videos

ATTENTION = ("looking_at", "not_looking_at", "unsure")
AG_SPATIAL = ("above", "beneath", "in_front_of", "behind", "on_the_side_of", "in")
AG_CONTACT = (
    "carrying",
    "covered_by",
    "drinking_from",
    "eating",
    "have_it_on_the_back",
    "holding",
    "leaning_on",
    "lying_on",
    "not_contacting",
    "other_relationship",
    "sitting_on",
    "standing_on",
    "touching",
    "twisting",
    "wearing",
    "wiping",
    "writing_on",
)
STATION_SPATIAL = ("in_front_of", "on_the_side_of", "behind")  # where the person stands at a station
RELATION_ID = {name: f"r{i + 1}" for i, name in enumerate(ATTENTION + AG_SPATIAL + AG_CONTACT)}
# relations questions ask about: (base form, participle); "contact" is any contact but not_contacting
REL_FORMS = {
    "contact": ("contact", "contacting"),
    "looking_at": ("look at", "looking at"),
    "holding": ("hold", "holding"),
    "touching": ("touch", "touching"),
    "sitting_on": ("sit on", "sitting on"),
    "lying_on": ("lie on", "lying on"),
    "eating": ("eat", "eating"),
    "drinking_from": ("drink from", "drinking from"),
    "wiping": ("wipe", "wiping"),
    "twisting": ("twist", "twisting"),
    "standing_on": ("stand on", "standing on"),
}
_RELATION_OF = {participle: relation for relation, (_, participle) in REL_FORMS.items()}
NOT_CONTACT = ("not_contacting", "other_relationship")
NOVEL_COMPOSITIONS = {("holding", "dish"), ("touching", "box"), ("sitting_on", "bed"), ("looking_at", "laptop")}
MIN_LONGER = 1.5  # duration questions compare actions whose lengths differ at least this much


def in_contact(kinds: dict[str, list[str]]) -> bool:
    """Whether a frame's relations to an object (``kind -> names``) include a contact."""
    return any(name not in NOT_CONTACT for name in kinds["contact"])


def short_name(obj: str) -> str:
    """AGQA's short English of an object: "cup/glass/bottle" -> "cup"."""
    return obj.split("/")[0]


def article(obj: str, name: str) -> str:
    """The article before an object's printed ``name``: "some" for a plural object, "an" before a vowel."""
    if short_name(obj) in PLURAL:
        return "some"
    return "an" if name[:1].lower() in "aeiou" else "a"


@dataclass(frozen=True)
class Classes:
    """A world's objects, verbs and actions as AGQA numbers and words them: ``o1`` the person and
    ``o2``... the objects (in ``objects``' order), ``v000``... the verbs, ``c000``... the verb-object
    actions; the English of an action; the objects each relation can hold with in the world (the
    distractors of negative questions)."""

    world: World
    objects: tuple[str, ...]  # the person first

    @classmethod
    def of(cls, world: World) -> Classes:
        """A world other than the household's: the person, its fixtures, its portable things."""
        return cls(world, ("person", *world.fixtures, *world.portable))

    @cached_property
    def object_id(self) -> dict[str, str]:
        return {name: f"o{i + 1}" for i, name in enumerate(self.objects)}

    @cached_property
    def verb_id(self) -> dict[str, str]:
        return {verb: f"v{i:03d}" for i, verb in enumerate(self.world.verbs)}

    @cached_property
    def action_id(self) -> dict[Action, str]:
        return {action: f"c{i:03d}" for i, action in enumerate(self.world.actions)}

    @cached_property
    def name(self) -> dict[str, str]:
        return {obj: short_name(obj) for obj in self.objects}

    @cached_property
    def relation_verbs(self) -> set[str]:
        """Verbs worded as a relation ("Did they hold a cup?" asks the holding relation): no action
        question asks them."""
        bases = {base for base, _ in REL_FORMS.values()}
        return {verb for verb, forms in self.world.verb_forms.items() if forms[0] in bases}

    def contact_of(self, verb: str) -> str:
        """The contact relation a verb shows in Action Genome's classes (watching touches nothing)."""
        relation = self.world.contact[verb]
        return relation if relation in AG_CONTACT else "not_contacting"

    @cached_property
    def plausible(self) -> dict[str, tuple[str, ...]]:
        """Objects a relation can hold with in this world: the distractors of negative questions."""
        actions = self.world.actions
        out = {
            "looking_at": self.objects[1:],
            "contact": tuple(sorted({a.obj for a in actions if self.contact_of(a.verb) not in NOT_CONTACT})),
        }
        for relation in REL_FORMS:
            if relation not in out:
                out[relation] = tuple(sorted({a.obj for a in actions if self.contact_of(a.verb) == relation}))
        out["standing_on"] = tuple(sorted(set(out["standing_on"]) | {"floor"}))  # walking between stations
        return out

    def action_phrase(self, action: Action) -> str:
        """Charades' phrase of an action, also the answer of action questions: "opening a door"."""
        return f"{self.world.gerunds[action.verb]} {article(action.obj, self.name[action.obj])} {self.name[action.obj]}"

    def named_action(self, action: Action) -> str:
        """An action as a question names it: "opening the door"."""
        return f"{self.world.gerunds[action.verb]} the {self.name[action.obj]}"

    def english(self) -> dict[str, str]:
        """ENG.txt: every class id the files use -> its English."""
        eng = {self.object_id[o]: self.name[o] for o in self.objects}
        eng.update({rid: name.replace("_", " ") for name, rid in RELATION_ID.items()})
        eng.update({self.verb_id[v]: v for v in self.world.verbs})  # Charades' verbs: "hold", not "holding"
        eng.update({self.action_id[a]: self.action_phrase(a) for a in self.world.actions})
        return eng


HOUSEHOLD_CLASSES = Classes(HOUSEHOLD, OBJECTS)  # in STAR's order of objects


# ---------------------------------------------------------------------------------------------
# Videos: frames, their relations, and the scene-graph pickle's vertices


@dataclass
class ActionSpan:
    """One performed action: its frames ``first``..``last`` (indices) and its vertex id."""

    action: Action
    first: int
    last: int
    vertex_id: str
    start: float
    end: float

    @property
    def length(self) -> float:
        return self.end - self.start


@dataclass
class Video:
    """A generated video: per frame (time order) its id, seconds and the person's relations to each
    object (``object -> kind -> relation names``, verbs under ``verb``), the actions performed and
    the scene's stations."""

    video_id: str
    frame_ids: list[str]
    secs: list[float]
    relations: list[dict[str, dict[str, list[str]]]]
    actions: list[ActionSpan]
    stations: list[list[str]]  # the scene's stations, each its fixture first
    classes: Classes  # the world it is drawn from


def _frame_relations(scene, state, rng: random.Random, classes: Classes) -> dict[str, dict[str, list[str]]]:
    """The person's relations to the objects seen in one frame."""
    here = scene.stations[state.station] if state.station is not None else []
    out: dict[str, dict[str, list[str]]] = {}
    for obj in scene.objects:
        if obj in here:
            spatial = state.spatial[obj]
        elif rng.random() < 0.2:  # seen across the room
            spatial = rng.choice(STATION_SPATIAL)
        else:
            continue
        acting = state.action is not None and state.action.obj == obj
        if acting or rng.random() < 0.3:
            attention = "looking_at"
        else:
            attention = "unsure" if rng.random() < 0.1 else "not_looking_at"
        out[obj] = {
            "attention": [attention],
            "spatial": [spatial],
            "contact": [classes.contact_of(state.action.verb) if acting else "not_contacting"],
            "verb": [state.action.verb] if acting else [],
        }
    if state.station is None:  # walking between stations
        out["floor"] = {"attention": ["not_looking_at"], "spatial": ["beneath"], "contact": ["standing_on"], "verb": []}
    return out


def make_video(video_id: str, rng: random.Random, short: bool = False, classes: Classes = HOUSEHOLD_CLASSES) -> Video:
    """One video: the stations of a scene of ``classes``' world (the sample's household by
    default), 3-9 actions there (a Charades video has ~7), each graph state held for a few frames;
    ``short``: 2-3 actions, each graph state one frame (the key frames a robot's perception keeps)."""
    stations = make_scene(rng, classes.world).stations
    candidates = [a for a in classes.world.actions if any(a.obj in objects for objects in stations)]
    plan: list[Action] = []
    for _ in range(rng.randint(2, 3) if short else rng.randint(3, 9)):
        plan.append(rng.choice([a for a in candidates if not plan or a != plan[-1]]))
    scene = Scene(stations, routine=False, plan=plan)
    states = simulate(scene, rng, STATION_SPATIAL)
    pace = 0.0 if short else rng.lognormvariate(0.3, 0.45)  # frames per state, per video: AGQA's length spread
    frame = rng.randint(0, 40)
    video = Video(video_id, [], [], [], [], stations, classes)
    for state in states:
        first = len(video.frame_ids)
        relations = _frame_relations(scene, state, rng, classes)
        for held in range(1 + int(rng.expovariate(1.0) * pace)):
            if held and rng.random() < 0.35:  # a glance elsewhere, an object coming into view
                relations = _frame_relations(scene, state, rng, classes)
            video.frame_ids.append(f"{frame:06d}")
            video.secs.append(round(frame / FPS, 3))
            video.relations.append(relations)
            frame += rng.randint(8, 40)
        action = state.action
        if action is None:
            continue
        last = len(video.frame_ids) - 1
        previous = video.actions[-1] if video.actions else None
        if previous is not None and previous.action == action and previous.last == first - 1:
            previous.last = last  # the same action over consecutive states
        else:
            occurrence = 1 + sum(a.action == action for a in video.actions)
            video.actions.append(ActionSpan(action, first, last, f"{classes.action_id[action]}/{occurrence}", 0.0, 0.0))
    for span in video.actions:
        span.start = video.secs[span.first]
        # the action lasts until the next frame shows it no longer
        span.end = video.secs[span.last + 1] if span.last + 1 < len(video.secs) else round(frame / FPS, 3)
    return video


def scene_graph(video: Video, split: str, rng: random.Random) -> dict[str, dict]:
    """The video's entry of the stsgs pickle: vertex id -> vertex, linked as AGQA links them."""
    classes = video.classes
    graph: dict[str, dict] = {}
    latest: dict[str, dict] = {}  # class id -> its vertex in the latest frame that has it

    def link(vertex: dict, key: str) -> None:
        previous = latest.get(key)
        vertex["prev"] = previous
        if previous is not None:
            previous["next"] = vertex
        latest[key] = vertex
        graph[vertex["id"]] = vertex

    for fid, secs, relations in zip(video.frame_ids, video.secs, video.relations):
        frame = {
            "id": fid,
            "secs": secs,
            "type": "frame",
            "metadata": split,
            "objects": {"names": [], "vertices": []},
            "attention": [],
            "contact": [],
            "spatial": [],
            "verb": [],
            "actions": [],
            "next": None,
        }
        link(frame, "frame")
        by_class: dict[str, dict] = {}
        for obj, kinds in relations.items():
            cls = classes.object_id[obj]
            visible = rng.random() > 0.05
            bbox = None
            if visible:
                x, y = rng.uniform(0, 420), rng.uniform(0, 300)
                bbox = (
                    round(x, 2),
                    round(y, 2),
                    round(x + rng.uniform(20, 220), 2),
                    round(y + rng.uniform(20, 180), 2),
                )
            vertex = {
                "id": f"{cls}/{fid}",
                "type": "object",
                "class": cls,
                "attention": [],
                "contact": [],
                "spatial": [],
                "verb": [],
                "visible": visible,
                "bbox": bbox,
                "metadata": {"tag": f"{video.video_id}.mp4/{classes.name[obj]}/{fid}", "set": split},
                "frame_num": fid,
                "secs": secs,
                "next": None,
            }
            link(vertex, cls)
            frame["objects"]["names"].append(cls)
            frame["objects"]["vertices"].append(vertex)
            for kind, names in kinds.items():
                for name in names:
                    rcls = classes.verb_id[name] if kind == "verb" else RELATION_ID[name]
                    relation = by_class.get(rcls)
                    if relation is None:
                        relation = {
                            "id": f"{rcls}/{fid}",
                            "type": kind,
                            "class": rcls,
                            "objects": [],
                            "metadata": split,
                            "frame": fid,
                            "secs": secs,
                            "next": None,
                        }
                        link(relation, rcls)
                        by_class[rcls] = relation
                        frame[kind].append(relation)
                    relation["objects"].append(vertex)
                    vertex[kind].append(relation)
    for span in video.actions:
        frames = [graph[fid] for fid in video.frame_ids[span.first : span.last + 1]]
        cls = classes.object_id[span.action.obj]
        vertex = {
            "id": span.vertex_id,
            "type": "action",
            "charades": classes.action_id[span.action],
            "phrase": classes.action_phrase(span.action),
            "start": span.start,
            "end": span.end,
            "length": round(span.length, 3),
            "objects": [cls],
        }
        for kind in ("attention", "contact", "spatial", "verb"):
            vertex[kind] = [r for f in frames for r in f[kind] if any(o["class"] == cls for o in r["objects"])]
        vertex["all_f"] = [f["id"] for f in frames]
        graph[span.vertex_id] = vertex
        for f in frames:
            f["actions"].append(vertex)
    return graph


# ---------------------------------------------------------------------------------------------
# Questions


@dataclass(frozen=True)
class Template:
    """An AGQA question template and its categories."""

    name: str
    reasoning: tuple[str, ...]  # AGQA's "global"
    semantic: str
    structural: str
    binary: bool
    steps: int
    weight: float  # its share of the questions, where a video allows


TEMPLATES = (
    Template("obj_exists", ("exists", "obj-rel"), "object", "verify", True, 2, 0.10),
    Template("obj_exists_time", ("exists", "obj-rel", "sequencing"), "object", "verify", True, 4, 0.12),
    Template("obj_and", ("exists", "obj-rel"), "object", "logic", True, 4, 0.05),
    Template("obj_xor", ("exists", "obj-rel"), "object", "logic", True, 4, 0.05),
    Template("obj_what", ("obj-rel",), "object", "query", False, 2, 0.03),
    Template("obj_what_time", ("obj-rel", "sequencing"), "object", "query", False, 4, 0.10),
    Template("obj_choose", ("obj-rel",), "object", "choose", False, 3, 0.07),
    Template("obj_first_choose", ("obj-rel", "superlative"), "object", "choose", False, 4, 0.04),
    Template("obj_first_verify", ("obj-rel", "superlative"), "object", "verify", True, 4, 0.04),
    Template("obj_first_last", ("obj-rel", "superlative"), "object", "query", False, 3, 0.05),
    Template("obj_act_what", ("obj-act",), "object", "query", False, 2, 0.03),
    Template("obj_act_choose", ("obj-act",), "object", "choose", False, 3, 0.04),
    Template("obj_act_time", ("obj-act", "sequencing"), "object", "query", False, 4, 0.06),
    Template("act_what_time", ("action-recognition", "sequencing"), "action", "query", False, 4, 0.10),
    Template("act_first_last", ("action-recognition", "superlative"), "action", "query", False, 3, 0.08),
    Template("act_longer_choose", ("duration-comparison",), "action", "compare", False, 5, 0.04),
    Template("act_longer_verify", ("duration-comparison",), "action", "compare", True, 5, 0.04),
    Template("rel_what_time", ("rel-act", "sequencing"), "relation", "query", False, 4, 0.05),
    Template("rel_while_verify", ("rel-act", "exists"), "relation", "verify", True, 3, 0.05),
    # the order of two actions, an action first / last, and which of an object's actions it was
    Template("act_order_choose", ("action-recognition", "sequencing"), "action", "compare", True, 4, 0.08),
    Template("act_first_verify", ("action-recognition", "superlative"), "action", "verify", True, 3, 0.05),
    Template("act_or_choose", ("action-recognition",), "action", "choose", False, 3, 0.05),
    # whether an action on an object in view was done: a "no" often another verb on an object acted on
    Template("act_exists", ("action-recognition", "exists"), "action", "verify", True, 2, 0.10),
    # ... before / after another: a "no" the same action on the other side only, or another verb that side
    Template("act_exists_time", ("action-recognition", "exists", "sequencing"), "action", "verify", True, 4, 0.06),
)
_TEMPLATE = {t.name: t for t in TEMPLATES}


@dataclass(frozen=True)
class Rendered:
    question: str
    program: str
    local: str
    grounding: dict[str, list[str]]


class VideoQuestions:
    """Every question a video can answer, per template, and their rendering.

    ``candidates(name)`` yields ``(answer, args)``; ``render(name, args)`` writes the question, its
    program, its ``local`` key and its ``sg_grounding``. An answer is computed over the frames the
    grounding names, never more.
    """

    def __init__(self, video: Video, split: str):
        self.video = video
        self.classes = video.classes
        self.split = split
        n = len(video.frame_ids)
        self.all = range(n)
        self.rel: dict[tuple[str, str], list[int]] = defaultdict(list)  # (relation, object) -> frames
        self.verb: dict[tuple[str, str], list[int]] = defaultdict(list)  # (verb, object) -> frames
        self.present: dict[str, list[int]] = defaultdict(list)  # object -> frames it is in
        for i, relations in enumerate(video.relations):
            for obj, kinds in relations.items():
                self.present[obj].append(i)
                for kind in ("attention", "spatial", "contact"):
                    for name in kinds[kind]:
                        self.rel[name, obj].append(i)
                if in_contact(kinds):
                    self.rel["contact", obj].append(i)
                for verb in kinds["verb"]:
                    self.verb[verb, obj].append(i)
        counts = defaultdict(int)
        for span in video.actions:
            counts[span.action] += 1
        self.unique = [s for s in video.actions if counts[s.action] == 1]  # named without ambiguity
        self.performed = set(counts)
        self.ranges = [
            (s, when, r)
            for s in self.unique
            for when, r in (("before", range(0, s.first)), ("after", range(s.last + 1, n)))
            if len(r)
        ]

    # -- facts over a range of frames

    def holds(self, relation: str, obj: str, frames: range) -> bool:
        return any(i in frames for i in self.rel.get((relation, obj), ()))

    def objects_with(self, relation: str, frames: range) -> list[str]:
        return sorted(o for (r, o), idx in self.rel.items() if r == relation and any(i in frames for i in idx))

    def verbed(self, verb: str, frames: range) -> list[str]:
        return sorted(o for (v, o), idx in self.verb.items() if v == verb and any(i in frames for i in idx))

    def first(self, relation: str, obj: str) -> int:
        return self.rel[relation, obj][0]

    def asked(self, relation: str, obj: str) -> bool:
        """Held-out compositions are asked in the test split only."""
        return self.split == "test" or (relation, obj) not in NOVEL_COMPOSITIONS

    def novel(self, answer: str, args: tuple) -> bool:
        """Whether a question asks about a held-out composition: a relation in its arguments (or
        its answer) with an object in its arguments."""
        relations = {a for a in args if isinstance(a, str) and a in REL_FORMS} | {_RELATION_OF.get(answer)}
        objects = {a for a in args if isinstance(a, str) and a in self.classes.object_id}
        return any((r, o) in NOVEL_COMPOSITIONS for r in relations for o in objects)

    # -- grounding pieces

    def frame_ids(self, frames: range) -> list[str]:
        return [self.video.frame_ids[i] for i in frames]

    def object_ids(self, obj: str, frames: range) -> list[str]:
        return [
            f"{self.classes.object_id[obj]}/{self.video.frame_ids[i]}" for i in self.present.get(obj, ()) if i in frames
        ]

    def relation_ids(self, relation: str, frames: range) -> list[str]:
        names = [relation] if relation != "contact" else [r for r in AG_CONTACT if r not in NOT_CONTACT]
        hits = sorted({(i, name) for (name, _), idx in self.rel.items() if name in names for i in idx if i in frames})
        return [f"{RELATION_ID[name]}/{self.video.frame_ids[i]}" for i, name in hits]

    def action_frames(self, span: ActionSpan) -> range:
        return range(span.first, span.last + 1)

    # -- templates: candidates and rendering

    def candidates(self, name: str) -> list[tuple[str, tuple]]:
        return list(getattr(self, f"_c_{name}")())

    def render(self, name: str, args: tuple) -> Rendered:
        return getattr(self, f"_r_{name}")(*args)

    def _c_obj_exists(self):
        for relation in REL_FORMS:
            for obj in self.classes.plausible[relation]:
                if self.asked(relation, obj):
                    yield _yes_no(self.holds(relation, obj, self.all)), (relation, obj)

    def _r_obj_exists(self, relation, obj):
        text = f"Did they {REL_FORMS[relation][0]} {article(obj, self.classes.name[obj])} {self.classes.name[obj]}?"
        program = f"Exists({self.classes.object_id[obj]}, Iterate(video, Filter(frame, {_rid(relation)})))"
        grounding = self._whole(text, {self.classes.name[obj]: self.object_ids(obj, self.all)})
        return Rendered(text, program, f"yes-no-{self.classes.object_id[obj]}", grounding)

    def _c_obj_exists_time(self):
        for span, when, frames in self.ranges:
            for relation in REL_FORMS:
                for obj in self.classes.plausible[relation]:
                    if self.asked(relation, obj):
                        yield _yes_no(self.holds(relation, obj, frames)), (relation, obj, span, when)

    def _r_obj_exists_time(self, relation, obj, span, when):
        frames = self._range(span, when)
        text = f"Did they {REL_FORMS[relation][0]} {article(obj, self.classes.name[obj])} {self.classes.name[obj]} {when} {self.classes.named_action(span.action)}?"
        program = (
            f"Exists({self.classes.object_id[obj]}, Iterate({_iterate(when, span)}, Filter(frame, {_rid(relation)})))"
        )
        grounding = self._temporal(text, span, when, {self.classes.name[obj]: self.object_ids(obj, frames)})
        return Rendered(text, program, f"yes-no-{self.classes.object_id[obj]}", grounding)

    def _pairs(self):
        for relation in REL_FORMS:
            objects = [o for o in self.classes.plausible[relation] if self.asked(relation, o)]
            for i, a in enumerate(objects):
                for b in objects[i + 1 :]:
                    yield relation, a, b, self.holds(relation, a, self.all), self.holds(relation, b, self.all)

    def _c_obj_and(self):
        for relation, a, b, has_a, has_b in self._pairs():
            yield _yes_no(has_a and has_b), (relation, a, b)

    def _r_obj_and(self, relation, a, b):
        text = f"Did they {REL_FORMS[relation][0]} both {article(a, self.classes.name[a])} {self.classes.name[a]} and {article(b, self.classes.name[b])} {self.classes.name[b]}?"
        program = (
            f"And(Exists({self.classes.object_id[a]}, Iterate(video, Filter(frame, {_rid(relation)}))), "
            f"Exists({self.classes.object_id[b]}, Iterate(video, Filter(frame, {_rid(relation)}))))"
        )
        grounding = self._whole(
            text,
            {
                f" {self.classes.name[a]} and": self.object_ids(a, self.all),
                f" {self.classes.name[b]}?": self.object_ids(b, self.all),
            },
        )
        return Rendered(text, program, f"and-{self.classes.object_id[a]}-{self.classes.object_id[b]}", grounding)

    def _c_obj_xor(self):
        for relation, a, b, has_a, has_b in self._pairs():
            yield _yes_no(has_a != has_b), (relation, a, b)

    def _r_obj_xor(self, relation, a, b):
        text = f"Did they {REL_FORMS[relation][0]} {article(a, self.classes.name[a])} {self.classes.name[a]} or {article(b, self.classes.name[b])} {self.classes.name[b]} but not both?"
        program = (
            f"Xor(Exists({self.classes.object_id[a]}, Iterate(video, Filter(frame, {_rid(relation)}))), "
            f"Exists({self.classes.object_id[b]}, Iterate(video, Filter(frame, {_rid(relation)}))))"
        )
        grounding = self._whole(
            text,
            {
                f" {self.classes.name[a]} or": self.object_ids(a, self.all),
                f" {self.classes.name[b]} but": self.object_ids(b, self.all),
            },
        )
        return Rendered(text, program, f"xor-{self.classes.object_id[a]}-{self.classes.object_id[b]}", grounding)

    def _c_obj_what(self):
        for relation in REL_FORMS:
            objects = self.objects_with(relation, self.all)
            if len(objects) == 1 and self.asked(relation, objects[0]):
                yield self.classes.name[objects[0]], (relation,)

    def _r_obj_what(self, relation):
        text = f"What were they {REL_FORMS[relation][1]}?"
        program = f"Query(objects, Iterate(video, Filter(frame, {_rid(relation)})))"
        grounding = self._whole(text, {REL_FORMS[relation][1]: self.relation_ids(relation, self.all)})
        return Rendered(text, program, _rid(relation), grounding)

    def _c_obj_what_time(self):
        for span, when, frames in self.ranges:
            for relation in REL_FORMS:
                objects = self.objects_with(relation, frames)
                if len(objects) == 1 and self.asked(relation, objects[0]):
                    yield self.classes.name[objects[0]], (relation, span, when)

    def _r_obj_what_time(self, relation, span, when):
        frames = self._range(span, when)
        part = REL_FORMS[relation][1]
        text = f"What were they {part} {when} {self.classes.named_action(span.action)}?"
        program = f"Query(objects, Iterate({_iterate(when, span)}, Filter(frame, {_rid(relation)})))"
        grounding = self._temporal(text, span, when, {part: self.relation_ids(relation, frames)})
        return Rendered(text, program, _rid(relation), grounding)

    def _c_obj_choose(self):
        for relation in REL_FORMS:
            has = [
                o
                for o in self.classes.plausible[relation]
                if self.holds(relation, o, self.all) and self.asked(relation, o)
            ]
            hasnt = [o for o in self.classes.plausible[relation] if o not in has and self.asked(relation, o)]
            for a in has:
                for b in hasnt:
                    yield from _both_orders(self.classes.name[a], relation, a, b)

    def _r_obj_choose(self, relation, a, b):
        text = f"Were they {REL_FORMS[relation][1]} the {self.classes.name[a]} or the {self.classes.name[b]}?"
        program = (
            f"Choose(Exists({self.classes.object_id[a]}, Iterate(video, Filter(frame, {_rid(relation)}))), "
            f"{self.classes.object_id[a]}, {self.classes.object_id[b]})"
        )
        grounding = self._choice(text, a, b)
        return Rendered(text, program, f"{self.classes.object_id[a]}-{self.classes.object_id[b]}", grounding)

    def _c_obj_first_choose(self):
        for relation in REL_FORMS:
            objects = [o for o in self.objects_with(relation, self.all) if self.asked(relation, o)]
            for a in objects:
                for b in objects:
                    if a != b and self.first(relation, a) < self.first(relation, b):
                        yield from _both_orders(self.classes.name[a], relation, a, b)

    def _r_obj_first_choose(self, relation, a, b):
        text = (
            f"Which were they {REL_FORMS[relation][1]} first, the {self.classes.name[a]} or the {self.classes.name[b]}?"
        )
        program = f"Choose(First(Iterate(video, Filter(frame, {_rid(relation)}))), {self.classes.object_id[a]}, {self.classes.object_id[b]})"
        grounding = self._choice(text, a, b)
        return Rendered(text, program, f"{self.classes.object_id[a]}-{self.classes.object_id[b]}", grounding)

    def _c_obj_first_verify(self):
        for relation in REL_FORMS:
            objects = self.objects_with(relation, self.all)
            if len(objects) < 2:
                continue
            starts = sorted(self.first(relation, o) for o in objects)
            for obj in objects:
                start = self.first(relation, obj)
                if self.asked(relation, obj) and (start != starts[0] or starts[0] < starts[1]):  # no tie for first
                    yield _yes_no(start == starts[0]), (relation, obj)

    def _r_obj_first_verify(self, relation, obj):
        text = f"Was the {self.classes.name[obj]} the first thing they were {REL_FORMS[relation][1]}?"
        program = f"Equals(First(Iterate(video, Filter(frame, {_rid(relation)}))), {self.classes.object_id[obj]})"
        grounding = self._whole(text, {self.classes.name[obj]: self.object_ids(obj, self.all)})
        return Rendered(text, program, f"yes-no-{self.classes.object_id[obj]}", grounding)

    def _c_obj_first_last(self):
        for relation in REL_FORMS:
            objects = self.objects_with(relation, self.all)
            first, last = (lambda o, r=relation: self.rel[r, o][0]), (lambda o, r=relation: -self.rel[r, o][-1])
            for which, moment in (("first", first), ("last", last)):
                ranked = sorted(objects, key=moment)
                unique = len(ranked) == 1 or (len(ranked) > 1 and moment(ranked[0]) < moment(ranked[1]))
                if unique and self.asked(relation, ranked[0]):
                    yield self.classes.name[ranked[0]], (relation, which)

    def _r_obj_first_last(self, relation, which):
        text = f"What was the {which} thing they were {REL_FORMS[relation][1]}?"
        program = f"Query(objects, {which.title()}(Iterate(video, Filter(frame, {_rid(relation)}))))"
        grounding = self._whole(text, {REL_FORMS[relation][1]: self.relation_ids(relation, self.all)})
        return Rendered(text, program, f"{which}-{_rid(relation)}", grounding)

    def _c_obj_act_what(self):
        for verb in self.classes.world.verbs:
            objects = self.verbed(verb, self.all)
            if len(objects) == 1:
                yield self.classes.name[objects[0]], (verb,)

    def _r_obj_act_what(self, verb):
        text = f"What did they {self.classes.world.verb_forms[verb][0]}?"
        program = f"Query(objects, Iterate(video, Filter(frame, {self.classes.verb_id[verb]})))"
        grounding = self._whole(text, {self.classes.world.verb_forms[verb][0]: self._verb_ids(verb, self.all)})
        return Rendered(text, program, self.classes.verb_id[verb], grounding)

    def _c_obj_act_choose(self):
        for verb in self.classes.world.verbs:
            done = self.verbed(verb, self.all)
            others = [o for o in self.classes.world.verb_objects[verb] if o not in done]
            for a in done:
                for b in others:
                    yield from _both_orders(self.classes.name[a], verb, a, b)

    def _r_obj_act_choose(self, verb, a, b):
        text = f"Did they {self.classes.world.verb_forms[verb][0]} the {self.classes.name[a]} or the {self.classes.name[b]}?"
        program = (
            f"Choose(Exists({self.classes.object_id[a]}, Iterate(video, Filter(frame, {self.classes.verb_id[verb]}))), "
            f"{self.classes.object_id[a]}, {self.classes.object_id[b]})"
        )
        grounding = self._choice(text, a, b)
        return Rendered(
            text,
            program,
            f"{self.classes.verb_id[verb]}-{self.classes.object_id[a]}-{self.classes.object_id[b]}",
            grounding,
        )

    def _c_obj_act_time(self):
        for span, when, frames in self.ranges:
            for verb in self.classes.world.verbs:
                objects = self.verbed(verb, frames)
                if len(objects) == 1:
                    yield self.classes.name[objects[0]], (verb, span, when)

    def _r_obj_act_time(self, verb, span, when):
        frames = self._range(span, when)
        text = (
            f"What did they {self.classes.world.verb_forms[verb][0]} {when} {self.classes.named_action(span.action)}?"
        )
        program = f"Query(objects, Iterate({_iterate(when, span)}, Filter(frame, {self.classes.verb_id[verb]})))"
        grounding = self._temporal(
            text, span, when, {self.classes.world.verb_forms[verb][0]: self._verb_ids(verb, frames)}
        )
        return Rendered(text, program, self.classes.verb_id[verb], grounding)

    def _c_act_what_time(self):
        actions = self.video.actions
        for span in self.unique:
            i = actions.index(span)
            if i + 1 < len(actions):
                yield self.classes.action_phrase(actions[i + 1].action), (span, "after")
            if i > 0:
                yield self.classes.action_phrase(actions[i - 1].action), (span, "before")

    def _r_act_what_time(self, span, when):
        text = f"What did they do {'right ' if when == 'after' else 'just '}{when} {self.classes.named_action(span.action)}?"
        program = f"Query(actions, {'First' if when == 'after' else 'Last'}(Iterate({_iterate(when, span)}, actions)))"
        # the neighbouring action is found among the frames on that side of the named one
        grounding = self._temporal(text, span, when, {})
        return Rendered(text, program, self.classes.action_id[span.action], grounding)

    def _c_act_first_last(self):
        actions = self.video.actions
        if len(actions) >= 2:
            yield self.classes.action_phrase(actions[0].action), ("first",)
            yield self.classes.action_phrase(actions[-1].action), ("last",)

    def _r_act_first_last(self, which):
        text = f"What did they do {which}?"
        program = f"Query(actions, {which.title()}(Iterate(video, actions)))"
        return Rendered(text, program, which, self._whole(text, {}))

    def _c_act_order_choose(self):
        for a in self.unique:
            for b in self.unique:
                if a.action != b.action and (a.last < b.first or b.last < a.first):
                    yield ("Before" if a.last < b.first else "After"), (a, b)

    def _r_act_order_choose(self, a, b):
        done = f"{self.classes.world.verb_forms[a.action.verb][0]} the {self.classes.name[a.action.obj]}"
        text = f"Did they {done} before or after {self.classes.named_action(b.action)}?"
        program = f"Compare(Before({a.vertex_id}, {b.vertex_id}), before, after)"
        grounding = self._whole(text, {done: [a.vertex_id], self.classes.named_action(b.action): [b.vertex_id]})
        return Rendered(
            text, program, f"{self.classes.action_id[a.action]}-{self.classes.action_id[b.action]}", grounding
        )

    def _c_act_first_verify(self):
        actions = self.video.actions
        if len(actions) >= 2:
            for span in self.unique:
                yield _yes_no(span is actions[0]), (span, "first")
                yield _yes_no(span is actions[-1]), (span, "last")

    def _r_act_first_verify(self, span, which):
        text = f"Were they {self.classes.named_action(span.action)} {which}?"
        program = f"Equals({which.title()}(Iterate(video, actions)), {span.vertex_id})"
        return Rendered(text, program, f"{which}-{self.classes.action_id[span.action]}", self._whole(text, {}))

    def _c_act_or_choose(self):
        for span in self.unique:
            obj = span.action.obj
            for verb in self.classes.world.object_verbs[obj]:
                if self.classes.world.action(verb, obj) not in self.performed:
                    answer = f"{self.classes.world.verb_forms[span.action.verb][1]} the {self.classes.name[obj]}"
                    yield answer, (obj, span.action.verb, verb, span)
                    yield answer, (obj, verb, span.action.verb, span)

    def _r_act_or_choose(self, obj, first, second, span):
        text = f"Did they {self.classes.world.verb_forms[first][0]} the {self.classes.name[obj]} or {self.classes.world.it_phrase(second)}?"
        program = (
            f"Choose(Exists({span.vertex_id}, video), {self.classes.verb_id[first]}, {self.classes.verb_id[second]})"
        )
        grounding = self._whole(text, {f"the {self.classes.name[obj]}": self.object_ids(obj, self.all)})
        return Rendered(
            text,
            program,
            f"{self.classes.object_id[obj]}-{self.classes.verb_id[first]}-{self.classes.verb_id[second]}",
            grounding,
        )

    def _c_act_exists(self):
        for obj in sorted(self.present):
            for verb in self.classes.world.object_verbs.get(obj, ()):
                if verb not in self.classes.relation_verbs:
                    yield _yes_no(self.classes.world.action(verb, obj) in self.performed), (verb, obj)

    def _r_act_exists(self, verb, obj):
        action = self.classes.action_id[self.classes.world.action(verb, obj)]
        text = f"Did they {self.classes.world.verb_forms[verb][0]} the {self.classes.name[obj]}?"
        program = f"Exists({action}, Iterate(video, actions))"
        grounding = self._whole(text, {f"the {self.classes.name[obj]}": self.object_ids(obj, self.all)})
        return Rendered(text, program, f"yes-no-{action}", grounding)

    def _c_act_exists_time(self):
        # a "no" is an action done on the other side only, or another verb on an object acted on this side
        for span, when, frames in self.ranges:
            acted = {s.action.obj for s in self.video.actions if s.first in frames}
            for obj in sorted({s.action.obj for s in self.video.actions}):
                for verb in self.classes.world.object_verbs.get(obj, ()):
                    action = self.classes.world.action(verb, obj)
                    if verb in self.classes.relation_verbs or action == span.action:
                        continue
                    runs = [self.action_frames(s) for s in self.video.actions if s.action == action]
                    inside = any(r.start >= frames.start and r.stop <= frames.stop for r in runs)
                    apart = not any(r.start < frames.stop and frames.start < r.stop for r in runs)
                    if inside or (apart and (runs or obj in acted)):  # partly on each side: neither answer
                        yield _yes_no(inside), (verb, obj, span, when)

    def _r_act_exists_time(self, verb, obj, span, when):
        frames = self._range(span, when)
        action = self.classes.action_id[self.classes.world.action(verb, obj)]
        text = f"Did they {self.classes.world.verb_forms[verb][0]} the {self.classes.name[obj]} {when} {self.classes.named_action(span.action)}?"
        program = f"Exists({action}, Iterate({_iterate(when, span)}, actions))"
        grounding = self._temporal(text, span, when, {f"the {self.classes.name[obj]}": self.object_ids(obj, frames)})
        return Rendered(text, program, f"yes-no-{action}", grounding)

    def _durations(self):
        # an action still going when the video ends has no visible end: its length is not asked
        ended = [s for s in self.unique if s.last + 1 < len(self.video.frame_ids)]
        for a in ended:
            for b in ended:
                if a is not b and a.length >= MIN_LONGER * b.length:
                    yield a, b

    def _c_act_longer_choose(self):
        for longer, shorter in self._durations():
            yield self.classes.action_phrase(longer.action), (longer, shorter)
            yield self.classes.action_phrase(longer.action), (shorter, longer)

    def _r_act_longer_choose(self, a, b):
        text = f"Were they {self.classes.named_action(a.action)} or {self.classes.named_action(b.action)} for longer?"
        program = f"Choose(Longer(Length({a.vertex_id}), Length({b.vertex_id})), {a.vertex_id}, {b.vertex_id})"
        grounding = self._whole(
            text,
            {self.classes.named_action(a.action): [a.vertex_id], self.classes.named_action(b.action): [b.vertex_id]},
        )
        return Rendered(
            text, program, f"{self.classes.action_id[a.action]}-{self.classes.action_id[b.action]}", grounding
        )

    def _c_act_longer_verify(self):
        for longer, shorter in self._durations():
            yield "Yes", (longer, shorter)
            yield "No", (shorter, longer)

    def _r_act_longer_verify(self, a, b):
        text = f"Were they {self.classes.named_action(a.action)} for longer than they were {self.classes.named_action(b.action)}?"
        program = f"Longer(Length({a.vertex_id}), Length({b.vertex_id}))"
        grounding = self._whole(
            text,
            {self.classes.named_action(a.action): [a.vertex_id], self.classes.named_action(b.action): [b.vertex_id]},
        )
        return Rendered(
            text, program, f"{self.classes.action_id[a.action]}-{self.classes.action_id[b.action]}", grounding
        )

    def _c_rel_what_time(self):
        contacts = [r for r in REL_FORMS if r in AG_CONTACT]
        for span, when, frames in self.ranges:
            for obj in sorted(self.present):
                held = [r for r in contacts if self.holds(r, obj, frames)]
                if len(held) == 1 and self.asked(held[0], obj):
                    yield REL_FORMS[held[0]][1], (obj, span, when)

    def _r_rel_what_time(self, obj, span, when):
        frames = self._range(span, when)
        text = f"What were they doing to the {self.classes.name[obj]} {when} {self.classes.named_action(span.action)}?"
        program = f"Query(relations, Iterate({_iterate(when, span)}, Filter(frame, {self.classes.object_id[obj]})))"
        grounding = self._temporal(text, span, when, {f"the {self.classes.name[obj]}": self.object_ids(obj, frames)})
        return Rendered(text, program, self.classes.object_id[obj], grounding)

    def _c_rel_while_verify(self):
        for span in self.unique:
            frames = self.action_frames(span)
            for obj in sorted({o for i in frames for o in self.video.relations[i]}):
                for relation in REL_FORMS:
                    if obj in self.classes.plausible[relation] and self.asked(relation, obj):
                        yield _yes_no(self.holds(relation, obj, frames)), (relation, obj, span)

    def _r_rel_while_verify(self, relation, obj, span):
        frames = self.action_frames(span)
        text = f"Were they {REL_FORMS[relation][1]} the {self.classes.name[obj]} while {self.classes.named_action(span.action)}?"
        program = f"Exists({self.classes.object_id[obj]}, Iterate({span.vertex_id}, Filter(frame, {_rid(relation)})))"
        grounding = {
            **_span(text, REL_FORMS[relation][1], self.relation_ids(relation, frames)),
            **_span(text, f"the {self.classes.name[obj]}", self.object_ids(obj, frames)),
            **_span(text, self.classes.named_action(span.action), [span.vertex_id]),
        }
        return Rendered(text, program, f"{_rid(relation)}-{self.classes.object_id[obj]}", grounding)

    # -- helpers for temporal questions

    def _range(self, span: ActionSpan, when: str) -> range:
        return range(0, span.first) if when == "before" else range(span.last + 1, len(self.video.frame_ids))

    def _verb_ids(self, verb: str, frames: range) -> list[str]:
        hits = sorted({i for (v, _), idx in self.verb.items() if v == verb for i in idx if i in frames})
        return [f"{self.classes.verb_id[verb]}/{self.video.frame_ids[i]}" for i in hits]

    def _whole(self, text: str, named: dict[str, list[str]]) -> dict[str, list[str]]:
        """Grounding of a question about the whole video ("X-X") and what it names."""
        grounding: dict[str, list[str]] = {"X-X": []}
        for fragment, ids in named.items():
            grounding.update(_span(text, fragment, ids))
        return grounding

    def _choice(self, text: str, a: str, b: str) -> dict[str, list[str]]:
        """Grounding of "... the A or the B?": the whole video, and the two objects' entries."""
        return self._whole(
            text,
            {
                f"the {self.classes.name[a]} or": self.object_ids(a, self.all),
                f"the {self.classes.name[b]}?": self.object_ids(b, self.all),
            },
        )

    def _temporal(self, text: str, span: ActionSpan, when: str, named: dict[str, list[str]]) -> dict[str, list[str]]:
        """Grounding of a question about the frames before / after an action: the action's vertex,
        the frames on that side of it, and what the question names within them."""
        grounding = {
            **_span(text, when, self.frame_ids(self._range(span, when))),
            **_span(text, self.classes.named_action(span.action), [span.vertex_id]),
        }
        for fragment, ids in named.items():
            grounding.update(_span(text, fragment, ids))
        return grounding


def _both_orders(answer: str, key: str, a: Any, b: Any) -> Iterator[tuple[str, tuple]]:
    """A two-option question asked both ways round: "the A or the B" and "the B or the A"."""
    yield answer, (key, a, b)
    yield answer, (key, b, a)


def _yes_no(value: bool) -> str:
    return "Yes" if value else "No"


def _rid(relation: str) -> str:
    return RELATION_ID.get(relation, relation)  # "contact" has no class of its own


def _iterate(when: str, span: ActionSpan) -> str:
    return (
        f"IterateUntil(forward, video, {span.vertex_id})"
        if when == "before"
        else f"IterateAfter(forward, video, {span.vertex_id})"
    )


def _span(text: str, fragment: str, ids: list[str]) -> dict[str, list[str]]:
    """``{"start-end": ids}`` for the first occurrence of ``fragment`` in ``text`` (character offsets)."""
    start = text.index(fragment)
    return {f"{start}-{start + len(fragment)}": ids}


def check_boost(boost: Mapping[str, float]) -> None:
    """Refuses a boost (``sample.train_template_boost``) naming no template or with a factor not
    above 0."""
    for name, factor in boost.items():
        if name not in _TEMPLATE:
            raise ParamsError(
                f"sample.train_template_boost: no AGQA template {name!r}; the templates: {', '.join(_TEMPLATE)}"
            )
        if factor <= 0:
            raise ParamsError(f"sample.train_template_boost.{name} must be above 0, got {factor}")


def allocate(
    quota: int, capacity: dict[str, int], rng: random.Random, boost: Mapping[str, float] | None = None
) -> dict[str, int]:
    """Questions per template: shares by weight (times its ``boost`` factor), each capped by what
    the video offers, the rest going to the templates that still have candidates. Each template's
    turn starts at a random offset, so that a video with a small quota still draws any template, in
    proportion to its weight over many videos."""
    boost = boost or {}
    weight = {name: _TEMPLATE[name].weight * boost.get(name, 1.0) for name in capacity}
    counts = dict.fromkeys(capacity, 0)
    heap = [(rng.random() / weight[name], i, name) for i, name in enumerate(capacity) if capacity[name] > 0]
    heapq.heapify(heap)
    for _ in range(quota):
        if not heap:
            break
        priority, i, name = heapq.heappop(heap)
        counts[name] += 1
        if counts[name] < capacity[name]:
            heapq.heappush(heap, (priority + 1 / weight[name], i, name))
    return counts


BINARY_ANSWERS = (("Yes", "No"), ("Before", "After"))


def _binary_pair(candidates: list[tuple[str, tuple]]) -> tuple[str, str]:
    """The two answers of a binary template's candidates: yes / no, or before / after."""
    answers = {answer for answer, _ in candidates}
    return next((pair for pair in BINARY_ANSWERS if answers & set(pair)), BINARY_ANSWERS[0])


def pick(candidates: list[tuple[str, tuple]], count: int, binary: bool, rng: random.Random) -> list[tuple[str, tuple]]:
    """``count`` candidates: the two answers in halves for binary templates, open answers spread
    evenly."""
    by_answer: dict[str, list[tuple[str, tuple]]] = defaultdict(list)
    for candidate in candidates:
        by_answer[candidate[0]].append(candidate)
    if binary:
        first, second = (by_answer.get(a, []) for a in _binary_pair(candidates))
        n_first = count // 2 + (count % 2 if rng.random() < 0.5 else 0)
        return rng.sample(first, n_first) + rng.sample(second, count - n_first)
    groups = [rng.sample(group, len(group)) for _, group in sorted(by_answer.items())]
    rng.shuffle(groups)
    chosen: list[tuple[str, tuple]] = []
    depth = 0
    while len(chosen) < count:
        chosen += [g[depth] for g in groups if depth < len(g)][: count - len(chosen)]
        depth += 1
    return chosen


def capacity_of(candidates: list[tuple[str, tuple]], binary: bool) -> int:
    if not binary:
        return len(candidates)
    answer_first = _binary_pair(candidates)[0]
    first = sum(answer == answer_first for answer, _ in candidates)
    return 2 * min(first, len(candidates) - first)


def video_questions(
    video: Video, split: str, quota: int, rng: random.Random, boost: Mapping[str, float] | None = None
) -> list[dict] | None:
    """``quota`` question records about ``video`` (without ids), or ``None`` when it offers fewer;
    ``boost``: factors on templates' shares (:func:`allocate`)."""
    maker = VideoQuestions(video, split)
    pools = {t.name: maker.candidates(t.name) for t in TEMPLATES}
    capacity = {t.name: capacity_of(pools[t.name], t.binary) for t in TEMPLATES}
    if sum(capacity.values()) < quota:
        return None
    records = []
    for name, count in allocate(quota, capacity, rng, boost).items():
        template = _TEMPLATE[name]
        for answer, args in pick(pools[name], count, template.binary, rng):
            rendered = maker.render(name, args)
            records.append(
                {
                    "question": rendered.question,
                    "answer": answer,
                    "video_id": video.video_id,
                    "global": list(template.reasoning),
                    "local": rendered.local,
                    "ans_type": "binary" if template.binary else "open",
                    "steps": template.steps,
                    "semantic": template.semantic,
                    "structural": template.structural,
                    "novel_comp": int(split == "test" and maker.novel(answer, args)),
                    "more_steps": 0,
                    "sg_grounding": rendered.grounding,
                    "program": rendered.program,
                }
            )
    return records


# ---------------------------------------------------------------------------------------------
# Writing


class PickledDictWriter:
    """Writes a pickle of one dict item by item, so that the dict is never held whole.

    The stream is what ``pickle.dump`` of the dict writes at protocol 2, in pieces: PROTO 2,
    EMPTY_DICT, then per item the key, the value and SETITEM, then STOP. Each value is pickled on
    its own; protocol 2 names memo slots explicitly (BINPUT n), so a value's slots simply reuse
    those of earlier values, which no later value refers to. Any unpickler reads the result.
    """

    def __init__(self, handle: IO[bytes]):
        self.handle = handle
        handle.write(pickle.PROTO + bytes([2]) + pickle.EMPTY_DICT)

    def add(self, key: str, value: Any) -> None:
        self.handle.write(pickle.dumps(key, protocol=2)[2:-1])  # without PROTO 2 and STOP
        self.handle.write(dumps_linked(value)[2:-1])
        self.handle.write(pickle.SETITEM)

    def close(self) -> None:
        self.handle.write(pickle.STOP)


_PICKLE_STACK_BYTES = 512 * 1024 * 1024


def dumps_linked(value: Any) -> bytes:
    """``pickle.dumps(value, protocol=2)`` for values linked along long chains (``prev`` / ``next``).

    The pickler recurses once per nested container, so a video's linked vertices nest thousands
    deep: it runs in a thread with a large stack and a recursion limit to match.
    """
    result: list[bytes] = []
    failure: list[BaseException] = []

    def run() -> None:
        try:
            result.append(pickle.dumps(value, protocol=2))
        except BaseException as err:  # handed to the caller's thread
            failure.append(err)

    old_stack, old_limit = threading.stack_size(_PICKLE_STACK_BYTES), sys.getrecursionlimit()
    sys.setrecursionlimit(max(old_limit, 200_000))
    try:
        thread = threading.Thread(target=run, name="pickle-linked")
        thread.start()
        thread.join()
    finally:
        threading.stack_size(old_stack)
        sys.setrecursionlimit(old_limit)
    if failure:
        raise failure[0]
    return result[0]


class JsonObjectWriter:
    """Writes one JSON object member by member (what ``json.dump`` of the dict would write)."""

    def __init__(self, handle: IO[str]):
        self.handle = handle
        self.members = 0
        handle.write("{")

    def add(self, key: str, value: Any) -> None:
        self.handle.write((", " if self.members else "") + json.dumps(key) + ": " + json.dumps(value))
        self.members += 1

    def close(self) -> None:
        self.handle.write("}")


def split_videos(split: str, questions: int) -> int:
    """Videos for ``questions`` questions at AGQA 2.0's questions per video."""
    if split not in AGQA_SIZES:
        raise ValueError(f"AGQA has the splits {', '.join(AGQA_SIZES)}, not {split!r}")
    if questions <= 0:
        return 0
    total_questions, total_videos = AGQA_SIZES[split]
    return max(1, round(questions * total_videos / total_questions))


def questioned_videos(
    split: str,
    questions: int,
    seed: int,
    video_ids: random.Random,
    taken: set[str],
    questions_per_video: int | None = None,
    stream: str = "",
    short_share: float = 0.0,
    worlds: Sequence[Classes] = (HOUSEHOLD_CLASSES,),
    boost: Mapping[str, float] | None = None,
) -> Iterator[tuple[Video, list[dict], random.Random]]:
    """(video, question records, the video's random stream, for what is drawn after) per video of
    one split, in order: AGQA 2.0's questions per video, or ``questions_per_video``; a
    ``short_share`` of the videos short (:func:`make_video`); the videos' worlds ``worlds`` in
    turn; ``boost``: factors on templates' shares (:func:`allocate`).

    Each video has its own random stream (seeded by ``seed``, ``stream``, the split and its index),
    so a video's content does not depend on the ones before it.
    """
    videos = split_videos(split, questions) if questions_per_video is None else -(-questions // questions_per_video)
    for index in range(videos):
        quota = questions // videos + (1 if index < questions % videos else 0)
        rng = random.Random(f"{seed}/{stream}{split}/{index}")
        video_id = new_video_id(video_ids, taken)
        short = rng.random() < short_share
        while True:  # a scene too plain for its quota is drawn again
            video = make_video(video_id, rng, short, worlds[index % len(worlds)])
            records = video_questions(video, split, quota, rng, boost)
            if records is not None:
                break
        yield video, records, rng


NOVEL_PHRASING = "novel_phrasing"  # the test questions again, in held-out wordings


def write_split(
    out: Path,
    split: str,
    questions: int,
    seed: int,
    video_ids: random.Random,
    taken: set[str],
    questions_per_video: int | None = None,
    reworded: bool = False,
    novel_phrasing: bool = False,
    boost: Mapping[str, float] | None = None,
) -> int:
    """Writes one split's question file and scene-graph pickle under ``out``; returns the questions.
    ``reworded``: each question in trained wordings drawn at random (:mod:`dygenc.sample.phrasing`)
    instead of its template's own; ``novel_phrasing``: also the split ``novel_phrasing``, the same
    questions about the same videos in held-out wordings (ids ``novel_phrasing`` + the question's
    number). Both draw from their own random streams, so the records are the same either way, but
    for the question text (``sg_grounding``'s character spans refer to the template's text).
    ``boost``: factors on templates' shares (:func:`allocate`)."""
    (out / "AGQA_balanced").mkdir(exist_ok=True)
    (out / "AGQA_scene_graphs").mkdir(exist_ok=True)
    names = [split, NOVEL_PHRASING] if novel_phrasing else [split]
    shuffle = random.Random(f"{seed}/{split}/order")
    written = 0
    with contextlib.ExitStack() as files:
        qa = {
            n: JsonObjectWriter(
                files.enter_context(open(out / "AGQA_balanced" / f"{n}_balanced.txt", "w", encoding="utf-8"))
            )
            for n in names
        }
        graphs = {
            n: PickledDictWriter(files.enter_context(open(out / "AGQA_scene_graphs" / f"AGQA_{n}_stsgs.pkl", "wb")))
            for n in names
        }
        chunk: list[dict] = []

        def flush() -> None:
            nonlocal written
            shuffle.shuffle(chunk)
            for record in chunk:
                text = record["question"]
                if reworded:
                    record = {**record, "question": reword(text, random.Random(f"{seed}/{split}/wording/{written}"))}
                qa[split].add(f"{split}{written:07d}", record)
                if novel_phrasing:
                    held_out = reword(text, random.Random(f"{seed}/{NOVEL_PHRASING}/{written}"), held_out=True)
                    qa[NOVEL_PHRASING].add(f"{NOVEL_PHRASING}{written:07d}", {**record, "question": held_out})
                written += 1
            chunk.clear()

        videos = questioned_videos(split, questions, seed, video_ids, taken, questions_per_video, boost=boost)
        for index, (video, records, rng) in enumerate(videos):
            graph = scene_graph(video, split, rng)
            for name in names:
                graphs[name].add(video.video_id, graph)
            chunk += records
            if (index + 1) % CHUNK_VIDEOS == 0:
                flush()
        flush()
        for name in names:
            qa[name].close()
            graphs[name].close()
    return written


def write_agqa_sample(
    out: str | Path,
    seed: int,
    split_sizes: dict[str, int],
    questions_per_video: int | None = None,
    taken: set[str] | None = None,
    reworded: bool = False,
    novel_phrasing: bool = False,
    boosts: Mapping[str, Mapping[str, float]] | None = None,
) -> dict[str, int]:
    """Writes an AGQA 2.0-format dataset into ``out`` (replaced atomically): ``split_sizes`` maps
    ``train`` / ``test`` to their number of questions, asked at AGQA 2.0's questions per video or
    ``questions_per_video``. ``taken``: video ids already used (by another dataset of the same
    sample), never drawn again. ``reworded``: questions in trained wordings, not only their
    templates' own; ``novel_phrasing``: the test split again in held-out wordings
    (:func:`write_split`); ``boosts``: per split, factors on templates' shares (:func:`allocate`;
    ``dygenc sample`` boosts the train split alone, so that a test split keeps AGQA's mix). Returns
    the questions written per split."""
    boosts = {} if boosts is None else boosts
    for split in split_sizes:
        split_videos(split, 0)  # an unknown split fails before anything is written
    video_ids = random.Random(f"{seed}/video-ids")
    taken = set() if taken is None else taken
    with atomic_dir(out) as tmp:
        (tmp / "ENG.txt").write_text(json.dumps(HOUSEHOLD_CLASSES.english(), indent=0), encoding="utf-8")
        return {
            split: write_split(
                tmp,
                split,
                n,
                seed,
                video_ids,
                taken,
                questions_per_video,
                reworded,
                novel_phrasing and split == "test",
                boosts.get(split),
            )
            for split, n in split_sizes.items()
        }
