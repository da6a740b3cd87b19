import pytest

from dygenc.data.embeddings import Embedder
from dygenc.data.graphs import Frame, Graph, episode_labels
from dygenc.grounding import Grounder, object_slots
from dygenc.params import GroundingParams


@pytest.fixture(scope="module")
def embedder(tmp_path_factory):
    return Embedder("sentence-transformers/all-MiniLM-L6-v2", "float64", tmp_path_factory.mktemp("cache"))


def test_object_slots_are_the_final_word_runs():
    assert object_slots("The box.") == [("", "The box"), ("The", "box")]
    assert object_slots("took paper/notebook") == [("", "took paper/notebook"), ("took", "paper/notebook")]
    assert object_slots("put the cup on the table!")[-2:] == [
        ("put the cup on", "the table"),
        ("put the cup on the", "table"),
    ]
    assert len(object_slots("put the cup on the table!")) == 4 and object_slots("") == []


def test_episode_labels_leave_out_the_person_and_repeats():
    frames = [
        Frame("1", 0.0, Graph(("person", "kettle", "stove"), ((0, 1, "holding"),))),
        Frame("2", 1.0, Graph(("person", "stove", "marker"), ())),
    ]
    assert episode_labels(frames) == ["kettle", "stove", "marker"]


def test_an_answer_outside_the_episode_is_mapped_to_its_nearest_label(embedder):
    grounder = Grounder(embedder, GroundingParams(enabled=True, min_similarity=0.3, pointer_weight=0.0))
    labels = ["washcloth", "screwdriver", "whiteboard"]
    answers = ["Took the towel.", "took towel", "The washcloth.", "rinsed washcloth", "The galaxy."]
    near, bare, exact, verb_phrase, far = grounder.match(answers, [labels] * 5)
    assert near.label == "washcloth" and not near.exact and near.similarity >= 0.3
    assert grounder.ground(answers[0], near) == "Took the washcloth."
    assert grounder.ground(answers[1], bare) == "took washcloth"  # the verb stays
    # an answer that names a label of its episode is left as generated, verb and all
    assert exact.exact and grounder.ground(answers[2], exact) == "The washcloth."
    assert verb_phrase.exact and grounder.ground(answers[3], verb_phrase) == "rinsed washcloth"
    # below the threshold the answer stays as generated
    strict = Grounder(embedder, GroundingParams(enabled=True, min_similarity=0.99, pointer_weight=0.0))
    assert strict.ground(answers[4], far) == "The galaxy."
    assert grounder.match(["The box."], [[]]) == [None]


def test_a_located_match_names_the_frames_and_node_ids(embedder):
    frames = [
        Frame("000010", 0.0, Graph(("person", "kettle"), ((0, 1, "holding"),))),
        Frame("000020", 1.0, Graph(("person", "stove", "kettle"), ((2, 1, "on"),))),
        Frame("000030", 2.0, Graph(("person", "stove"), ())),
    ]
    (match,) = Grounder(embedder, GroundingParams(True, 0.3, 0.0)).match(["The teapot."], [episode_labels(frames)])
    located = match.located(frames)
    assert located["label"] == "kettle"
    assert located["frames"] == ["000010", "000020"] and located["node_ids"] == {"000010": 1, "000020": 2}


def test_the_graph_paths_pointer_chooses_the_label_its_attention_found(embedder):
    """Text similarity alone maps *towel* to *washcloth*; node attention that falls on the
    screwdriver outvotes it at pointer weight 10, not at weight 0; an exact answer stays exact."""
    labels = ["washcloth", "screwdriver", "whiteboard"]
    attention = [{"washcloth": 0.1, "screwdriver": 0.6, "whiteboard": 0.05}]
    text_only = Grounder(embedder, GroundingParams(enabled=True, min_similarity=0.3, pointer_weight=0.0))
    pointer = Grounder(embedder, GroundingParams(enabled=True, min_similarity=0.3, pointer_weight=10.0))
    (plain,) = text_only.match(["took towel"], [labels], attention)
    (pointed,) = pointer.match(["took towel"], [labels], attention)
    assert plain.label == "washcloth" and pointed.label == "screwdriver"
    assert pointer.ground("took towel", pointed) == "took screwdriver"
    # the text cosine of the label it chose, and the nearest label's, which min_similarity gates
    assert pointed.similarity < plain.similarity and pointed.closest == pytest.approx(plain.similarity)
    strict = Grounder(embedder, GroundingParams(enabled=True, min_similarity=0.99, pointer_weight=10.0))
    (far,) = strict.match(["The galaxy."], [labels], attention)
    assert far.label == "screwdriver" and strict.ground("The galaxy.", far) == "The galaxy."  # names no object
    (unpointed,) = pointer.match(["took towel"], [labels])  # no attention given: text alone
    assert unpointed.label == "washcloth"
    (exact,) = pointer.match(["The whiteboard."], [labels], attention)
    assert exact.exact and exact.label == "whiteboard"
