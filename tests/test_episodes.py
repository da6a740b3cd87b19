import json

import pytest

from dygenc.data.episodes import read_episodes
from dygenc.data.graphs import DropCounts
from dygenc.errors import DataError


def episode(**overrides):
    obj = {
        "episode_id": "kitchen-1",
        "frames": [
            {
                "t": 0.0,
                "nodes": [{"id": "p", "label": "person"}, {"id": "f", "label": "fridge"}],
                "edges": [{"source": "p", "target": "f", "label": "open"}],
            },
            {
                "t": 1.5,
                "nodes": [{"id": "p", "label": "person"}, {"id": "f", "label": "fridge"}],
                "edges": [{"source": "p", "target": "f", "label": "open"}],
            },
            {"t": 4.0, "nodes": [], "edges": []},
            {
                "t": 6.0,
                "nodes": [{"id": "p", "label": "person"}, {"id": "c", "label": "cup"}],
                "edges": [{"source": "p", "target": "c", "label": "holding"}],
            },
        ],
        "qa": [{"question": "What did the person open?", "answer": "The fridge.", "type": "Interaction"}],
    }
    obj.update(overrides)
    return obj


def write(tmp_path, *objs, name="train.jsonl"):
    path = tmp_path / name
    path.write_text("".join(json.dumps(o) + "\n" if not isinstance(o, str) else o for o in objs))
    return path


def test_episode_reader_dedupes_and_keeps_times(tmp_path):
    write(tmp_path, episode())
    (ep,) = read_episodes(tmp_path, "train", DropCounts())
    assert [f.t for f in ep.frames] == [0.0, 6.0]
    assert [f.frame_id for f in ep.frames] == ["0", "3"]
    (q,) = ep.questions
    assert (q.answer, q.type, q.frame_ids) == ("fridge", "Interaction", ["0", "3"])


@pytest.mark.parametrize(
    "line, message",
    [
        ("{not json\n", r"train.jsonl:1: malformed JSON"),
        (episode(frames=[]), "episode kitchen-1 has no frames"),
        ({"frames": [{"t": 0}]}, "missing field 'episode_id'"),
        (episode(frames=[{"t": "a"}]), r"frame 0: field 't' must be a number"),
        (episode(frames=[{"t": 0, "nodes": [{"id": "p"}]}]), "every node needs 'id' and 'label'"),
        (
            episode(
                frames=[
                    {
                        "t": 0,
                        "nodes": [{"id": "p", "label": "person"}],
                        "edges": [{"source": "p", "target": "x", "label": "on"}],
                    }
                ]
            ),
            "unknown node 'x'",
        ),
        (episode(frames=[{"t": 1, "nodes": []}, {"t": 0, "nodes": []}]), "'t' must increase"),
        (episode(qa=[{"answer": "x"}]), r"qa 0: missing field 'question'"),
    ],
)
def test_episode_reader_bad_lines_name_file_line_and_field(tmp_path, line, message):
    write(tmp_path, line)
    with pytest.raises(DataError, match=message):
        list(read_episodes(tmp_path, "train", DropCounts()))


def test_empty_file_and_missing_split(tmp_path):
    write(tmp_path, "\n")
    with pytest.raises(DataError, match="train.jsonl is empty"):
        list(read_episodes(tmp_path, "train", DropCounts()))
    with pytest.raises(DataError, match="no episode files for split 'val'"):
        list(read_episodes(tmp_path, "val", DropCounts()))


def test_duplicate_episode_ids_are_refused(tmp_path):
    write(tmp_path, episode(), episode())
    with pytest.raises(DataError, match="train.jsonl:2: episode id 'kitchen-1' appears twice"):
        list(read_episodes(tmp_path, "train", DropCounts()))


def test_an_episode_written_by_hand_across_lines_is_read_as_one_json_document(tmp_path):
    """A pretty-printed object, or an array of them, is read whole; its errors name the line and
    column of the document, or the record."""
    (tmp_path / "train.jsonl").write_text(json.dumps(episode(), indent=2))
    (ep,) = read_episodes(tmp_path, "train", DropCounts())
    assert (ep.episode_id, [f.t for f in ep.frames]) == ("kitchen-1", [0.0, 6.0])

    (tmp_path / "train.jsonl").write_text(json.dumps([episode(), episode(episode_id="kitchen-2")], indent=2))
    assert [e.episode_id for e in read_episodes(tmp_path, "train", DropCounts())] == ["kitchen-1", "kitchen-2"]

    (tmp_path / "train.jsonl").write_text(json.dumps([episode(), episode(frames=[])], indent=2))
    with pytest.raises(DataError, match=r"train.jsonl: record 2: episode kitchen-1 has no frames"):
        list(read_episodes(tmp_path, "train", DropCounts()))

    (tmp_path / "train.jsonl").write_text('{\n  "episode_id": "kitchen-1",\n  "frames": [,]\n}\n')
    with pytest.raises(DataError, match=r"train.jsonl: malformed JSON at line 3 column 14: Expecting value$"):
        list(read_episodes(tmp_path, "train", DropCounts()))


def test_a_jsonl_record_that_goes_on_past_its_line_is_refused_naming_the_line(tmp_path):
    write(tmp_path, episode(), '{"episode_id": "kitchen-2",\n', '"frames": []}\n')
    with pytest.raises(DataError, match=r"train.jsonl:2: malformed JSON .*\(a record of a JSONL file is one line\)$"):
        list(read_episodes(tmp_path, "train", DropCounts()))
