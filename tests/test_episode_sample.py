"""The episode-format sample: AGQA's question families over episodes labelled as STAR labels them."""

import json

import pytest

from dygenc.data.episodes import parse_episode, read_episodes
from dygenc.data.graphs import DropCounts
from dygenc.errors import DataError
from dygenc.evaluation.metrics import accuracy_by_type
from dygenc.sample.agqa import AG_CONTACT, NAME, NOT_CONTACT
from dygenc.sample.episodes import labelled, write_episode_sample
from dygenc.sample.world import OBJECTS, RELATIONSHIPS, SUPPORT, VERBS

NEGATIVE = {*NOT_CONTACT, "not_looking_at", "unsure"}
CONTACT = set(AG_CONTACT) - set(NOT_CONTACT)


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    out = tmp_path_factory.mktemp("episodes") / "episodes"
    taken = {"AAAAA"}
    written = write_episode_sample(out, 5, {"train": 120, "test": 40}, 8, taken)
    records = {s: [json.loads(line) for line in (out / f"{s}.jsonl").open()] for s in ("train", "test")}
    return out, written, records, taken


def test_written_counts_and_video_ids(sample):
    out, written, records, taken = sample
    assert written == {"train": 120, "test": 40}
    assert {s: sum(len(e["qa"]) for e in eps) for s, eps in records.items()} == written
    ids = [e["episode_id"] for eps in records.values() for e in eps]
    assert len(ids) == len(set(ids)) and "AAAAA" not in ids and set(ids) <= taken


def test_graphs_carry_the_worlds_labels_and_positive_relations_only(sample):
    _, _, records, _ = sample
    labels, relations = set(), set()
    support_edges = 0
    for episode in (e for eps in records.values() for e in eps):
        for frame in episode["frames"]:
            labels |= {n["label"] for n in frame["nodes"]}
            held = {e["target"] for e in frame["edges"] if e["source"] == "p" and e["label"] in CONTACT}
            for edge in frame["edges"]:
                if edge["source"] == "p":
                    relations.add(edge["label"])
                else:  # a thing resting on its station's fixture, never while held
                    assert edge["label"] in SUPPORT and edge["source"] not in held
                    support_edges += 1
    assert labels <= set(OBJECTS) and {"cup/glass/bottle", "sofa/couch"} & labels
    assert not relations & NEGATIVE
    assert relations <= {*RELATIONSHIPS, *VERBS, "looking_at"} and relations & set(VERBS)
    assert support_edges > 0


def test_answers_name_objects_by_their_labels(sample):
    _, _, records, _ = sample
    answers = [q["answer"] for eps in records.values() for e in eps for q in e["qa"]]
    shorts = {short for label, short in NAME.items() if short != label}
    assert not any(word in shorts for a in answers for word in a.replace(",", " ").split())
    assert labelled("taking a cup") == "taking a cup/glass/bottle" and labelled("cupboard") == "cupboard"
    binary = [
        a for eps in records.values() for e in eps for q in e["qa"] if q["type"] == "binary" for a in [q["answer"]]
    ]
    assert binary and set(binary) <= {"Yes", "No", "Before", "After"}


def test_the_reader_keeps_agqas_categories_for_evaluation(sample):
    out, _, _, _ = sample
    episodes = list(read_episodes(out, "test", DropCounts()))
    questions = [q for e in episodes for q in e.questions]
    assert len(questions) == 40
    assert all(q.type in {"binary", "open"} and q.categories["ans_type"] == [q.type] for q in questions)
    records = [{"correct": 1, "categories": q.categories} for q in questions]
    table = accuracy_by_type(records)
    assert table["all"] == 1 and set(table["ans_type"]) == {"binary", "open"} and table["global"]
    assert set(table["novel_comp"]) <= {"seen composition", "novel composition"}


def test_categories_must_be_lists_of_strings():
    frames = [{"t": 0, "nodes": [{"id": "p", "label": "person"}], "edges": []}]
    for bad, message in (
        ("semantic", "field 'categories' must map group names to lists of strings"),
        ({"semantic": "object"}, "categories['semantic'] must be a list of strings"),
        ({"semantic": [3]}, "field \"categories['semantic']\" must be a string"),
    ):
        episode = {"episode_id": "e", "frames": frames, "qa": [{"question": "q?", "categories": bad}]}
        with pytest.raises(DataError) as err:
            parse_episode(episode, "f.jsonl:1")
        assert "f.jsonl:1: episode e qa 0" in str(err.value) and message in str(err.value)


def test_unknown_splits_are_refused_before_writing(tmp_path):
    with pytest.raises(ValueError, match="the episode sample has the splits train, test, not val"):
        write_episode_sample(tmp_path / "out", 0, {"val": 4}, 8)
    assert not (tmp_path / "out").exists()
