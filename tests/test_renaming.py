import re
import shutil

import numpy as np
import pytest
import torch

from dygenc.data.graphs import Frame, Graph, Question, action_edges
from dygenc.data.renaming import LabelRenamer, draw_rename_words, is_verb, label_renamer, rename_sample
from dygenc.data.shards import QuestionSample, training_vocabulary
from dygenc.errors import ParamsError


def sample(episode: str = "e1", question_id: str = "q1") -> QuestionSample:
    frames = [
        Frame("1", 0.0, Graph(("person", "cup/glass/bottle", "table"), ((0, 1, "holding"), (1, 2, "on")))),
        Frame("2", 1.0, Graph(("person", "table", "door"), ((0, 2, "touching"),))),
    ]
    q = Question(
        question_id,
        "Which object did the person put down after they opened the door?",
        answer="cup/glass/bottle",
        type="Sequence",
        choices=["cup/glass/bottle", "table", "doorway", "box"],
    )
    pe = [np.zeros((3, 4), dtype=np.float32)] * 2
    return QuestionSample(episode, q, frames, [0.0, 1.0], pe)


def acted(episode: str = "e1") -> QuestionSample:
    frames = [
        Frame("1", 0.0, Graph(("person", "cup", "table"), ((0, 1, "holding, throw"), (1, 2, "on")))),
        Frame("2", 1.0, Graph(("person", "cup"), ((0, 1, "holding, put"),))),
    ]
    q = Question(
        "q1",
        "What happened after the person threw the cup?",
        answer="Put down the cup.",
        choices=["Put down the cup.", "Threw the cup.", "Throwing the cup."],
    )
    return QuestionSample(episode, q, frames, [0.0, 1.0], [np.zeros((3, 4), dtype=np.float32)] * 2)


def test_rename_words_avoid_every_word_the_given_texts_use():
    vocabulary = ["kettle", "marker", "the", "##ing", "box", "Table", "whiteboard", "door", "screwdriver", "a1b2"]
    words = draw_rename_words(vocabulary, ["Which object was held?", "The box.", "open the door"], 10)
    assert words == ["kettle", "marker", "screwdriver", "whiteboard"]  # alphabetic, lower case, 4-12 letters, unused
    assert draw_rename_words(vocabulary, [], 2) == draw_rename_words(vocabulary, [], 2)
    assert len(draw_rename_words(vocabulary, [], 2)) == 2


def test_a_renamed_question_is_consistent_across_graphs_question_answer_and_choices():
    mapping = {"cup/glass/bottle": "kettle", "table": "workbench", "door": "hatch"}
    original = sample()
    out = rename_sample(original, mapping, {})
    assert [f.graph.nodes for f in out.frames] == [("person", "kettle", "workbench"), ("person", "workbench", "hatch")]
    assert [f.graph.edges for f in out.frames] == [f.graph.edges for f in sample().frames]
    assert out.question.question == "Which object did the person put down after they opened the hatch?"
    assert out.question.answer == "kettle"
    assert out.question.choices == ["kettle", "workbench", "doorway", "box"]  # whole words only
    assert out.t_norm == original.t_norm and out.lap_pe is original.lap_pe


def test_a_renamed_action_takes_a_new_verb_on_its_edges_and_in_every_inflection_of_the_texts():
    out = rename_sample(acted(), {"cup": "zebra"}, {"throw": "picket", "put": "believe"})
    assert [f.graph.edges for f in out.frames] == [
        ((0, 1, "holding, picket"), (1, 2, "on")),
        ((0, 1, "holding, believe"),),
    ]
    assert out.question.question == "What happened after the person picketed the zebra?"
    # the particle stays; an ambiguous form (put: base, past, participle) takes the past, as grounding does
    assert out.question.answer == "Believed down the zebra."
    assert out.question.choices == ["Believed down the zebra.", "Picketed the zebra.", "Picketing the zebra."]
    assert is_verb("picket") and is_verb("believe") and not is_verb("zebra") and not is_verb("the")


