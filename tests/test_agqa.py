import json
import os
import pickle

import pytest

from dygenc.data import agqa
from dygenc.data.agqa import load_restricted_pickle, read_agqa
from dygenc.data.graphs import DropCounts, assemble_episode
from dygenc.errors import DataError
from dygenc.sample.agqa import dumps_linked, write_agqa_sample

ENG = {
    "o1": "person",
    "o4": "cup",
    "o9": "door",
    "r1": "looking_at",
    "r7": "holding",
    "r3": "in_front_of",
    "v025": "opening",
}


def frame(fid, objects, **relations):
    return {
        "type": "frame",
        "secs": int(fid) / 24,
        "objects": objects,
        "attention": [],
        "contact": [],
        "spatial": [],
        "verb": [],
        "actions": [],
        **relations,
    }


def stsgs():
    return {
        "VID1": {
            "000010": frame("000010", ["o1/000010", "o4/000010"], attention=["r1/000010"], contact=["r7/000010"]),
            "000020": frame("000020", ["o1/000020", "o4/000020"], attention=["r1/000020"], contact=["r7/000020"]),
            "000030": frame("000030", ["o1/000030", "o9/000030"], verb=["v025/000030"], spatial=["r3/000030"]),
            "o1/000010": {"type": "object", "class": "o1"},
            "o4/000010": {"type": "object", "class": "o4"},
            "o1/000020": {"type": "object", "class": "o1"},
            "o4/000020": {"type": "object", "class": "o4"},
            "o1/000030": {"type": "object", "class": "o1"},
            "o9/000030": {"type": "object", "class": "o9"},
            "r1/000010": {"type": "attention", "class": "r1", "objects": ["o4/000010"]},
            "r7/000010": {"type": "contact", "class": "r7", "objects": ["o4/000010"]},
            "r1/000020": {"type": "attention", "class": "r1", "objects": ["o4/000020"]},
            "r7/000020": {"type": "contact", "class": "r7", "objects": ["o4/000020"]},
            "r3/000030": {"type": "spatial", "class": "r3", "objects": ["o9/000030"]},
            "v025/000030": {"type": "verb", "class": "v025", "objects": ["o9/000030"]},
            "c076/1": {
                "type": "action",
                "charades": "c076",
                "phrase": "opening a door",
                "start": 1.0,
                "end": 1.3,
                "length": 0.3,
                "objects": ["o9"],
                "all_f": ["000030"],
            },
        }
    }


def linked(graphs):
    """The same videos as AGQA's pickles hold them: references are the vertex dicts themselves, a
    frame's objects are ``{"names", "vertices"}``, and entries link to their previous / next frame."""
    out = {}
    for video_id, graph in graphs.items():
        vertices = {vid: dict(v) for vid, v in graph.items()}
        for vertex in vertices.values():
            for key in ("objects", "attention", "contact", "spatial", "verb"):
                if vertex.get("type") != "action" and isinstance(vertex.get(key), list):
                    vertex[key] = [vertices[ref] for ref in vertex[key]]
            if vertex.get("type") == "frame":
                vertex["objects"] = {"names": [o["class"] for o in vertex["objects"]], "vertices": vertex["objects"]}
        chains = {}
        for vid in sorted(vertices, key=lambda v: v.rsplit("/", 1)[-1]):
            key = vid.split("/")[0] if "/" in vid else "frame"
            if vertices[vid].get("type") == "action":
                continue
            previous = chains.get(key)
            vertices[vid]["prev"], vertices[vid]["next"] = previous, None
            if previous is not None:
                previous["next"] = vertices[vid]
            chains[key] = vertices[vid]
        out[video_id] = vertices
    return out


def question(grounding, **extra):
    return {
        "question": "What did they hold?",
        "answer": "Cup",
        "video_id": "VID1",
        "global": ["obj-rel", "exists"],
        "local": "x",
        "ans_type": "open",
        "semantic": "object",
        "structural": "query",
        "steps": 2,
        "sg_grounding": grounding,
        "program": "p",
        **extra,
    }


