import re

import numpy as np
import pytest
import torch

from dygenc.data.graphs import Frame, Graph, Question
from dygenc.data.renaming import LabelRenamer, draw_rename_words, rename_sample, rename_text
from dygenc.data.sample import NOVEL_SPLITS
from dygenc.data.shards import QuestionSample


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


def test_rename_words_avoid_every_word_the_data_uses():
    vocabulary = ["kettle", "marker", "the", "##ing", "box", "Table", "whiteboard", "door", "screwdriver", "a1b2"]
    words = draw_rename_words(vocabulary, ["Which object was held?", "The box.", "open the door"], 10)
    assert words == ["kettle", "marker", "screwdriver", "whiteboard"]  # alphabetic, lower case, 4-12 letters, unused
    assert draw_rename_words(vocabulary, [], 2) == draw_rename_words(vocabulary, [], 2) and len(words) == 4


def test_a_renamed_question_is_consistent_across_graphs_question_answer_and_choices():
    mapping = {"cup/glass/bottle": "kettle", "table": "workbench", "door": "hatch"}
    out = rename_sample(sample(), mapping)
    assert [f.graph.nodes for f in out.frames] == [("person", "kettle", "workbench"), ("person", "workbench", "hatch")]
    assert [f.graph.edges for f in out.frames] == [f.graph.edges for f in sample().frames]
    assert out.question.question == "Which object did the person put down after they opened the hatch?"
    assert out.question.answer == "kettle"
    assert out.question.choices == ["kettle", "workbench", "doorway", "box"]  # whole words only
    assert rename_text("The table.", mapping) == "The workbench."


def test_the_renamer_renames_whole_episodes_or_nothing():
    np.random.seed(0)
    words = [f"word{chr(97 + i)}" for i in range(20)]
    batch = [sample("e1", "q1"), sample("e1", "q2"), sample("e2", "q3")]
    out = LabelRenamer(words, 1.0)(batch)
    first, second, third = ({n for f in s.frames for n in f.graph.nodes} for s in out)
    assert first == second and first - {"person"} <= set(words) and len(first) == 4  # person + 3 distinct words
    assert third - {"person"} <= set(words) and third != first  # another episode, another draw
    answer = out[0].question.answer
    assert answer in first and out[1].question.answer == answer
    # an episode renamed again takes the same words (its strings are embedded once), another seed others
    assert LabelRenamer(words, 1.0)(batch) == out
    assert LabelRenamer(words, 1.0, seed=1)(batch) != out
    assert LabelRenamer(words, 0.0)(batch) == batch
    with pytest.raises(ValueError, match="not in"):
        LabelRenamer(words, 1.5)


def test_embed_draws_rename_words_no_split_uses_and_the_collator_embeds_renamed_questions(prepared, tmp_path):
    from conftest import TINY_MODEL, SampleData, project_params

    from dygenc.data.batch import Collator
    from dygenc.data.embeddings import Embedder, LabelTable
    from dygenc.params import EmbedParams
    from dygenc.stages import embed

    stats = embed.run(
        prepared["shards"],
        tmp_path / "emb",
        EmbedParams(**{**vars(project_params().embed), "rename_words": 300}),
        log=lambda *_: None,
    )
    table = LabelTable.load(tmp_path / "emb")
    assert stats["rename_words"] == len(table.rename_words) == 300
    assert set(table.rename_words) <= set(table.index)
    data = SampleData(prepared)
    used = {
        w
        for split in ("train", "val", "test", *NOVEL_SPLITS)
        for s in data.questions(split)
        for t in (s.question.question, *(n for f in s.frames for n in f.graph.nodes))
        for w in re.findall(r"[a-z]+", t.lower())
    }
    assert not used & set(table.rename_words)

    np.random.seed(1)
    samples = data.questions("train", 8)
    embedder = Embedder(table.encoder, table.dtype)
    collate = Collator(
        table, project_params(**TINY_MODEL).model, 256, rename=LabelRenamer(table.rename_words, 1.0), embedder=embedder
    )
    batch = collate(samples)
    renamed = LabelRenamer(table.rename_words, 1.0)
    np.random.seed(1)
    expected = renamed(samples)
    assert all(s.question.question != e.question.question or s.frames != e.frames for s, e in zip(samples, expected))
    assert torch.allclose(batch.question_emb, torch.from_numpy(embedder.embed([e.question.question for e in expected])))
    nodes = [n for e in expected for f in e.frames for n in f.graph.nodes]
    assert set(nodes) - {"person"} <= set(table.rename_words)


def test_train_refuses_renaming_without_rename_words(prepared, tiny_params, tmp_path):
    from dygenc.errors import ParamsError
    from dygenc.stages import train

    tiny_params.train.rename_labels = 0.5
    with pytest.raises(ParamsError, match="train.rename_labels=0.5 .* set embed.rename_words"):
        train.run(tiny_params, str(prepared["shards"]), str(prepared["embeddings"]), tmp_path / "model")