def test_the_renamer_renames_an_episodes_actions_to_verbs_and_never_its_relations():
    np.random.seed(0)
    words = ["picket", "believe", "report", "admit", "select", "cheer", "zebra", "walrus", "kettle"]
    renamer = LabelRenamer(words, 0.0, 1.0, relations=["holding", "on"])
    assert renamer.verbs == words[:6]
    (out,) = renamer([acted()])
    labels = {p for f in out.frames for *_, label in f.graph.edges for p in label.split(", ")}
    assert {"holding", "on"} <= labels and labels - {"holding", "on"} <= set(renamer.verbs) and len(labels) == 4
    assert [f.graph.nodes for f in out.frames] == [f.graph.nodes for f in acted().frames]  # objects stay
    again, other = renamer([acted()])[0], LabelRenamer(words, 0.0, 1.0, ["holding", "on"], seed=1)([acted()])[0]
    assert (again.frames, again.question) == (out.frames, out.question) and other.frames != out.frames
    # an edge label the training answers never name as an action is a relation: it stays
    (unnamed,) = LabelRenamer(words, 0.0, 1.0, relations=["holding", "on", "throw"])([acted()])
    assert "throw" in unnamed.frames[0].graph.edges[0][2]
    assert label_renamer(words, "train", 0.0, 0.0, "emb") is None
    with pytest.raises(ParamsError, match="train.rename_actions=0.5 renames actions to the verbs .* none of the 2"):
        label_renamer(["zebra", "walrus"], "train", 0.0, 0.5, "emb")
    with pytest.raises(ParamsError, match="align.rename_actions=0.5 .* set embed.rename_words"):
        label_renamer([], "align", 0.0, 0.5, "emb")


def test_the_renamer_renames_whole_episodes_or_nothing():
    np.random.seed(0)
    words = [f"word{chr(97 + i)}" for i in range(20)]
    batch = [sample("e1", "q1"), sample("e1", "q2"), sample("e2", "q3")]
    out = LabelRenamer(words, 1.0, 0.0)(batch)
    first, second, third = ({n for f in s.frames for n in f.graph.nodes} for s in out)
    assert first == second and first - {"person"} <= set(words) and len(first) == 4  # person + 3 distinct words
    assert third - {"person"} <= set(words) and third != first  # another episode, another draw
    answer = out[0].question.answer
    assert answer in first and out[1].question.answer == answer
    # an episode renamed again takes the same words (its strings are embedded once), another seed others
    assert LabelRenamer(words, 1.0, 0.0)(batch) == out
    assert LabelRenamer(words, 1.0, 0.0, seed=1)(batch) != out
    assert LabelRenamer(words, 0.0, 0.0)(batch) == batch
    # an episode with more labels than words stays as it is
    assert LabelRenamer(words[:2], 1.0, 0.0)(batch) == batch


def test_shares_of_renamed_episodes_outside_0_to_1_are_refused():
    from conftest import project_params

    with pytest.raises(ParamsError, match=r"train.rename_objects is a share of episodes within \[0, 1\], got 1.5"):
        project_params(**{"train.rename_objects": 1.5}).validate()
    with pytest.raises(ParamsError, match=r"align.rename_actions .* got -0.1"):
        project_params(**{"align.rename_actions": -0.1}).validate()