def write_agqa(root, graphs=None, qa=None, split="train"):
    (root / "AGQA_scene_graphs").mkdir(parents=True, exist_ok=True)
    (root / "AGQA_balanced").mkdir(parents=True, exist_ok=True)
    (root / "ENG.txt").write_text(json.dumps(ENG))
    with open(root / "AGQA_scene_graphs" / f"AGQA_{split}_stsgs.pkl", "wb") as handle:
        pickle.dump(graphs if graphs is not None else stsgs(), handle, protocol=2)
    qa = (
        qa
        if qa is not None
        else {
            "q1": question({"0-4": ["000010", "000020"]}),
            "q2": question({"X-X": []}),
            "q3": question({"5-12": ["c076/1"]}),
        }
    )
    (root / "AGQA_balanced" / f"{split}_balanced.txt").write_text(json.dumps(qa))
    return root


@pytest.mark.parametrize("layout", ["linked", "ids"])
def test_agqa_reader_links_the_person_to_objects_and_selects_grounded_frames(tmp_path, layout):
    root = write_agqa(tmp_path, graphs=linked(stsgs()) if layout == "linked" else stsgs())
    counts = DropCounts()
    (episode,) = read_agqa(root, "train", counts)
    q1, q2, q3 = episode.questions
    # frames 10 and 20 hold equal graphs: the second is a duplicate for q1
    assert q1.frame_ids == ["000010"]
    assert q2.frame_ids == ["000010", "000030"]  # whole video, deduplicated
    assert q3.frame_ids == ["000030"]  # through the action vertex
    g10 = episode.frames[0].graph
    assert g10.nodes == ("person", "cup")
    assert g10.edges == ((0, 1, "looking_at, holding"),)
    g30 = episode.frames[-1].graph
    assert {(g30.nodes[s], g30.nodes[t], label) for s, t, label in g30.edges} == {
        ("person", "door", "in_front_of, opening")
    }
    assert q1.answer == "cup"
    assert q1.type == "open"
    assert q1.categories == {
        "global": ["obj-rel", "exists"],
        "semantic": ["object"],
        "structural": ["query"],
        "ans_type": ["open"],
    }


def test_agqa_novel_compositions_are_a_category(tmp_path):
    qa = {
        "q1": question({"X-X": []}, novel_comp=1),
        "q2": question({"X-X": []}, novel_comp=0),
        "q3": question({"X-X": []}),
    }
    (episode,) = read_agqa(write_agqa(tmp_path, qa=qa), "train", DropCounts())
    found = {q.question_id: q.categories.get("novel_comp") for q in episode.questions}
    assert found == {"q1": ["novel composition"], "q2": ["seen composition"], "q3": None}


def test_agqa_vertex_that_points_nowhere_is_named(tmp_path):
    graphs = stsgs()
    graphs["VID1"]["r7/000010"]["objects"] = ["o5/000010"]
    root = write_agqa(tmp_path, graphs=graphs)
    with pytest.raises(DataError, match=r"video VID1 frame 000010 relation r7/000010 points to vertex 'o5/000010'"):
        list(read_agqa(root, "train", DropCounts()))


def test_agqa_unknown_class_and_unknown_video(tmp_path):
    graphs = stsgs()
    graphs["VID1"]["o4/000010"]["class"] = "o77"
    root = write_agqa(tmp_path, graphs=graphs)
    with pytest.raises(DataError, match="class 'o77' is not in ENG.txt"):
        list(read_agqa(root, "train", DropCounts()))
    root = write_agqa(tmp_path / "b", qa={"q1": question({"X-X": []}, video_id="NOPE")})
    counts = DropCounts()
    assert list(read_agqa(root, "train", counts)) == []
    assert counts.records_skipped == 1


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_restricted_unpickler_refuses_a_pickle_that_would_run_code(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"VID1": _RunsCode(marker)}))
    with pytest.raises(DataError, match=r"refusing to unpickle (posix|os)\.system"):
        load_restricted_pickle(path)
    assert not marker.exists()


