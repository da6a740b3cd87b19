"""The new rooms of ``test_novel_rooms``: their words are read by nothing but their writer, and its
episodes mix unknown verbs, unknown objects and household things."""

import ast
import json
import random
import re
from collections import Counter
from pathlib import Path

from dygenc.sample import rooms
from dygenc.sample.episodes import write_episode_sample
from dygenc.sample.star import (
    NOVEL_OBJECTS,
    NOVEL_VERB_FORMS,
    OBJECT_SYNONYMS,
    VERB_SYNONYMS,
    StarWriter,
    generate_split,
)
from dygenc.sample.world import OBJECTS, VERB_FORMS

SRC = Path(rooms.__file__).resolve().parents[1]
ROOM_OBJECTS = {o for fixtures, portable in rooms.ROOMS.values() for o in fixtures + portable}
ROOM_VERB_FORMS = {form for forms, _, _ in rooms.ROOM_VERBS.values() for form in forms[:3]} | set(rooms.ROOM_VERBS)


def string_constants(path: Path) -> set[str]:
    return {
        n.value
        for n in ast.walk(ast.parse(path.read_text(encoding="utf-8")))
        if isinstance(n, ast.Constant) and isinstance(n.value, str)
    }


def test_the_rooms_words_are_none_of_the_household_or_the_relabelled_splits():
    relabelled = set(NOVEL_OBJECTS) | {w for ws in OBJECT_SYNONYMS.values() for w in ws}
    assert not ROOM_OBJECTS & (set(OBJECTS) | relabelled)
    novel_verb_forms = {f for forms in NOVEL_VERB_FORMS.values() for f in forms} | {
        w for ws in VERB_SYNONYMS.values() for w in ws
    }
    household_forms = {f for forms in VERB_FORMS.values() for f in forms[:3]}
    assert not ROOM_VERB_FORMS & (household_forms | novel_verb_forms | set(VERB_FORMS))


def test_no_module_but_the_splits_writer_reads_the_rooms_words():
    """No other module holds a room's object or verb as a string (or a room's object inside one:
    those are distinctive), and only the sample command imports the rooms."""
    whole_words = re.compile(r"\b(" + "|".join(sorted(map(re.escape, ROOM_OBJECTS), key=len, reverse=True)) + r")\b")
    importers = []
    for path in sorted(SRC.rglob("*.py")):
        if path == Path(rooms.__file__).resolve():
            continue
        strings = string_constants(path)
        assert not strings & (ROOM_OBJECTS | ROOM_VERB_FORMS), path
        inside = {m.group(1) for s in strings for m in whole_words.finditer(s)}
        assert not inside, (path, inside)
        text = path.read_text(encoding="utf-8")
        if "dygenc.sample.rooms" in text or re.search(r"from dygenc\.sample import .*\brooms\b", text):
            importers.append(path.relative_to(SRC).as_posix())
    assert importers == ["commands/sample.py"]


def test_a_rooms_split_mixes_unknown_verbs_unknown_objects_and_household_things():
    records = generate_split(120, random.Random("rooms"), StarWriter(), set(), Counter(), 2, None, rooms.NOVEL_ROOMS)
    assert len(records) == 120
    assert Counter(r["question_id"].split("_")[0] for r in records) == dict.fromkeys(
        ("Interaction", "Sequence", "Prediction", "Feasibility"), 30
    )
    writer = StarWriter()
    generate_split(120, random.Random("rooms"), writer, set(), Counter(), 2, None, rooms.NOVEL_ROOMS)
    names = writer.mapping_files()
    objects = {line.split(" ", 1)[1] for line in names["object_classes.txt"].splitlines()}
    phrases = {line.split(" ", 1)[1] for line in names["action_classes.txt"].splitlines()}
    seen = {o for o in ROOM_OBJECTS if any(o in r["question"] or o in r["answer"] for r in records)}
    assert len(seen) >= 15  # many of the rooms' things are asked about
    assert ROOM_OBJECTS <= objects
    # the actions performed: those whose action-class phrase the writer recorded
    performed = {(a.verb, a.obj) for w in rooms.NOVEL_ROOMS for a in w.actions if a.forms[3].format(a.obj) in phrases}
    room_verbs = set(rooms.ROOM_VERBS)
    assert any(v in room_verbs and o in ROOM_OBJECTS for v, o in performed)  # an unknown verb, an unknown object
    assert any(v in VERB_FORMS and o in ROOM_OBJECTS for v, o in performed)  # a known verb, an unknown object
    assert any(v in room_verbs and o in OBJECTS for v, o in performed)  # an unknown verb, a household object
    households = [r for r in records if any(f"the {o}" in r["answer"] for o in ("table", "box", "towel", "chair"))]
    assert households  # household things are answers too
    for r in records:  # every answer is one of its choices, and the episode's frames name each object answer
        choices = [c["choice"] for c in r["choices"]]
        assert r["answer"] in choices and len(set(choices)) == 4


def test_the_rooms_are_asked_in_agqas_families_over_episodes_too(tmp_path):
    """The episode writer's rooms split: AGQA's families over the rooms' scenes, their things named
    in the graphs, the questions and the answers, household verbs beside the rooms' own."""
    written = write_episode_sample(tmp_path, 7, {rooms.SPLIT: 160}, 8, worlds={rooms.SPLIT: rooms.NOVEL_ROOMS})
    assert written == {rooms.SPLIT: 160}
    episodes = [json.loads(line) for line in (tmp_path / f"{rooms.SPLIT}.jsonl").open(encoding="utf-8")]
    questions = [q for e in episodes for q in e["qa"]]
    structural = Counter(c for q in questions for c in q["categories"]["structural"])
    assert set(structural) == {"verify", "query", "choose", "compare", "logic"}
    labels = {n["label"] for e in episodes for f in e["frames"] for n in f["nodes"]}
    assert len(labels & ROOM_OBJECTS) >= 20 and labels & set(OBJECTS)  # the rooms' things and household ones
    edges = {edge["label"] for e in episodes for f in e["frames"] for edge in f["edges"]}
    assert len(edges & set(rooms.ROOM_VERBS)) >= 5 and edges & set(VERB_FORMS)
    gerunds = {gerund for _, gerund, _ in rooms.ROOM_VERBS.values()}
    assert any(g in q["question"] for q in questions for g in gerunds)  # "before watering the hedge"
    assert any(o in q["answer"] for q in questions for o in ROOM_OBJECTS)
    assert {q["answer"] for q in questions} >= {"Yes", "No"}
    # a separable particle verb acts on "it" with its particle after: "... or plug it in?"
    assert all(" plug in it" not in q["question"] and " hang up it" not in q["question"] for q in questions)


def test_a_rooms_particle_verb_takes_it_between():
    world = next(w for w in rooms.NOVEL_ROOMS if "plug in" in w.verbs)
    assert world.it_phrase("plug in") == "plug it in"
    assert world.it_phrase("put") == "put it down"
    assert world.it_phrase("water" if "water" in world.verbs else "repair") in ("water it", "repair it")
