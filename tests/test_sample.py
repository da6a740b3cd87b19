import json
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml

from dygenc.data.graphs import DropCounts, normalize_answer
from dygenc.data.star import read_star
from dygenc.sample.star import (
    NOVEL_OBJECTS,
    NOVEL_SPLITS,
    NOVEL_VERB_FORMS,
    OBJECT_SYNONYMS,
    answer_prior_accuracy,
    write_sample,
)
from dygenc.sample.world import OBJECTS, VERB_FORMS, VERBS

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sample_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sample") / "data"
    write_sample(out, seed=11, split_sizes={"train": 400, "val": 200})
    return out


def test_generator_is_deterministic(tmp_path):
    for name in ("a", "b"):
        write_sample(tmp_path / name, seed=3, split_sizes={"train": 40, "val": 12})
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 7
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_sample_has_star_layout_types_and_four_choices(sample_dir):
    records = json.loads((sample_dir / "STAR_train.json").read_text())
    assert len(records) == 400
    assert Counter(r["question_id"].split("_")[0] for r in records) == {
        "Interaction": 100,
        "Sequence": 100,
        "Prediction": 100,
        "Feasibility": 100,
    }
    for r in records:
        choices = [c["choice"] for c in r["choices"]]
        assert len(choices) == 4 == len(set(choices)) and r["answer"] in choices
        assert re.fullmatch(r"(Interaction|Sequence|Prediction|Feasibility)_T\d_\d+", r["question_id"])
        keys = list(r["situations"])
        assert all(len(k) == 6 and k.isdigit() for k in keys)
    assert any(list(r["situations"]) != sorted(r["situations"], key=int) for r in records)  # unsorted, as STAR


def action_sequence(frames):
    """(verb, object) of each action in time order, read off the graphs' person -> object verb edges."""
    sequence, previous = [], set()
    for frame in frames:
        g = frame.graph
        current = {
            (label, g.nodes[t])
            for s, t, labels in g.edges
            if g.nodes[s] == "person"
            for label in labels.split(", ")
            if label in VERBS
        }
        sequence += sorted(current - previous)
        previous = current
    return sequence


def test_answers_follow_from_the_graphs(sample_dir):
    participle = {forms[2]: verb for verb, forms in VERB_FORMS.items()}
    past = {forms[1]: verb for verb, forms in VERB_FORMS.items()}
    checked = Counter()
    for episode in read_star(sample_dir, "train", DropCounts()):
        for q in episode.questions:
            actions = action_sequence(episode.question_frames(q))
            template = q.question_id.rsplit("_", 1)[0]
            if template == "Interaction_T1":
                verb = participle[re.match(r"Which object was (.+) by the person\?", q.question).group(1)]
                assert {o for v, o in actions if v == verb} == {q.answer}
            elif template in ("Sequence_T3", "Sequence_T4"):
                m = re.match(r"What happened (after|before) the person (.+) the (.+)\?", q.question)
                named = (past[m.group(2)], m.group(3))
                i = actions.index(named)
                v, o = actions[i + 1] if m.group(1) == "after" else actions[i - 1]
                assert q.answer == normalize_answer(f"{VERB_FORMS[v][1]} the {o}")
            elif template == "Prediction_T2":
                # the routine: what followed the last action when it happened before
                last = actions[-1]
                earlier = [i for i, a in enumerate(actions[:-1]) if a == last]
                assert earlier and actions[earlier[-1] + 1][1] == q.answer
            else:
                continue
            checked[template] += 1
    assert min(checked.values()) >= 10, checked