def test_restricted_unpickler_reads_plain_data_of_every_protocol(tmp_path):
    data = {"a": [1, 2.5, None, True], "b": ("x", b"y"), "c": {1, 2}, "d": frozenset({"z"})}
    for protocol in range(0, pickle.HIGHEST_PROTOCOL + 1):
        path = tmp_path / f"p{protocol}.pkl"
        path.write_bytes(pickle.dumps(data, protocol=protocol))
        assert load_restricted_pickle(path) == data


def test_restricted_unpickler_refuses_other_classes(tmp_path):
    import collections

    path = tmp_path / "od.pkl"
    path.write_bytes(pickle.dumps(collections.Counter(a=1)))
    with pytest.raises(DataError, match="refusing to unpickle collections.Counter"):
        load_restricted_pickle(path)
    (tmp_path / "bad.pkl").write_bytes(b"not a pickle")
    with pytest.raises(DataError, match="not a readable pickle"):
        load_restricted_pickle(tmp_path / "bad.pkl")


def test_restricted_unpickler_follows_links_of_any_length(tmp_path):
    # a chain far longer than the recursion limit, linked both ways as AGQA's prev / next
    head = node = {"id": 0, "prev": None, "next": None}
    for i in range(1, 50_000):
        node["next"] = {"id": i, "prev": node, "next": None}
        node = node["next"]
    path = tmp_path / "chain.pkl"
    path.write_bytes(dumps_linked({"VID1": head}))
    node, length = load_restricted_pickle(path)["VID1"], 0
    while node is not None:
        assert node["next"] is None or node["next"]["prev"] is node
        node, length = node["next"], length + 1
    assert length == 50_000


def test_agqa_reader_refuses_a_pickle_that_would_run_code(tmp_path):
    marker = tmp_path / "pwned"
    root = write_agqa(tmp_path / "raw")
    (root / "AGQA_scene_graphs" / "AGQA_train_stsgs.pkl").write_bytes(pickle.dumps({"VID1": _RunsCode(marker)}))
    with pytest.raises(DataError, match=r"AGQA_train_stsgs.pkl: refusing to unpickle (posix|os)\.system"):
        list(read_agqa(root, "train", DropCounts()))
    assert not marker.exists()


def plain_read(root, split, max_graphs=None):
    """The reference: both files loaded whole, videos in order of their first question."""
    eng = json.loads((root / "ENG.txt").read_text())
    graphs = load_restricted_pickle(root / "AGQA_scene_graphs" / f"AGQA_{split}_stsgs.pkl")
    records = json.loads((root / "AGQA_balanced" / f"{split}_balanced.txt").read_text())
    counts, by_video = DropCounts(), {}
    for qid, record in records.items():
        by_video.setdefault(record["video_id"], []).append(agqa.parse_question(qid, record, "q"))
    episodes = []
    for video_id, questions in by_video.items():
        if video_id not in graphs:
            counts.records_skipped += len(questions)
            continue
        frames = agqa.video_frames(video_id, graphs[video_id], eng, "pkl")
        actions = agqa.video_actions(video_id, graphs[video_id], "pkl")
        kept = []
        for question, _, grounding in questions:
            wanted = agqa.grounded_frames(grounding, actions, "q")
            question.frame_ids = [f for f in wanted if f in frames] if wanted else []
            if wanted and not question.frame_ids:
                counts.records_skipped += 1
            else:
                kept.append(question)
        episode = assemble_episode(video_id, frames.values(), kept, counts, max_graphs)
        if episode is not None:
            episodes.append(episode)
    return [e.to_json() for e in episodes], counts


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """A small AGQA-format dataset whose questions interleave across videos, plus an extra question
    about a video the pickle does not hold."""
    root = tmp_path_factory.mktemp("agqa") / "raw"
    write_agqa_sample(root, seed=5, split_sizes={"train": 3000, "test": 900})
    path = root / "AGQA_balanced" / "train_balanced.txt"
    records = json.loads(path.read_text())
    records["orphan"] = {**next(iter(records.values())), "video_id": "NOPE0"}
    path.write_text(json.dumps(records))
    return root


