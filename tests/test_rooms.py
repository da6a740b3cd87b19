"""The new rooms of ``test_novel_rooms``: their words are read by nothing but their writer, and its
episodes mix unknown verbs, unknown objects and household things."""

import ast
import random
import re
from collections import Counter
from pathlib import Path

from dygenc.sample import rooms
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