def test_no_video_and_no_question_id_appears_in_two_splits(tmp_path):
    sizes = {"train": 120, "val": 40, "test": 40}
    write_sample(tmp_path, seed=5, split_sizes=sizes)
    videos, ids = {}, {}
    for split in sizes:
        records = json.loads((tmp_path / f"STAR_{split}.json").read_text())
        assert len(records) == sizes[split]
        videos[split] = {r["video_id"] for r in records}
        ids[split] = {r["question_id"] for r in records}
        assert len(ids[split]) == len(records)
    for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
        assert not videos[a] & videos[b] and not ids[a] & ids[b], (a, b)
    # each split has its own random stream: adding the test split leaves train and val as they were
    write_sample(tmp_path / "two", seed=5, split_sizes={"train": 120, "val": 40})
    for split in ("train", "val"):
        assert (tmp_path / "two" / f"STAR_{split}.json").read_text() == (tmp_path / f"STAR_{split}.json").read_text()


def test_question_only_prior_is_near_chance():
    records = {}
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        write_sample(tmp, seed=7, split_sizes={"train": 2000, "val": 400})
        for split in ("train", "val"):
            records[split] = json.loads((Path(tmp) / f"STAR_{split}.json").read_text())
    prior = answer_prior_accuracy(records["train"], records["val"])
    assert set(prior) == {"Interaction", "Sequence", "Prediction", "Feasibility"}
    assert max(prior.values()) <= 0.25, prior  # four choices: chance is 0.25


def test_episode_lengths_and_repeats_look_like_star(tmp_path):
    # percentiles of episode lengths need a few hundred episodes (the sample's training split) to be stable
    write_sample(tmp_path, seed=7, split_sizes={"train": 2000})
    records = json.loads((tmp_path / "STAR_train.json").read_text())
    lengths = list({r["video_id"]: len(r["situations"]) for r in records}.values())
    p5, median, p95 = np.percentile(lengths, [5, 50, 95])
    assert 14 <= median <= 26 and 5 <= p5 <= 10 and 35 <= p95 <= 60, (p5, median, p95)
    counts = DropCounts()
    list(read_star(tmp_path, "train", counts))
    assert 0.2 < counts.duplicate_frames / counts.frames_seen < 0.7


def test_data_dvc_records_exactly_what_the_generator_writes(tmp_path):
    from dvc_data.hashfile.build import build
    from dvc_data.hashfile.db import HashFileDB
    from dvc_objects.fs.local import LocalFileSystem

    from dygenc.cli import main

    assert main(["--params", str(ROOT / "params.yaml"), "sample", str(tmp_path / "data")]) == 0
    fs = LocalFileSystem()
    _, meta, obj = build(HashFileDB(fs, str(tmp_path / "odb")), str(tmp_path / "data"), fs, "md5", dry_run=True)
    (recorded,) = yaml.safe_load((ROOT / "data.dvc").read_text())["outs"]
    assert recorded["path"] == "data"
    assert (obj.hash_info.value, meta.size, meta.nfiles) == (recorded["md5"], recorded["size"], recorded["nfiles"])


NOVEL_SIZES = {
    "train": 400,
    "val": 100,
    "test": 60,
    "test_novel_objects": 60,
    "test_novel_verbs": 60,
    "val_novel_objects": 60,
    "val_novel_verbs": 60,
}
HELD_OUT_OBJECTS = {*NOVEL_OBJECTS, *(w for words in OBJECT_SYNONYMS.values() for w in words)}
HELD_OUT_VERB_FORMS = {form for forms in NOVEL_VERB_FORMS.values() for form in forms}


@pytest.fixture(scope="module")
def novel_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("novel") / "data"
    write_sample(out, seed=7, split_sizes=NOVEL_SIZES)
    return out


def graph_labels(episodes) -> set[str]:
    """Node labels and edge labels (parallel edges are merged as "a, b")."""
    labels = {label for e in episodes for f in e.frames for label in f.graph.nodes}
    return labels | {
        part for e in episodes for f in e.frames for _, _, label in f.graph.edges for part in label.split(", ")
    }


def record_texts(record: dict) -> list[str]:
    return [record["question"], record["answer"], *(c["choice"] for c in record["choices"])]


