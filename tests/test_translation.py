import dataclasses

import numpy as np
import pytest

from dygenc.data.embeddings import Embedder
from dygenc.data.graphs import Frame, Graph, Question, base_action, inflect_like, label_contexts
from dygenc.data.shards import QuestionSample
from dygenc.params import TranslationParams
from dygenc.translation import Translation, Translator, Vocabulary, pair_greedily

RELATIONS = ["holding", "near", "drinking_from", "touching"]
# what a model's config records of its training labels (``object_contexts``, ``action_contexts``)
OBJECTS = {
    "cup": ["drink", "drinking_from", "holding", "near", "take"],
    "table": ["near", "touching", "wash"],
    "book": ["holding", "near", "take"],
    "door": ["near", "open"],
}
ACTIONS = {
    "drink": ["cup", "drinking_from", "holding"],
    "take": ["book", "cup", "holding"],
    "wash": ["table", "touching"],
    "open": ["door", "near"],
}


@pytest.fixture(scope="module")
def embedder(tmp_path_factory):
    return Embedder("sentence-transformers/all-MiniLM-L6-v2", "float64", tmp_path_factory.mktemp("cache"))


def translator(embedder, objects=True, actions=True, weight=1.0, config=None, choices=True, inflected=True):
    params = TranslationParams(
        inflected_actions=inflected, objects=objects, actions=actions, context_weight=weight, choices=choices
    )
    vocabulary = {"object_contexts": OBJECTS, "action_contexts": ACTIONS, "relation_labels": RELATIONS}
    return Translator.for_model(embedder, params, vocabulary if config is None else config)


def wiping() -> QuestionSample:
    """A person wipes a whiteboard, then sips from a mug beside a book: two unseen objects, two
    unseen actions, one known object."""
    nodes = ("person", "whiteboard", "mug", "book")
    frames = [
        Frame("0", 0.0, Graph(nodes, ((0, 1, "touching, wipe"), (0, 3, "near")))),
        Frame("1", 1.0, Graph(nodes, ((0, 2, "holding, drinking_from, sip"), (0, 3, "near")))),
    ]
    q = Question(
        "q0",
        "What did the person do after they wiped the whiteboard?",
        "Sipped from the mug.",
        choices=["Sipped from the mug.", "Wiped the book."],
    )
    return QuestionSample("e0", q, frames, [0.0, 1.0], [np.zeros((4, 2), dtype=np.float32)] * 2)


def test_label_contexts_say_what_each_label_is_seen_with_on_the_persons_edges():
    objects, actions = label_contexts(wiping().frames, RELATIONS)
    assert objects == {
        "whiteboard": {"touching", "wipe"},
        "book": {"near"},
        "mug": {"holding", "drinking_from", "sip"},
    }
    assert actions == {"wipe": {"whiteboard", "touching"}, "sip": {"mug", "holding", "drinking_from"}}


def test_greedy_pairs_take_the_most_similar_pair_first_and_each_side_once():
    similarity = np.array([[0.9, 0.8], [0.95, 0.1], [0.2, 0.3]])
    assert pair_greedily(similarity) == [(1, 0), (0, 1)]
    # columns of one group (training actions of one verb) count as one column
    similarity = np.array([[0.9, 0.8, 0.1], [0.85, 0.7, 0.2]])
    assert pair_greedily(similarity) == [(0, 0), (1, 1)]
    assert pair_greedily(similarity, ["turn", "turn", "take"]) == [(0, 0), (1, 2)]


def test_no_two_unseen_actions_take_one_verb_nor_the_verb_of_an_action_the_episode_keeps(embedder):
    """*plug in* and *repair* would both take a *turn* (*turn on*, *turn*): the answer's verb could
    not tell back which; nor may an unseen action take a verb the episode's own *open* has."""
    vocabulary = {
        "object_contexts": {**OBJECTS, "lamp": ["near", "turn on", "turn"]},
        "action_contexts": {
            **ACTIONS,
            "turn on": ["lamp", "touching"],
            "turn": ["lamp", "touching"],
            "open up": ["door"],
        },
        "relation_labels": RELATIONS,
    }
    nodes = ("person", "lamp", "door")
    frames = [
        Frame("0", 0.0, Graph(nodes, ((0, 1, "touching, plug in"), (0, 2, "open")))),
        Frame("1", 1.0, Graph(nodes, ((0, 1, "touching, repair"), (0, 2, "open up now")))),
    ]
    actions = translator(embedder, config=vocabulary).translation(frames).actions
    verbs = [known.split()[0] for known in actions.values()]
    assert set(actions) == {"plug in", "repair", "open up now"}
    assert len(verbs) == len(set(verbs)) and "open" not in verbs