def test_embed_draws_rename_words_the_training_split_never_uses_and_reads_no_other(prepared, tmp_path):
    from conftest import SampleData, project_params

    from dygenc.data.embeddings import LabelTable
    from dygenc.params import EmbedParams
    from dygenc.stages import embed

    params = EmbedParams(**{**vars(project_params().embed), "rename_words": 300})
    stats = embed.run(prepared["shards"], tmp_path / "emb", params, log=lambda *_: None)
    table = LabelTable.load(tmp_path / "emb")
    assert stats["rename_words"] == len(table.rename_words) == 300
    assert set(table.rename_words) <= set(table.index)
    used = {
        w
        for s in SampleData(prepared).questions("train")
        for t in (
            s.question.question,
            s.question.answer,
            *s.question.choices,
            *(n for f in s.frames for n in f.graph.nodes),
        )
        for w in re.findall(r"[a-z]+", (t or "").lower())
    }
    assert not used & set(table.rename_words)
    # a test split replaced by another draws the same words: nothing but the training split decides them
    poisoned = tmp_path / "poisoned"
    shutil.copytree(prepared["shards"], poisoned)
    shutil.rmtree(poisoned / "test")
    shutil.copytree(prepared["shards"] / "test_novel_objects", poisoned / "test")
    embed.run(poisoned, tmp_path / "emb-poisoned", params, log=lambda *_: None)
    assert LabelTable.load(tmp_path / "emb-poisoned").rename_words == table.rename_words
    # without renaming, the table's files hold no word list
    embed.run(prepared["shards"], tmp_path / "plain", project_params().embed, log=lambda *_: None)
    assert "rename_words" not in (tmp_path / "plain" / "texts.json").read_text()


def test_the_collator_embeds_the_renamed_strings_the_table_lacks(prepared, tmp_path):
    from conftest import TINY_MODEL, SampleData, project_params

    from dygenc.data.batch import Collator
    from dygenc.data.embeddings import Embedder, LabelTable
    from dygenc.params import EmbedParams
    from dygenc.stages import embed

    embed.run(
        prepared["shards"],
        tmp_path / "emb",
        EmbedParams(**{**vars(project_params().embed), "rename_words": 300}),
        log=lambda *_: None,
    )
    table = LabelTable.load(tmp_path / "emb")
    embedder = Embedder(table.encoder, table.dtype)
    samples = SampleData(prepared).questions("train", 8)
    config = project_params(**TINY_MODEL).model
    np.random.seed(1)
    batch = Collator(table, config, 256, rename=LabelRenamer(table.rename_words, 1.0, 0.0))(samples)
    np.random.seed(1)
    expected = LabelRenamer(table.rename_words, 1.0, 0.0)(samples)
    assert all(s.question.question != e.question.question or s.frames != e.frames for s, e in zip(samples, expected))
    assert torch.allclose(batch.question_emb, torch.from_numpy(embedder.embed([e.question.question for e in expected])))
    assert [r["question"] for r in batch.records] == [e.question.question for e in expected]
    nodes = [n for e in expected for f in e.frames for n in f.graph.nodes]
    assert set(nodes) - {"person"} <= set(table.rename_words)

    # renamed actions: edge labels the table lacks, embedded like the renamed texts
    relations = training_vocabulary(prepared["shards"])["relation_labels"]
    verbs = LabelRenamer(table.rename_words, 0.0, 1.0, relations)
    assert verbs.verbs and set(verbs.verbs) < set(table.rename_words)
    acting = [s for s in samples if action_edges(s.frames, relations)]
    renamed = verbs(acting)
    graphs = {(s.episode_id, f.frame_id, f.graph): f.graph for s in renamed for f in s.frames}  # each once, as batched
    edges = [label for g in graphs.values() for *_, label in g.edges]
    assert acting and [label for label in dict.fromkeys(edges) if label not in table.index]  # "holding, <verb>"
    batch = Collator(table, config, 256, rename=verbs)(acting)
    assert batch.graphs.edge_attr.shape[0] == len(edges)
    assert torch.allclose(batch.graphs.edge_attr[:, : table.dim], torch.from_numpy(embedder.embed(edges)), atol=1e-6)


def test_training_refuses_renaming_without_rename_words(prepared, tiny_params, tmp_path):
    from dygenc.stages import align, train

    tiny_params.train.rename_objects = 0.5
    with pytest.raises(ParamsError, match="train.rename_objects=0.5 .* set embed.rename_words"):
        train.run(tiny_params, str(prepared["shards"]), str(prepared["embeddings"]), tmp_path / "model")
    tiny_params.align.rename_actions = 0.5
    with pytest.raises(ParamsError, match="align.rename_actions=0.5 .* set embed.rename_words"):
        align.run(tiny_params, str(prepared["shards"]), str(prepared["embeddings"]), tmp_path / "align")
