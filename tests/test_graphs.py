import pytest

from dygenc.data.graphs import (
    DropCounts,
    Frame,
    Graph,
    GraphBuilder,
    Question,
    assemble_episode,
    edge_durations,
    normalize_answer,
    normalize_times,
    select_frames,
    textualize,
)
from dygenc.errors import DataError


def graph(edges, nodes=("person", "cup")):
    builder = GraphBuilder()
    for i, label in enumerate(nodes):
        builder.add_node(f"n{i}", label)
    for s, t, label in edges:
        builder.add_edge(f"n{s}", f"n{t}", label)
    return builder.build()


def test_builder_joins_labels_of_one_pair_in_arrival_order():
    g = graph([(0, 1, "holding"), (0, 1, "touching"), (0, 1, "holding")])
    assert g.edges == ((0, 1, "holding, touching"),)


def test_builder_orders_nodes_by_key_so_listing_order_does_not_matter():
    a, b = GraphBuilder(), GraphBuilder()
    for key, label in [("o10", "table"), ("o2", "cup"), ("o1", "person")]:
        a.add_node(key, label)
    for key, label in [("o1", "person"), ("o10", "table"), ("o2", "cup")]:
        b.add_node(key, label)
    a.add_edge("o1", "o2", "holding")
    b.add_edge("o1", "o2", "holding")
    assert a.build() == b.build()
    assert a.build().nodes == ("person", "cup", "table")  # o1 < o2 < o10 numerically


def test_builder_rejects_edges_to_unknown_nodes_and_relabelled_nodes():
    builder = GraphBuilder()
    builder.add_node("a", "person")
    with pytest.raises(DataError, match="unknown node 'b'"):
        builder.add_edge("a", "b", "holding")
    with pytest.raises(DataError, match="two labels"):
        builder.add_node("a", "cup")


def test_select_frames_drops_empty_and_consecutive_duplicates_but_keeps_times():
    g1, g2 = graph([(0, 1, "holding")]), graph([(0, 1, "touching")])
    empty = Graph((), ())
    frames = [
        Frame("1", 1, g1),
        Frame("2", 2, g1),
        Frame("3", 3, empty),
        Frame("5", 5, g1),
        Frame("8", 8, g2),
        Frame("9", 9, g1),
    ]
    counts = DropCounts()
    kept = select_frames(frames, counts)
    # the empty frame between two equal graphs is dropped, which makes frame 5 a duplicate too
    assert [f.frame_id for f in kept] == ["1", "8", "9"]
    assert [f.t for f in kept] == [1, 8, 9]
    assert (counts.frames_seen, counts.empty_frames, counts.duplicate_frames) == (6, 1, 2)


def test_edge_durations_are_the_runs_of_each_edges_action_and_pair_in_the_sequences_times():
    nodes = ("person", "cup", "shelf")
    frames = [
        Frame(str(k), t, graph(edges, nodes))
        for k, (t, edges) in enumerate(
            [
                (0.0, [(0, 1, "looking at, holding, take"), (0, 2, "behind")]),
                (0.2, [(0, 1, "not looking at, holding, take"), (0, 2, "in front of, tidy")]),
                (0.3, [(0, 1, "holding"), (0, 2, "touching, tidy")]),
                (0.7, [(0, 2, "touching, tidy")]),
                (1.0, [(0, 1, "holding, put")]),
            ]
        )
    ]
    runs = edge_durations(frames, [f.t for f in frames])
    # take lasts from 0.0 to 0.3, the first frame without it, though the rest of its label changes;
    # the person and the cup are joined from 0.0 until 0.7, where the cup is gone
    assert runs[0] == [pytest.approx((0.3, 0.0, 0.7)), (0.0, 0.0, 1.0)]
    assert runs[1] == [pytest.approx((0.3, 0.0, 0.7)), pytest.approx((0.8, 0.0, 1.0))]
    assert runs[2] == [pytest.approx((0.0, 0.0, 0.7)), pytest.approx((0.8, 0.0, 1.0))]
    # tidy lasts from 0.2 to the next frame without it; put is still going at the last frame
    assert runs[3] == [pytest.approx((0.8, 0.0, 1.0))]
    assert runs[4] == [pytest.approx((0.0, 1.0, 0.0))]
    # a run is a time: the same frames further apart last longer, whatever their number
    stretched = edge_durations(frames, [f.t * 0.5 for f in frames])
    assert stretched[0][0] == pytest.approx((0.15, 0.0, 0.35))