def test_an_unseen_particle_verb_is_renamed_whole_in_the_texts():
    from dygenc.data.graphs import rename_text
    from dygenc.data.renaming import renamed_words

    words = renamed_words({"extension cord": "bag"}, {"plug in": "turn on"}, whole_actions=True)
    assert rename_text("Right after plugging in the extension cord?", words) == "Right after turning on the bag?"
    assert rename_text("Did they plug in the extension cord?", words) == "Did they turn on the bag?"
    assert rename_text("They plugged the extension cord in.", words) == "They turned the bag in."
    # renaming (training augmentation) changes the verb alone: the text's particle stays, as on the edge
    assert rename_text("Plugging in the cord.", renamed_words({}, {"plug in": "grab"})) == "Grabbing in the cord."


def test_what_every_label_is_seen_with_weighs_nothing_and_a_rare_item_much():
    vocabulary = Vocabulary(OBJECTS)
    assert vocabulary.weight("near") < vocabulary.weight("drinking_from")
    assert vocabulary.fit({"drinking_from", "holding"}, "cup") == 1.0
    assert vocabulary.fit({"drinking_from", "holding"}, "book") < 0.5
    assert vocabulary.fit(set(), "cup") == 0.0


def test_unseen_labels_take_distinct_free_training_labels_and_known_ones_stay(embedder):
    translation = translator(embedder).translation(wiping().frames)
    # the mug is drunk from and held, as only the cup was in training; the whiteboard is touched
    # and wiped, as the table was washed; the book is known (and so no unseen label becomes it)
    assert translation.objects == {"mug": "cup", "whiteboard": "table"}
    assert translation.actions == {"sip": "drink", "wipe": "wash"}


def test_what_a_label_is_seen_with_decides_where_the_words_alone_would_not(embedder):
    nodes = ("person", "cup")
    frames = [Frame("0", 0.0, Graph(nodes, ((0, 1, "holding, drinking_from, kick"),)))]
    assert translator(embedder).translation(frames).actions == {"kick": "drink"}


def test_a_translated_question_is_asked_in_training_labels_whole(embedder):
    sample = wiping()
    (asked,), (translation,) = translator(embedder)([sample])
    assert [f.graph.nodes for f in asked.frames] == [("person", "table", "cup", "book")] * 2
    assert asked.frames[0].graph.edges == ((0, 1, "touching, wash"), (0, 3, "near"))
    assert asked.frames[1].graph.edges == ((0, 2, "holding, drinking_from, drink"), (0, 3, "near"))
    assert asked.question.question == "What did the person do after they washed the table?"
    assert asked.question.choices == ["Drank from the cup.", "Washed the book."]
    assert sample.question.question.endswith("wiped the whiteboard?")  # the episode's own is untouched
    assert translation.label("cup") == "mug" and translation.label("book") == "book"
    assert translation.kept == {"book"}  # the episode's labels left as they are
    assert translation.action("wash") == "wipe" and translation.action("take") == "take"


def test_choices_naming_what_the_episode_lacks_are_asked_in_free_training_labels_too(embedder):
    """A distractor's unseen object or verb would stay an unseen word beside a right choice in
    training words (a cue); it takes a training label the episode's translation leaves free, and
    the episode's own translation does not change."""
    sample = wiping()
    choices = ["Sipped from the mug.", "The kettle.", "Polished the book.", "The book.", "Took the mug."]
    sample = dataclasses.replace(sample, question=dataclasses.replace(sample.question, choices=choices))
    (asked,), (translation,) = translator(embedder)([sample])
    assert translation.objects == {"mug": "cup", "whiteboard": "table"}  # as without the choices
    assert translation.actions == {"sip": "drink", "wipe": "wash"}
    # free: neither the episode's labels (book) nor what its translation took (cup, table; drink, wash)
    assert translation.choice_objects == {"kettle": "door"}
    assert set(translation.choice_actions) == {"polish"} and translation.choice_actions["polish"] in {"take", "open"}
    polished = inflect_like(translation.choice_actions["polish"], "polished").capitalize()
    assert asked.question.choices == [
        "Drank from the cup.",
        "The door.",
        f"{polished} the book.",
        "The book.",
        "Took the cup.",
    ]
    # greedy answers are told back through the episode's translation alone
    assert translation.restore("The door.", "door") == "The door."
    off = translator(embedder, choices=False).translation(sample.frames, choices)
    assert off.objects == translation.objects and not off.choice_objects and not off.choice_actions


