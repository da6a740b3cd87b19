"""AGQA's question families over episodes in the robot's own format, labelled as the STAR-format
sample labels its graphs.

The videos and questions are the AGQA-format sample's (:mod:`dygenc.sample.agqa`): the same
household world, templates, balancing and trained wordings. What differs is how the scenes are
written, as a robot's perception writes them and :mod:`dygenc.data.episodes` reads them:

- each frame is a graph of the person and the objects in view, with the world's own labels
  (``cup/glass/bottle``, ``sofa/couch``), never AGQA's short names;
- an edge person -> object per relation that holds, in STAR's class names (``in_front_of``,
  ``looking_at``, ``holding``) and the verb acted (``take``); no negative relation
  (``not_looking_at``, ``not_contacting``) is written, as perception writes none;
- an edge object -> object for a thing resting on its station's fixture (``on``, ``above`` ...),
  while nobody holds it;
- a question is asked over the whole episode, as a robot asks, not over the frames AGQA's
  ``sg_grounding`` names (each answer is computed over the frames its question's words name), and
  an answer names objects by the episode's labels (*"taking a cup/glass/bottle"*).

A share of the training episodes is written as a terse perception writes a scene
(:func:`contacts_and_actions`): the person's contact relations and actions alone, without where the
person is, what they look at and what rests on what; those episodes ask no question about relations.

A share of the episodes is written as a perception model words a scene (:func:`perceived_wording`):
objects by their short names, some with an attribute (*blue cup*, *box with a lid*, the world's
``ATTRIBUTES``), relations in plain words (*in front of*, *next to*, *on top of*) and actions as
verb phrases with their particle (*put down*, *turn on*); answers name the episode's own labels
(*"taking a blue cup"*). The questions keep their words (*the cup*), as a person asks.

Written into the output folder (replaced atomically): ``{split}.jsonl`` for ``train`` and
``test``, one episode per line, each question with its ``type`` (binary / open) and AGQA's
``categories``. Each video draws from its own random stream.
"""

from __future__ import annotations

import json
import random
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from dygenc.data.agqa import parse_question
from dygenc.io import atomic_dir
from dygenc.sample.agqa import (
    AG_SPATIAL,
    ATTENTION,
    HOUSEHOLD_CLASSES,
    NOT_CONTACT,
    Classes,
    Video,
    in_contact,
    questioned_videos,
    short_name,
)
from dygenc.sample.phrasing import reword
from dygenc.sample.world import ATTRIBUTES, SUPPORT, World

SPLITS = ("train", "test")
WRITTEN_ATTENTION = ("looking_at",)  # the attention relations written; the others are absences
# AGQA's short names of the objects whose labels are longer ("cup" -> "cup/glass/bottle")
_LABEL_OF = {short: label for label, short in HOUSEHOLD_CLASSES.name.items() if short != label}
# perception's words for the relations the episodes hold (the others lose their "_"): never a
# verb's base form, which would read as an action
PERCEIVED_RELATIONS = {
    "on_the_side_of": ("next to", "beside"),
    "beneath": ("below", "underneath"),
    "on": ("on", "on top of"),
    "have_it_on_the_back": ("carrying on the back",),
}
ATTRIBUTE_SHARE = 0.6  # of a perceived episode's objects, those named with an attribute
# where the person is and what they look at, in STAR's names and perception's words (what rests on
# what is an object's edge, never the person's)
SCENE_RELATIONS = frozenset(
    name
    for relation in (*ATTENTION, *AG_SPATIAL)
    for name in (relation, relation.replace("_", " "), *PERCEIVED_RELATIONS.get(relation, ()))
)
RELATION_FAMILIES = frozenset({"obj-rel", "rel-act"})  # AGQA's reasoning categories that ask about relations


@dataclass(frozen=True)
class Wording:
    """How an episode words its graphs: object -> node label, relation or verb -> edge label, and
    AGQA's short name -> the label an answer names it by."""

    objects: dict[str, str]
    edges: dict[str, str]
    answers: dict[str, str]

    def edge(self, name: str) -> str:
        return self.edges.get(name, name)

    @cached_property
    def _short_names(self) -> re.Pattern:
        return re.compile(r"\b(" + "|".join(sorted(map(re.escape, self.answers), key=len, reverse=True)) + r")\b")

    def answer(self, text: str) -> str:
        """An answer with every object named by the episode's label: "taking a cup" -> "taking a
        cup/glass/bottle" (the world's labels), "taking a blue cup" (a perceived episode's)."""
        return self._short_names.sub(lambda m: self.answers[m.group(1)], text) if self.answers else text


