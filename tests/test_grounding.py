import dataclasses

import pytest

from dygenc.data.embeddings import Embedder
from dygenc.data.graphs import Frame, Graph, action_edges, episode_labels, inflect_like, names_action
from dygenc.grounding import Grounder, LabelAttention, names_plural, object_slots
from dygenc.params import GroundingParams


@pytest.fixture(scope="module")
def embedder(tmp_path_factory):
    return Embedder("sentence-transformers/all-MiniLM-L6-v2", "float64", tmp_path_factory.mktemp("cache"))


def test_object_slots_are_the_final_word_runs():
    assert object_slots("The box.") == [("", "The box"), ("The", "box")]
    assert object_slots("took paper/notebook") == [("", "took paper/notebook"), ("took", "paper/notebook")]
    # a run whose second word is an article is a verb or a preposition and its object, not an object
    assert object_slots("put the cup on the table!") == [
        ("put the", "cup on the table"),
        ("put the cup on", "the table"),
        ("put the cup on the", "table"),
    ]
    assert object_slots("refrigerating a cup") == [("refrigerating", "a cup"), ("refrigerating a", "cup")]
    assert [run for _, run in object_slots("holding a crate with a lid")] == ["crate with a lid", "a lid", "lid"]
    assert object_slots("washing machine") == [("", "washing machine"), ("washing", "machine")]
    assert object_slots("") == []


def test_episode_labels_leave_out_the_person_and_repeats():
    frames = [
        Frame("1", 0.0, Graph(("person", "kettle", "stove"), ((0, 1, "holding"),))),
        Frame("2", 1.0, Graph(("person", "stove", "marker"), ())),
    ]
    assert episode_labels(frames) == ["kettle", "stove", "marker"]


RELATIONS = ["near", "holding"]


def test_an_answer_outside_the_episode_is_mapped_to_its_nearest_label(embedder):
    grounder = Grounder(
        embedder,
        GroundingParams(
            enabled=True, min_similarity=0.3, pointer_weight=0.0, actions=True, absent_labels=True, copy_weight=0.0
        ),
        RELATIONS,
    )
    labels = ["washcloth", "screwdriver", "whiteboard"]
    answers = ["Took the towel.", "took towel", "The washcloth.", "rinsed washcloth", "The galaxy."]
    near, bare, exact, verb_phrase, far = grounder.match(answers, [labels] * 5)
    assert near.label == "washcloth" and not near.exact and near.similarity >= 0.3
    assert grounder.ground_object(answers[0], near) == "Took the washcloth."
    assert grounder.ground_object(answers[1], bare) == "took washcloth"  # the verb stays
    # an answer that names a label of its episode is left as generated, verb and all
    assert exact.exact and grounder.ground_object(answers[2], exact) == "The washcloth."
    assert verb_phrase.exact and grounder.ground_object(answers[3], verb_phrase) == "rinsed washcloth"
    # below the threshold the answer stays as generated
    strict = Grounder(
        embedder,
        GroundingParams(
            enabled=True, min_similarity=0.99, pointer_weight=0.0, actions=True, absent_labels=True, copy_weight=0.0
        ),
        RELATIONS,
    )
    assert strict.ground_object(answers[4], far) == "The galaxy."
    assert grounder.match(["The box."], [[]]) == [None]


def test_a_training_label_the_episode_lacks_is_always_grounded(embedder):
    """*The light.* is far from every label of a garden episode: below min_similarity it stays as
    generated, unless the model was trained on *light* (a word of its own world, so not an answer
    about this one) and the question does not name it; with absent_labels off it stays again."""
    labels = ["watering can", "flower bed", "rake"]
    params = GroundingParams(
        enabled=True, min_similarity=0.99, pointer_weight=0.0, actions=True, absent_labels=True, copy_weight=0.0
    )
    untrained = Grounder(embedder, params, RELATIONS)
    trained = Grounder(embedder, params, RELATIONS, training_labels=["light", "cup"])
    off = Grounder(embedder, dataclasses.replace(params, absent_labels=False), RELATIONS, training_labels=["light"])
    answer, question = "Turned on the light.", "What did they do first?"
    (unknown,) = untrained.match([answer], [labels], questions=[question])
    assert not unknown.absent and untrained.ground_object(answer, unknown) == answer
    (absent,) = trained.match([answer], [labels], questions=[question])
    assert absent.absent and absent.closest < 0.99
    assert trained.ground_object(answer, absent) == f"Turned on the {absent.label}."
    assert off.ground_object(answer, off.match([answer], [labels], questions=[question])[0]) == answer
    # a label the question asks about keeps its place in the answer
    (asked,) = trained.match([answer], [labels], questions=["Did they turn on the light or the rake?"])
    assert not asked.absent and trained.ground_object(answer, asked) == answer