def test_an_answer_in_training_labels_is_told_in_the_episodes_own():
    translation = Translation({"mug": "cup", "whiteboard": "table"}, {"sip": "drink", "switch on": "turn"})
    assert translation.restore("Drank the cup.", "cup") == "Sipped the mug."
    assert translation.restore("drank from cup", "cup") == "sipped mug"  # the generated particle goes
    assert translation.restore("Turned on the table.", "table") == "Switched on the whiteboard."
    assert translation.restore("The cup.", "cup") == "The mug."
    assert translation.restore("Took the book.", "book") == "Took the book."  # a known verb and object stay
    assert translation.restore("drank", None) == "sipped"
    # a label of the episode's own that holds a renamed label stays whole
    beside = Translation({"tote": "bag"}, {}, kept=frozenset({"canvas bag"}))
    assert beside.restore("opening a canvas bag", "canvas bag") == "opening a canvas bag"
    assert beside.restore("opening a bag", "bag") == "opening a tote"


def test_an_edge_written_as_an_inflected_verb_is_an_action_in_its_base_form_unless_a_training_relation():
    relations = [*RELATIONS, "sitting on"]
    assert base_action("opening", relations) == "open"
    assert base_action("picks up", relations) == "pick up"
    assert base_action("Putting down", relations) == "put down"
    assert base_action("closed", relations) == "close"
    # training relations, actions already in the base form, relations that are no verb form
    for label in ("holding", "sitting on", "open", "turn on", "near", "in_front_of", "behind"):
        assert base_action(label, relations) is None, label
    # a participle before a word that is no particle is a relation (*covered by*, *opening now*)
    assert base_action("covered by", relations) is None and base_action("opening now", relations) is None


def test_a_scene_written_in_inflected_verbs_is_asked_in_the_training_actions(embedder):
    """A person writes *opening*, *taking* and *reading* where training edges carry *open*, *take*:
    the first two are training actions once read in the base form, the third a verb that is not and
    is translated as any unseen action; *holding* is a training relation and stays."""
    nodes = ("person", "door", "book")
    frames = [
        Frame("0", 0.0, Graph(nodes, ((0, 1, "opening"),))),
        Frame("1", 1.0, Graph(nodes, ((0, 2, "holding, taking"),))),
        Frame("2", 2.0, Graph(nodes, ((0, 2, "holding, reading"),))),
    ]
    q = Question("q0", "What did they do after opening the door?", "Took the book.")
    sample = QuestionSample("e0", q, frames, [0.0, 0.5, 1.0], [np.zeros((3, 2), dtype=np.float32)] * 3)
    (asked,), (translation,) = translator(embedder)([sample])
    assert translation.inflected == {"opening": "open", "reading": "read", "taking": "take"}
    assert set(translation.actions) == {"read"} and translation.actions["read"] in ACTIONS
    known = translation.actions["read"]
    assert [f.graph.edges for f in asked.frames] == [
        ((0, 1, "open"),),
        ((0, 2, "holding, take"),),
        ((0, 2, f"holding, {known}"),),
    ]
    assert asked.question.question == q.question  # the question's own words are the verbs' forms already
    # the explanation names the action as the episode's edges write it; an answer is told in its verbs
    assert translation.action("open") == "opening" and translation.action(known) == "reading"
    assert translation.restore(f"{inflect_like(known, 'took').capitalize()} the book.", "book") == "Read the book."
    # switched off, the inflected labels stay relations the model never saw
    off = translator(embedder, inflected=False).translation(frames)
    assert not off.inflected and set(off.actions) == set()


def test_switched_off_it_leaves_the_episode_as_it_is(embedder):
    sample = wiping()
    off = translator(embedder, objects=False, actions=False, inflected=False)
    assert not off
    (asked,), (translation,) = off([sample])
    assert asked is sample and not translation
    objects_only = translator(embedder, actions=False).translation(sample.frames)
    assert objects_only.objects and not objects_only.actions


def test_renaming_a_sample_renames_labels_whole_words_and_every_form_of_a_verb():
    from dygenc.data.graphs import rename_text
    from dygenc.data.renaming import rename_sample

    sample = wiping()
    renamed = rename_sample(sample, {"book": "box"}, {"sip": "drink"}, whole_actions=True)
    assert renamed.frames[0].graph.nodes == ("person", "whiteboard", "mug", "box")
    assert renamed.frames[1].graph.edges[0] == (0, 2, "holding, drinking_from, drink")
    assert renamed.question.answer == "Drank from the mug."  # the past of sip becomes the past of drink
    assert renamed.question.choices == ["Drank from the mug.", "Wiped the box."]
    assert renamed.lap_pe is sample.lap_pe and renamed.t_norm == sample.t_norm  # structure and times kept
    assert rename_text("The booklet and the book.", {"book": "box"}) == "The booklet and the box."