WORLD_WORDING = Wording({}, {}, _LABEL_OF)


def perceived_wording(video: Video, rng: random.Random) -> Wording:
    """A wording as perception writes a scene, drawn once per episode: each object by its short
    name, with an attribute for an ``ATTRIBUTE_SHARE`` of those that have some; each relation in
    one of its plain wordings; each verb in its base form with its particle."""
    objects = {}
    for obj in sorted({obj for relations in video.relations for obj in relations}):
        name = short_name(obj)
        if obj in ATTRIBUTES and rng.random() < ATTRIBUTE_SHARE:
            attribute = rng.choice(ATTRIBUTES[obj])
            name = f"{name} {attribute}" if attribute.startswith("with ") else f"{attribute} {name}"
        objects[obj] = name
    edges = {verb: forms[0] for verb, forms in video.classes.world.verb_forms.items()}
    relations = {
        name for relations in video.relations for kinds in relations.values() for k in kinds.values() for name in k
    }
    for relation in sorted(relations | set(SUPPORT)):
        if relation not in edges:
            edges[relation] = rng.choice(PERCEIVED_RELATIONS.get(relation, (relation.replace("_", " "),)))
    return Wording(objects, edges, {short_name(obj): label for obj, label in objects.items()})


def frames(video: Video, support: dict[str, tuple[str, str]], wording: Wording) -> list[dict]:
    """The episode's frames in ``wording``: ``support`` maps a portable thing to (relation, the fixture it rests on)."""
    out = []
    for frame_id, secs, relations in zip(video.frame_ids, video.secs, video.relations):
        ids = {"person": "p"} | {obj: f"o{i}" for i, obj in enumerate(relations, 1)}
        edges = []
        for obj, kinds in relations.items():
            names = [
                *kinds["spatial"],
                *(name for name in kinds["attention"] if name in WRITTEN_ATTENTION),
                *(name for name in kinds["contact"] if name not in NOT_CONTACT),
                *kinds["verb"],
            ]
            edges += [{"source": "p", "target": ids[obj], "label": wording.edge(name)} for name in names]
        for item, (relation, base) in support.items():
            if item in relations and base in relations and not in_contact(relations[item]):
                edges.append({"source": ids[item], "target": ids[base], "label": wording.edge(relation)})
        out.append(
            {
                "frame_id": frame_id,
                "t": secs,
                "nodes": [{"id": i, "label": wording.objects.get(obj, obj)} for obj, i in ids.items()],
                "edges": edges,
            }
        )
    return out


def person_id(frame: dict) -> str:
    """The id of a written frame's node labelled *person*."""
    return next(node["id"] for node in frame["nodes"] if node["label"] == "person")


def contacts_and_actions(frame: dict) -> dict:
    """A written frame as a terse perception writes it: the person's contact relations and actions
    alone (*holding*, *take*), the objects left without an edge dropped; its time and the person kept."""
    person = person_id(frame)
    edges = [e for e in frame["edges"] if e["source"] == person and e["label"] not in SCENE_RELATIONS]
    kept = {person} | {e["target"] for e in edges}
    return {**frame, "nodes": [n for n in frame["nodes"] if n["id"] in kept], "edges": edges}


def about_relations(categories: Mapping[str, Sequence[str]]) -> bool:
    """Whether a question's reasoning categories ask about a relation (*what were they looking at*)."""
    return bool(RELATION_FAMILIES & set(categories.get("global", ())))


def question_item(question_id: str, record: dict, wording: random.Random, labels: Wording) -> dict:
    """One ``qa`` item from an AGQA question record: in trained wordings, its answer naming the
    episode's ``labels``, its categories as the AGQA reader makes them."""
    question, _, _ = parse_question(question_id, record, f"episode question {question_id}")
    return {
        "question_id": question_id,
        "question": reword(record["question"], wording),
        "answer": labels.answer(record["answer"]),
        "type": record["ans_type"],
        "categories": question.categories,
    }


