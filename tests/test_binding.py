"""Sample efficiency of the graph path: on a tiny synthetic binding task (which object does the person
hold / touch / ...?) the stage-1 module learns, in a few hundred steps and without the LLM or the text
encoder, to point at the right answer among four objects that all appear in the graphs, and falls to
chance when each question reads another episode's graphs. On a duration task (which object did the
person hold longest?) it learns with the edge durations and not without them.
"""

from __future__ import annotations

import dataclasses
import random

import lightning as L
import numpy as np
import pytest
import torch
from conftest import project_params
from torch.utils.data import DataLoader

from dygenc.data.batch import Collator
from dygenc.data.embeddings import LabelTable, laplacian_pe
from dygenc.data.graphs import Episode, Frame, Graph, Question
from dygenc.data.shards import QuestionSample, expand_questions
from dygenc.evaluation.passes import shuffled_graphs
from dygenc.model.dygenc import GraphPath
from dygenc.training import GraphAlignmentModule, choice_logits

pytestmark = [
    pytest.mark.filterwarnings("ignore:You defined a `validation_step` but have no `val_dataloader`"),
    pytest.mark.filterwarnings("ignore:`isinstance\\(treespec, LeafSpec\\)` is deprecated"),
]

OBJECTS = ("cup", "book", "laptop", "towel", "broom", "pillow", "phone", "box", "shoe", "bag", "dish", "blanket")
RELATIONS = ("holding", "touching", "looking_at", "wiping", "carrying", "sitting_on")
PERSON = "person"
LABEL_DIM = 32
LAP_PE_K = 4
CHOICES = 4  # objects per episode, each bound to its own relation; every one is a choice of every question
TRAIN_EPISODES, HELD_OUT_EPISODES = 64, 24
# 16 steps an epoch, 320 in all; held-out accuracy passes 0.9 after about 200 (seeds 0-5 all reach 1.0)
BATCH_SIZE, EPOCHS = 16, 20


HOLD = "hold"
LONGEST = "Which object did the person hold for the longest time?"


def question_text(relation: str) -> str:
    return f"Which object is the person {relation}?"


def label_table(seed: int) -> LabelTable:
    """Random fixed label vectors in place of MiniLM; a question's vector is its relation's vector."""
    generator = torch.Generator().manual_seed(seed)
    labels = [PERSON, *OBJECTS, *RELATIONS, HOLD]
    vectors = torch.randn(len(labels), LABEL_DIM, generator=generator)
    by_label = dict(zip(labels, vectors))
    texts = labels + [question_text(r) for r in RELATIONS] + [LONGEST]
    rows = list(vectors) + [by_label[r] for r in RELATIONS] + [by_label[HOLD]]
    return LabelTable("random-labels", texts, torch.stack(rows).numpy())


def binding_episode(episode_id: str, rng: random.Random) -> Episode:
    """4-6 frames; each shows the person bound to one of the episode's four objects by its relation
    (every pair at least once); one question per relation, its answer the object bound to it."""
    objects = rng.sample(OBJECTS, CHOICES)
    relations = rng.sample(RELATIONS, CHOICES)
    pairs = list(zip(relations, objects))
    shown = pairs + rng.choices(pairs, k=rng.randint(0, 2))
    rng.shuffle(shown)
    frames = [
        Frame(f"{i:06d}", float(10 * i), Graph((PERSON, obj), ((0, 1, relation),)))
        for i, (relation, obj) in enumerate(shown)
    ]
    frame_ids = [f.frame_id for f in frames]
    questions = [
        Question(
            f"{episode_id}_{relation}",
            question_text(relation),
            obj,
            "Interaction",
            rng.sample(objects, CHOICES),
            frame_ids,
        )
        for relation, obj in pairs
    ]
    return Episode(episode_id, frames, questions)


def duration_episode(episode_id: str, rng: random.Random) -> Episode:
    """The person holds four objects in turn, each for its own length of time, and puts the last one
    down. One key frame per object (equal consecutive graphs are one key frame), so how long an
    object was held is the time to the next key frame and nothing else: the question asks which
    object was held longest."""
    objects = rng.sample(OBJECTS, CHOICES)
    lengths = rng.sample(range(1, 13), CHOICES)
    frames, t = [], 0.0
    for i, (obj, length) in enumerate(zip(objects, lengths)):
        frames.append(Frame(f"{i:06d}", t, Graph((PERSON, obj), ((0, 1, HOLD),))))
        t += length
    frames.append(Frame(f"{CHOICES:06d}", t, Graph((PERSON,), ())))
    longest = objects[lengths.index(max(lengths))]
    question = Question(
        f"{episode_id}_longest",
        LONGEST,
        longest,
        "Interaction",
        rng.sample(objects, CHOICES),
        [f.frame_id for f in frames],
    )
    return Episode(episode_id, frames, [question])


def question_samples(episodes: list[Episode]) -> list[QuestionSample]:
    """Each question with its graphs and their Laplacian PE, as the shards hand them to the collator."""
    samples = []
    for episode in episodes:
        pe = np.concatenate([laplacian_pe(f.graph, LAP_PE_K) for f in episode.frames])
        samples += expand_questions(episode, pe)
    return samples