def test_a_located_match_names_the_frames_and_node_ids(embedder):
    frames = [
        Frame("000010", 0.0, Graph(("person", "kettle"), ((0, 1, "holding"),))),
        Frame("000020", 1.0, Graph(("person", "stove", "kettle"), ((2, 1, "on"),))),
        Frame("000030", 2.0, Graph(("person", "stove"), ())),
    ]
    (match,) = Grounder(embedder, GroundingParams(True, 0.3, 0.0, True, True, 0.0), RELATIONS).match(
        ["The teapot."], [episode_labels(frames)]
    )
    located = match.located(frames)
    assert located["label"] == "kettle"
    assert located["frames"] == ["000010", "000020"] and located["node_ids"] == {"000010": 1, "000020": 2}


def test_the_graph_paths_pointer_chooses_the_label_its_attention_found(embedder):
    """Text similarity alone maps *towel* to *washcloth*; node attention that falls on the
    screwdriver outvotes it at pointer weight 10, not at weight 0; an exact answer stays exact."""
    labels = ["washcloth", "screwdriver", "whiteboard"]
    attention = [LabelAttention({"washcloth": {0: 0.1}, "screwdriver": {0: 0.4, 1: 0.2}, "whiteboard": {1: 0.05}})]
    text_only = Grounder(
        embedder,
        GroundingParams(
            enabled=True, min_similarity=0.3, pointer_weight=0.0, actions=True, absent_labels=True, copy_weight=0.0
        ),
        RELATIONS,
    )
    pointer = Grounder(
        embedder,
        GroundingParams(
            enabled=True, min_similarity=0.3, pointer_weight=10.0, actions=True, absent_labels=True, copy_weight=0.0
        ),
        RELATIONS,
    )
    (plain,) = text_only.match(["took towel"], [labels], attention)
    (pointed,) = pointer.match(["took towel"], [labels], attention)
    assert plain.label == "washcloth" and pointed.label == "screwdriver"
    assert pointer.ground_object("took towel", pointed) == "took screwdriver"
    # the text cosine of the label it chose, and the nearest label's, which min_similarity gates
    assert pointed.similarity < plain.similarity and pointed.closest == pytest.approx(plain.similarity)
    strict = Grounder(
        embedder,
        GroundingParams(
            enabled=True, min_similarity=0.99, pointer_weight=10.0, actions=True, absent_labels=True, copy_weight=0.0
        ),
        RELATIONS,
    )
    (far,) = strict.match(["The galaxy."], [labels], attention)
    assert far.label == "screwdriver" and strict.ground_object("The galaxy.", far) == "The galaxy."  # names no object
    (unpointed,) = pointer.match(["took towel"], [labels])  # no attention given: text alone
    assert unpointed.label == "washcloth"
    (exact,) = pointer.match(["The whiteboard."], [labels], attention)
    assert exact.exact and exact.label == "whiteboard"


def test_an_action_is_an_edge_label_in_a_verbs_base_form_that_no_training_answer_named_a_relation():
    relations = {"near", "holding"}
    assert names_action("cut", relations) and names_action("switch on", relations) and names_action("Hide", ())
    assert not names_action("near", relations)  # a verb, but a relation in training
    assert not names_action("holding", ()) and not names_action("in_front_of", ()) and not names_action("on", ())
    assert not names_action("", ())


def test_an_action_takes_the_generated_verbs_inflection():
    assert inflect_like("hide", "held") == "hid" and inflect_like("cut", "held") == "cut"
    assert inflect_like("switch on", "turned") == "switched on" and inflect_like("scrub", "washed") == "scrubbed"
    assert inflect_like("grip", "hold") == "grip" and inflect_like("bite", "ate") == "bit"
    assert inflect_like("shake", "taken") == "shaken"
    assert inflect_like("set down", "put") == "set down" and inflect_like("seal", "put") == "sealed"  # the past