def has_phrase(phrase: str, text: str) -> bool:
    return re.search(rf"\b{re.escape(phrase)}\b", text, re.IGNORECASE) is not None


def test_no_held_out_word_appears_in_train_or_val(novel_dir):
    held_out = HELD_OUT_OBJECTS | set(NOVEL_VERB_FORMS) | HELD_OUT_VERB_FORMS
    assert not held_out & {*OBJECTS, *VERBS}
    for split in ("train", "val", "test"):
        labels = graph_labels(read_star(novel_dir, split, DropCounts()))
        assert labels and not labels & held_out, split
        text = "\n".join(t for r in json.loads((novel_dir / f"STAR_{split}.json").read_text()) for t in record_texts(r))
        assert not [w for w in held_out if has_phrase(w, text)], split
    # and the novel splits do use them, in their graphs and their questions
    for split, words, vocabulary in (
        ("test_novel_objects", HELD_OUT_OBJECTS, set(OBJECTS) - {"person"}),
        ("test_novel_verbs", set(NOVEL_VERB_FORMS), set(VERBS)),
        ("val_novel_objects", HELD_OUT_OBJECTS, set(OBJECTS) - {"person"}),
        ("val_novel_verbs", set(NOVEL_VERB_FORMS), set(VERBS)),
    ):
        episodes = list(read_star(novel_dir, split, DropCounts()))
        assert len({q.question_id for e in episodes for q in e.questions}) == NOVEL_SIZES[split]
        labels = graph_labels(episodes)
        assert len(labels & words) >= 15 and not labels & vocabulary, split


def test_renaming_is_consistent_within_an_episode(novel_dir):
    """Every object (verb) label of an episode's graphs is a held-out word, and each question's
    answer and choices name the episode's own words: an answer names a node (a verb edge) of the
    episode's graphs, and two episodes rename differently."""
    renamings = set()
    for split in NOVEL_SPLITS:
        records = json.loads((novel_dir / f"STAR_{split}.json").read_text())
        by_video = {e.episode_id: e for e in read_star(novel_dir, split, DropCounts())}
        checked = 0
        for r in records:
            episode = by_video[r["video_id"]]
            labels = graph_labels([episode])
            nodes = {label for f in episode.frames for label in f.graph.nodes} - {"person"}
            verbs = labels & set(NOVEL_VERB_FORMS)
            if NOVEL_SPLITS[split] == "objects":
                assert nodes <= HELD_OUT_OBJECTS, nodes - HELD_OUT_OBJECTS
                for text in record_texts(r):
                    assert not [o for o in OBJECTS[1:] if has_phrase(o, text)], text
                if r["question_id"].startswith(("Interaction_T1", "Sequence_T1", "Sequence_T2", "Prediction_T2")):
                    assert r["answer"][len("The ") : -1] in nodes, (r["answer"], nodes)
                    checked += 1
                renamings.add(tuple(sorted(nodes)))
            else:
                assert verbs and not labels & set(VERBS)
                for text in record_texts(r):
                    assert not [f for v in VERBS for f in VERB_FORMS[v][:3] if has_phrase(f, text)], text
                if r["question_id"].startswith(("Interaction_T2", "Sequence_T3", "Sequence_T4")):
                    # the answer's verb form is the form of a verb edge of the episode
                    forms = {form for v in verbs for form in NOVEL_VERB_FORMS[v]}
                    assert any(r["answer"].lower().startswith(f + " ") for f in forms), (r["answer"], verbs)
                    checked += 1
        assert checked >= 10, split
    assert len(renamings) > 5


def test_novel_splits_leave_the_other_splits_unchanged(novel_dir, tmp_path):
    write_sample(tmp_path, seed=7, split_sizes={k: NOVEL_SIZES[k] for k in ("train", "val", "test")})
    for split in ("train", "val", "test"):
        assert (tmp_path / f"STAR_{split}.json").read_bytes() == (novel_dir / f"STAR_{split}.json").read_bytes()
