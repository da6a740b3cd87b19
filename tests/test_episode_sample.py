"""The episode-format sample: AGQA's question families over episodes labelled as STAR labels them."""

import json
import re
from pathlib import Path

import pytest

from dygenc.data.episodes import parse_episode, read_episodes
from dygenc.data.graphs import DropCounts, names_action
from dygenc.errors import DataError, ParamsError
from dygenc.evaluation.metrics import accuracy_by_type
from dygenc.params import load_params
from dygenc.sample.agqa import AG_CONTACT, HOUSEHOLD_CLASSES, NOT_CONTACT
from dygenc.sample.episodes import WORLD_WORDING, write_episode_sample
from dygenc.sample.star import NOVEL_OBJECTS, OBJECT_SYNONYMS
from dygenc.sample.world import ATTRIBUTES, OBJECTS, RELATIONSHIPS, SUPPORT, VERB_FORMS, VERBS

PROJECT = Path(__file__).resolve().parents[1]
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
    shorts = {short for label, short in HOUSEHOLD_CLASSES.name.items() if short != label}
    assert not any(word in shorts for a in answers for word in a.replace(",", " ").split())
    labelled = WORLD_WORDING.answer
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


def test_a_boost_changes_the_training_episodes_alone(sample, tmp_path):
    out, _, records, _ = sample
    boost = {"act_longer_choose": 3.0, "act_longer_verify": 3.0}
    write_episode_sample(tmp_path / "boosted", 5, {"train": 120, "test": 40}, 8, {"AAAAA"}, boosts={"train": boost})
    assert (tmp_path / "boosted" / "test.jsonl").read_bytes() == (out / "test.jsonl").read_bytes()

    def durations(episodes: list[dict]) -> int:
        return sum("duration-comparison" in q["categories"]["global"] for e in episodes for q in e["qa"])

    boosted = [json.loads(line) for line in (tmp_path / "boosted" / "train.jsonl").open()]
    assert [e["episode_id"] for e in boosted] == [e["episode_id"] for e in records["train"]]
    assert durations(boosted) > durations(records["train"])


def test_unknown_splits_are_refused_before_writing(tmp_path):
    with pytest.raises(ValueError, match="the episode sample has the splits train, test, not val"):
        write_episode_sample(tmp_path / "out", 0, {"val": 4}, 8)
    assert not (tmp_path / "out").exists()


def test_a_share_of_episodes_is_worded_as_perception_words_a_scene(tmp_path):
    """Perceived episodes name objects by their short names, some with an attribute (*blue cup*,
    *box with a lid*), relations in plain words that never read as an action, actions as verb
    phrases with their particle; their answers name the episode's own labels. The other episodes
    are the same, byte for byte, as a sample without them (the wording draws from its own stream)."""
    plain = write_episode_sample(tmp_path / "plain", 3, {"train": 160}, 8, short_share=0.4)
    mixed = write_episode_sample(tmp_path / "mixed", 3, {"train": 160}, 8, short_share=0.4, perceived_share=0.5)
    assert plain == mixed
    before = (tmp_path / "plain" / "train.jsonl").read_text().splitlines()
    after = (tmp_path / "mixed" / "train.jsonl").read_text().splitlines()
    perceived = [json.loads(b) for a, b in zip(before, after) if a != b]
    assert 0.25 < len(perceived) / len(after) < 0.75
    short = {HOUSEHOLD_CLASSES.name[o]: o for o in OBJECTS}
    named = {
        f"{a} {HOUSEHOLD_CLASSES.name[o]}" if not a.startswith("with ") else f"{HOUSEHOLD_CLASSES.name[o]} {a}": o
        for o in ATTRIBUTES
        for a in ATTRIBUTES[o]
    }
    verbs = {VERB_FORMS[v][0] for v in VERBS}
    attributed, relations = 0, set()
    for episode in perceived:
        labels = {n["label"] for f in episode["frames"] for n in f["nodes"]}
        assert labels <= set(short) | set(named), labels - set(short) - set(named)
        attributed += len(labels & set(named))
        edges = {e["label"] for f in episode["frames"] for e in f["edges"]}
        assert not any("_" in label for label in edges)
        relations |= edges - verbs
        for qa in episode["qa"]:
            for label in labels & set(named):  # "taking a cup" names the episode's "blue cup"
                base = HOUSEHOLD_CLASSES.name[named[label]]
                assert not re.search(rf"\b{base}\b", qa["answer"].replace(label, "")), (qa["answer"], label)
    assert (
        attributed > 0
        and relations & {"in front of", "looking at"}
        and verbs & {e["label"] for ep in perceived for f in ep["frames"] for e in f["edges"]}
    )
    assert not any(names_action(r, set()) for r in relations), relations
    # the attribute words are none of the held-out words of the relabelled splits
    held_out = {w for words in OBJECT_SYNONYMS.values() for o in words for w in o.split()}
    held_out |= {w for o in NOVEL_OBJECTS for w in o.split()}
    assert not held_out & {w for a in (a for v in ATTRIBUTES.values() for a in v) for w in a.split()}
    with pytest.raises(ParamsError, match="sample.episode_perceived_share must be within"):
        load_params(PROJECT / "params.yaml", overrides={"sample.episode_perceived_share": 1.5})


def test_a_share_of_training_episodes_holds_contacts_and_actions_alone(tmp_path, sample):
    """Sparse episodes keep every frame and its time, the person's contact relations and actions
    alone and the objects those reach; they ask no question about relations. The other training
    episodes and the whole test split are the same, byte for byte, as a sample without them."""
    out, written, records, _ = sample
    sparse = write_episode_sample(tmp_path / "sparse", 5, {"train": 120, "test": 40}, 8, {"AAAAA"}, sparse_share=0.5)
    assert (tmp_path / "sparse" / "test.jsonl").read_bytes() == (out / "test.jsonl").read_bytes()
    assert sparse["test"] == written["test"] and sparse["train"] < written["train"]
    whole = {e["episode_id"]: e for e in records["train"]}
    changed = 0
    for line in (tmp_path / "sparse" / "train.jsonl").open():
        episode = json.loads(line)
        dense = whole[episode["episode_id"]]
        if episode == dense:
            continue
        changed += 1
        assert [f["t"] for f in episode["frames"]] == [f["t"] for f in dense["frames"]]
        for frame, full in zip(episode["frames"], dense["frames"]):
            ids = {n["id"] for n in frame["nodes"]}
            assert "p" in ids and all(e["source"] == "p" for e in frame["edges"])
            assert ids == {"p"} | {e["target"] for e in frame["edges"]}
            assert {e["label"] for e in frame["edges"]} <= CONTACT | set(VERBS)
            kept = [e for e in full["edges"] if e["source"] == "p" and e["label"] in CONTACT | set(VERBS)]
            assert frame["edges"] == kept
        asked = {q["question_id"] for q in episode["qa"]}
        assert asked < {q["question_id"] for q in dense["qa"]}
        assert not any({"obj-rel", "rel-act"} & set(q["categories"]["global"]) for q in episode["qa"])
    assert changed > 0
    with pytest.raises(ParamsError, match="sample.episode_sparse_share must be within"):
        load_params(PROJECT / "params.yaml", overrides={"sample.episode_sparse_share": -0.1})