ACTION_FRAMES = [
    Frame("10", 0.0, Graph(("person", "pillow", "lamp"), ((0, 1, "holding, cut"), (0, 2, "near")))),
    Frame("20", 1.0, Graph(("person", "pillow"), ((0, 1, "holding"),))),
    Frame("30", 2.0, Graph(("person", "lamp", "pillow"), ((0, 1, "switch on"), (0, 2, "hide")))),
]


def test_the_action_edges_of_an_episode_and_of_one_node(embedder):
    assert action_edges(ACTION_FRAMES, {"near", "holding"}) == [(0, "cut"), (2, "switch on"), (2, "hide")]
    assert action_edges(ACTION_FRAMES, {"near", "holding"}, "pillow") == [(0, "cut"), (2, "hide")]
    assert action_edges(ACTION_FRAMES, set(), "lamp") == [(0, "near"), (2, "switch on")]


def test_an_answers_verb_that_no_action_of_the_episode_has_takes_the_action_on_its_nodes_edge(embedder):
    """The model wrote a training verb (*held*, *tidied up*, *turned on*) for actions it never saw:
    the verb becomes the action on the edge to the node the answer names, inflected alike, from the
    frame the pointer weighs most for that node (the latest without it); a verb the episode has, an
    answer without a verb and a node without actions stay as they are."""
    grounder = Grounder(embedder, GroundingParams(True, 0.3, 1.0, True, True, 0.0), relations=RELATIONS)
    answers = ["Held the pillow.", "tidied up pillow", "Turned on the lamp.", "Cut the pillow.", "The pillow."]
    labels = [episode_labels(ACTION_FRAMES)] * len(answers)
    matches = grounder.match(answers, labels)
    early = LabelAttention({"pillow": {0: 0.5, 2: 0.1}, "lamp": {2: 0.2}})
    grounded = [grounder.ground(a, m, ACTION_FRAMES) for a, m in zip(answers, matches)]
    assert [g.generated for g in grounded] == answers
    assert [g.grounded for g in grounded] == [
        "Hid the pillow.",  # the latest of the pillow's actions
        "hid pillow",  # the generated particle goes with its verb
        "Switched on the lamp.",  # the action's own particle comes with it
        "Cut the pillow.",  # cut is an action of the episode: the model's choice stands
        "The pillow.",
    ]
    pointed = grounder.ground(answers[0], matches[0], ACTION_FRAMES, early)
    assert pointed.grounded == "Cut the pillow." and pointed.action.action == "cut" and pointed.action.frame == 0
    assert pointed.node == matches[0] and pointed.action.located(ACTION_FRAMES) == {"label": "cut", "frame_id": "10"}
    assert grounded[2].action.located(ACTION_FRAMES) == {"label": "switch on", "frame_id": "30"}
    assert grounded[3].action is None and grounded[4].action is None
    # off, answers keep their verbs
    off = Grounder(embedder, GroundingParams(True, 0.3, 1.0, False, True, 0.0), relations=RELATIONS)
    kept = off.ground(answers[0], matches[0], ACTION_FRAMES)
    assert (kept.grounded, kept.action) == ("Held the pillow.", None)
    # a node with no action edge (the lamp is only near in frame 10) keeps the verb
    only_near = ACTION_FRAMES[:1]
    (match,) = grounder.match(["Held the lamp."], [episode_labels(only_near)])
    kept = grounder.ground("Held the lamp.", match, only_near)
    assert (kept.grounded, kept.action) == ("Held the lamp.", None)


def test_an_answer_training_gave_without_a_label_is_never_grounded(embedder):
    """*before* is 0.33 from *book* by cosine, past the gate: a model whose training answered
    *before* without naming a label keeps it, and still grounds an answer naming an object."""
    params = GroundingParams(
        enabled=True, min_similarity=0.3, pointer_weight=0.0, actions=True, absent_labels=True, copy_weight=0.0
    )
    labels = [["book", "food"]] * 2
    plain = Grounder(embedder, params, RELATIONS)
    known = Grounder.for_model(
        embedder,
        params,
        {
            "relation_labels": RELATIONS,
            "label_free_answers": ["before", "yes"],
            "object_contexts": {},
            "answer_phrases": [],
        },
    )
    assert all(m is not None for m in plain.match(["Before.", "The novel."], labels))
    before, novel = known.match(["Before.", "The novel."], labels)
    assert before is None and known.ground("Before.", before).grounded == "Before."
    assert novel.label == "book" and known.ground_object("The novel.", novel) == "The book."