@pytest.mark.parametrize("workers", [1, 3])
def test_streaming_parallel_reader_gives_the_episodes_of_a_plain_load(generated, monkeypatch, workers):
    monkeypatch.setattr(agqa, "worker_count", lambda: workers)
    monkeypatch.setattr(agqa, "VIDEOS_PER_BUCKET", 2)  # many buckets, spilled in small pieces
    monkeypatch.setattr(agqa, "SPILL_RECORDS", 7)
    counts = DropCounts()
    episodes = [e.to_json() for e in read_agqa(generated, "train", counts, max_graphs=20)]
    expected, expected_counts = plain_read(generated, "train", max_graphs=20)
    assert episodes == expected
    assert counts == expected_counts
    assert counts.records_skipped == 1 and counts.questions_over_cap > 0  # the orphan; long questions capped
    assert len(episodes) > 10


def write_questions(root, text):
    (root / "AGQA_balanced" / "train_balanced.txt").write_text(text)


@pytest.mark.parametrize(
    "text, message",
    [
        ("", r"train_balanced.txt is empty"),
        ("[1, 2]", r"train_balanced.txt: expected a JSON object of question id -> question"),
        (
            '{"q1": {"question": "Q?", "answer": "a", "video_id": "VID1"}, "q2": {"question": ',
            r"train_balanced.txt: malformed JSON after question q1: parse error: premature EOF",
        ),
        ('{"q1": {"question": "Q?", "answer": "a"}}', r"train_balanced.txt question q1: missing field 'video_id'"),
        (
            '{"q1": {"question": 3, "answer": "a", "video_id": "VID1"}}',
            r"train_balanced.txt question q1: field 'question' is int, not a string",
        ),
        ('{"q1": [1]}', r"train_balanced.txt question q1: expected a question object, found list"),
        (
            '{"q1": {"question": "Q?", "answer": "a", "video_id": "VID1", "novel_comp": "yes"}}',
            r"train_balanced.txt question q1: field 'novel_comp' is 'yes', not 0 or 1",
        ),
        (
            '{"q1": {"question": "Q?", "answer": "a", "video_id": "VID1", "sg_grounding": ["000010"]}}',
            r"train_balanced.txt question q1: field 'sg_grounding' must map spans to lists of vertex ids",
        ),
        (
            '{"q1": {"question": "Q?", "answer": "a", "video_id": "VID1", "sg_grounding": {"0-4": ["c999/1"]}}}',
            r"train_balanced.txt question q1 sg_grounding '0-4' names vertex 'c999/1', which the scene graph does not hold",
        ),
    ],
)
def test_agqa_malformed_question_files_are_named(tmp_path, text, message):
    root = write_agqa(tmp_path)
    write_questions(root, text)
    with pytest.raises(DataError, match=message):
        list(read_agqa(root, "train", DropCounts()))


def test_agqa_malformed_scene_graphs_are_named(tmp_path):
    graphs = linked(stsgs())
    graphs["VID1"]["c076/1"]["all_f"] = "000030"
    root = write_agqa(tmp_path, graphs=graphs)
    with pytest.raises(DataError, match=r"AGQA_train_stsgs.pkl: video VID1 action c076/1: 'all_f' is not a list"):
        list(read_agqa(root, "train", DropCounts()))
    root = write_agqa(tmp_path / "b", graphs=[1, 2])
    with pytest.raises(DataError, match=r"AGQA_train_stsgs.pkl: expected a dict of video id -> scene graph"):
        list(read_agqa(root, "train", DropCounts()))