def test_normalize_times_maps_first_to_zero_last_to_one_and_single_to_zero():
    assert normalize_times([327, 337, 427]) == pytest.approx([0.0, 0.1, 1.0])
    assert normalize_times([5]) == [0.0]
    assert normalize_times([]) == []


def test_assemble_episode_selects_per_question_and_caps():
    g = [graph([(0, 1, f"r{i}")]) for i in range(4)]
    frames = [Frame(str(i), i, g[i]) for i in range(4)]
    q_all = Question("a", "all frames?")
    q_two = Question("b", "two frames?", frame_ids=["1", "3"])
    counts = DropCounts()
    episode = assemble_episode("e", frames, [q_all, q_two], counts, max_graphs=3)
    assert [q.question_id for q in episode.questions] == ["b"]  # q_all has 4 > 3 graphs
    assert counts.questions_over_cap == 1
    assert [f.frame_id for f in episode.frames] == ["1", "3"]  # only frames some question uses
    with pytest.raises(DataError, match="does not hold"):
        assemble_episode("e", frames, [Question("c", "?", frame_ids=["7"])], DropCounts())


def test_normalize_answer():
    assert normalize_answer("The closet/cabinet.") == "closet/cabinet"
    assert normalize_answer("Put down the Book!") == "put down book"
    assert normalize_answer("theater") == "theater"


def test_textualize_uses_the_authors_format():
    text = textualize(graph([(0, 1, "holding")]), 3)
    assert text == "Start of graph 3\nNodes:\n0: person, 1: cup\nEdges:\n0 holding 1\nEnd of graph 3"


def test_answer_phrases_are_what_answers_put_before_a_label_most_frequent_first():
    from dygenc.data.graphs import answer_phrases

    answers = [
        ("put down cup/glass/bottle", ["cup", "cup/glass/bottle"]),  # the longest label that ends the answer
        ("put down book", ["book"]),
        ("threw book", ["book", "towel"]),
        ("book", ["book"]),  # the label alone: no phrase
        ("ran away", ["book"]),  # no label at the end
    ]
    assert answer_phrases(answers) == ["put down", "threw"]
    assert answer_phrases(answers, limit=1) == ["put down"]


def test_relation_labels_are_the_edge_labels_no_answer_names_as_its_action():
    from dygenc.data.graphs import Frame, relation_labels, verb_lemmas

    assert verb_lemmas("took") == ("take",) and "lie" in verb_lemmas("lay") and verb_lemmas("the") == ()
    took = [Frame("1", 0.0, Graph(("person", "cup", "table"), ((0, 1, "holding, take"), (1, 2, "on"))))]
    sat = [Frame("2", 0.0, Graph(("person", "chair"), ((0, 1, "sitting_on, sit"), (0, 1, "near"))))]
    questions = [("Took the cup.", took), ("Sat on the chair.", sat), ("The table.", took), (None, sat)]
    assert relation_labels(questions) == ["holding", "near", "on", "sitting_on"]
    # an edge label no answer names stays a relation, whatever it looks like
    assert relation_labels([("The cup.", took)]) == ["holding", "on", "take"]


def test_label_free_answers_are_the_answers_naming_no_label_of_their_episode():
    from dygenc.data.graphs import label_free_answers

    answers = [("Yes", ["cup"]), ("yes.", ["box"]), ("Before", ["cup"]), ("The cup.", ["cup"]), ("", ["cup"])]
    assert label_free_answers(answers) == ["yes", "before"]
    assert label_free_answers([("took the cup", ["cup"])]) == [] and label_free_answers(answers, limit=1) == ["yes"]