def test_a_grounded_verb_takes_its_training_particle_and_the_answer_keeps_its_article(embedder):
    """A one-word action grounded in place of a generated verb takes the particle the training
    answers give that form (*lay on* grounded to *sit* is *sat on*, *laying down* grounded to *put*
    is *putting down*; *threw* to *drink* is *drank from*); the article or *some* the answer put
    before its object stays when the object is replaced by the episode's label."""
    frames = [
        Frame("1", 0.0, Graph(("person", "sofa/couch", "food"), ((0, 1, "sit"), (0, 2, "put")))),
        Frame("2", 1.0, Graph(("person", "cup/glass/bottle", "phone/camera"), ((0, 1, "drink"), (0, 2, "near")))),
    ]
    phrases = ["sat on", "putting down a", "put down", "drank from", "drinking from a", "took", "watching a"]
    params = GroundingParams(True, 0.3, 0.0, True, True, 0.0)
    grounder = Grounder(embedder, params, RELATIONS, answer_phrases=phrases)
    answers = [
        "lay on sofa/couch",
        "laying down a food",
        "threw cup/glass/bottle",
        "watching a phone",
        "holding some food",
    ]
    matches = grounder.match(answers, [episode_labels(frames)] * len(answers))
    grounded = [grounder.ground(a, m, frames).grounded for a, m in zip(answers, matches)]
    assert grounded[:3] == ["sat on sofa/couch", "putting down a food", "drank from cup/glass/bottle"]
    assert grounded[3] == "watching a phone/camera"  # "near" is a relation: the verb stays
    assert grounded[4] == "putting down some food"
    # the article before a replaced object agrees with its label: "some" before a plural, "a" else
    replaced = ["taking a grocery", "taking some clothing", "putting down a clothing", "holding some boxes"]
    matched = grounder.match(replaced, [["groceries", "clothes"]] * 3 + [["box with a lid"]])
    grounded = [grounder.ground_object(a, m) for a, m in zip(replaced, matched)]
    assert grounded == [
        "taking some groceries",
        "taking some clothes",
        "putting down some clothes",
        "holding a box with a lid",
    ]
    assert names_plural("cup/glass/bottle") is False and names_plural("box with a lid") is False
    assert names_plural("clothes") and names_plural("hands") and not names_plural("glass")
    # without the training phrases the generated particle goes, as it always did
    bare = Grounder(embedder, params, RELATIONS)
    assert bare.ground(answers[0], matches[0], frames).grounded == "sat sofa/couch"


def test_an_action_phrase_keeps_its_verb_when_the_pointer_finds_another_label(embedder):
    """*refrigerating a cup* for *What did they do first?*, where the graph path attended to the
    refrigerator: the refrigerator replaces the phrase's object, not the whole phrase, so the verb
    is grounded in the refrigerator's action (an answer of the whole phrase replaced would be the
    object alone); text alone names the cup, and its action."""
    frames = [
        Frame("1", 0.0, Graph(("person", "refrigerator", "cup/glass/bottle"), ((0, 1, "open"),))),
        Frame("2", 1.0, Graph(("person", "cup/glass/bottle"), ((0, 1, "holding, take"),))),
    ]
    attention = LabelAttention({"refrigerator": {0: 0.6}, "cup/glass/bottle": {1: 0.2}})
    pointer = Grounder(embedder, GroundingParams(True, 0.3, 3.0, True, True, 0.0), RELATIONS)
    (match,) = pointer.match(["refrigerating a cup"], [episode_labels(frames)], [attention])
    assert match.label == "refrigerator" and match.before == "refrigerating a"
    assert pointer.ground("refrigerating a cup", match, frames, attention).grounded == "opening a refrigerator"
    text_only = Grounder(embedder, GroundingParams(True, 0.3, 0.0, True, True, 0.0), RELATIONS)
    (match,) = text_only.match(["refrigerating a cup"], [episode_labels(frames)])
    assert text_only.ground("refrigerating a cup", match, frames).grounded == "taking a cup/glass/bottle"