def episodes(
    split: str,
    questions: int,
    per_video: int,
    seed: int,
    taken: set[str],
    short_share: float,
    perceived_share: float,
    worlds: Sequence[Classes],
    boost: Mapping[str, float] | None = None,
    sparse_share: float = 0.0,
):
    """The split's episode records, one per video of ``per_video`` questions (the last ones fewer),
    a ``short_share`` of them short (:func:`dygenc.sample.agqa.make_video`), a ``perceived_share``
    worded as perception words them (:func:`perceived_wording`, drawn from a stream of its own),
    a ``sparse_share`` written with contacts and actions alone (:func:`contacts_and_actions`, a
    stream of its own), their questions about relations left out (an episode left without a
    question is not written), the videos drawn from ``worlds`` in turn; ``boost``: factors on AGQA
    templates' shares (:func:`dygenc.sample.agqa.allocate`)."""
    video_ids = random.Random(f"{seed}/episodes/{split}/video-ids")
    written = 0
    videos = questioned_videos(
        split, questions, seed, video_ids, taken, per_video, "episodes/", short_share, worlds, boost
    )
    for index, (video, records, rng) in enumerate(videos):
        support = {item: (rng.choice(SUPPORT), station[0]) for station in video.stations for item in station[1:]}
        perception = random.Random(f"{seed}/episodes/{split}/perceived/{index}")
        perceived = perception.random() < perceived_share
        labels = perceived_wording(video, perception) if perceived else WORLD_WORDING
        sparse = random.Random(f"{seed}/episodes/{split}/sparse/{index}").random() < sparse_share
        qa = []
        for record in records:  # numbered before any is left out: the other episodes keep their ids
            wording = random.Random(f"{seed}/episodes/{split}/wording/{written}")
            qa.append(question_item(f"episodes_{split}{written:07d}", record, wording, labels))
            written += 1
        written_frames = frames(video, support, labels)
        if sparse:
            qa = [q for q in qa if not about_relations(q["categories"])]
            written_frames = [contacts_and_actions(f) for f in written_frames]
        if qa:
            yield {"episode_id": video.video_id, "frames": written_frames, "qa": qa}


def write_episode_sample(
    out: str | Path,
    seed: int,
    split_sizes: dict[str, int],
    per_video: int,
    taken: set[str] | None = None,
    short_share: float = 0.0,
    perceived_share: float = 0.0,
    worlds: dict[str, Sequence[World]] | None = None,
    boosts: Mapping[str, Mapping[str, float]] | None = None,
    sparse_share: float = 0.0,
) -> dict[str, int]:
    """Writes ``{split}.jsonl`` into ``out`` (replaced atomically) for ``split_sizes`` (``train`` /
    ``test``, or a split of ``worlds`` -> questions); ``taken``: video ids other datasets of the
    sample use, never drawn; a ``short_share`` of the episodes short, a ``perceived_share`` in
    perception's wording; ``worlds``: further splits, each drawn from worlds of its own in turn
    (the new rooms of ``test_novel_rooms``), not the household; ``boosts``: per split, factors on
    AGQA templates' shares (:func:`dygenc.sample.agqa.allocate`); a ``sparse_share`` of the train
    split's episodes with contacts and actions alone (the test splits are written whole). Returns
    the questions written per split."""
    worlds = {} if worlds is None else worlds
    boosts = {} if boosts is None else boosts
    unknown = set(split_sizes) - set(SPLITS) - set(worlds)
    if unknown:
        known = ", ".join([*SPLITS, *worlds])
        raise ValueError(f"the episode sample has the splits {known}, not {', '.join(sorted(unknown))}")
    classes = {split: tuple(Classes.of(world) for world in split_worlds) for split, split_worlds in worlds.items()}
    taken = set() if taken is None else taken
    shares = short_share, perceived_share
    written = {}
    with atomic_dir(out) as tmp:
        for split, n in split_sizes.items():
            with open(tmp / f"{split}.jsonl", "w", encoding="utf-8") as handle:
                written[split] = 0
                split_worlds = classes.get(split, (HOUSEHOLD_CLASSES,))
                sparse = sparse_share if split == "train" else 0.0
                drawn = episodes(split, n, per_video, seed, taken, *shares, split_worlds, boosts.get(split), sparse)
                for episode in drawn:
                    handle.write(json.dumps(episode) + "\n")
                    written[split] += len(episode["qa"])
    return written