# A small graph path: GNN with edge features and attention pooling, RoPE over time, a question-aware Q-Former.
PARAMS = project_params(
    **{
        "model.graph_dim": 32,
        "model.num_query_tokens": 2,
        "model.temporal_encoding": "rope",
        "model.sequence_encoder": True,
        "model.gnn.layers": 2,
        "model.gnn.heads": 2,
        "model.gnn.hidden_dim": 32,
        "model.gnn.pooling": "attention",
        "model.gnn.question_prize": False,
        "model.gnn.dropout": 0.1,
        "model.qformer.layers": 2,
        "model.qformer.heads": 2,
        "model.qformer.ffn_mult": 2,
        "model.qformer.dropout": 0.1,
        "model.qformer.question_aware": True,
        "model.qformer.frame_offsets": 0,  # each question reads a relation of its frames, none relative to another
        "align.enabled": True,
        "align.lr": 2e-3,
        "align.weight_decay": 0.01,
        "align.temperature": 0.07,
    }
)


def graph_alignment_module(feature_dim: int, question_dim: int, config=PARAMS.model) -> GraphAlignmentModule:
    graph_path = GraphPath(config, feature_dim=feature_dim, question_dim=question_dim)
    return GraphAlignmentModule(
        graph_path, graph_dim=PARAMS.model.graph_dim, text_dim=question_dim, params=PARAMS.align
    )


def train(module: GraphAlignmentModule, samples: list[QuestionSample], collate: Collator) -> None:
    """Stage 1 as `dygenc align` runs it (Lightning, warm-up + cosine), on the CPU, quietly."""
    loader = DataLoader(
        samples, batch_size=BATCH_SIZE, shuffle=True, collate_fn=collate, generator=torch.Generator().manual_seed(0)
    )
    trainer = L.Trainer(
        max_epochs=EPOCHS,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        gradient_clip_val=1.0,
        deterministic=True,
    )
    trainer.fit(module, train_dataloaders=loader)


@torch.no_grad()
def multiple_choice_accuracy(module: GraphAlignmentModule, samples: list[QuestionSample], collate: Collator) -> float:
    """Share of questions whose best-scoring choice is the answer."""
    module.eval()
    batch = collate(samples)
    logits, target = choice_logits(module.scores(batch), batch), batch.choice_target
    assert logits.shape == (len(samples), CHOICES) and bool((target >= 0).all())
    return float((logits.argmax(1) == target).float().mean())


@pytest.fixture(scope="module")
def one_thread():
    """Tensors this small train several times faster on one thread, and much faster on a busy machine."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def trained(one_thread) -> dict:
    """The module trained on the training episodes, with the held-out questions and the collator."""
    L.seed_everything(0, verbose=False)
    table = label_table(seed=0)
    collate = Collator(table, PARAMS.model, max_graphs=16)
    rng = random.Random(0)
    episodes = [binding_episode(f"E{i:03d}", rng) for i in range(TRAIN_EPISODES + HELD_OUT_EPISODES)]
    train_samples = question_samples(episodes[:TRAIN_EPISODES])
    held_out = question_samples(episodes[TRAIN_EPISODES:])
    module = graph_alignment_module(table.dim + LAP_PE_K, table.dim)
    train(module, train_samples, collate)
    return {"module": module, "collate": collate, "held_out": held_out}


def test_graph_path_learns_which_object_each_relation_binds(trained):
    accuracy = multiple_choice_accuracy(trained["module"], trained["held_out"], trained["collate"])
    assert accuracy >= 0.9


def test_graph_path_falls_to_chance_on_another_episodes_graphs(trained):
    shuffled = shuffled_graphs(trained["held_out"], seed=0)
    assert all(s.frames is not h.frames for s, h in zip(shuffled, trained["held_out"]))
    accuracy = multiple_choice_accuracy(trained["module"], shuffled, trained["collate"])
    assert accuracy <= 0.5


@pytest.mark.parametrize("durations", [True, False], ids=["edge-durations", "times-alone"])
def test_graph_path_learns_how_long_an_object_was_held_from_the_edge_durations(one_thread, durations):
    """Which of four objects was held longest: with the edge durations the answer is the largest of
    four numbers the edges carry; without them, a difference of two frame times that the queries
    would first have to find, which this budget does not learn."""
    L.seed_everything(0, verbose=False)
    table = label_table(seed=0)
    config = dataclasses.replace(PARAMS.model, edge_durations=durations)
    collate = Collator(table, config, max_graphs=16)
    rng = random.Random(0)
    episodes = [duration_episode(f"D{i:03d}", rng) for i in range(4 * (TRAIN_EPISODES + HELD_OUT_EPISODES))]
    module = graph_alignment_module(table.dim + LAP_PE_K, table.dim, config)
    train(module, question_samples(episodes[: 4 * TRAIN_EPISODES]), collate)
    accuracy = multiple_choice_accuracy(module, question_samples(episodes[4 * TRAIN_EPISODES :]), collate)
    if durations:  # chance is 0.25
        assert accuracy >= 0.75
    else:
        assert accuracy <= 0.5
