"""Batches as the model consumes them, built once on the data side: graphs, question embeddings,
the token layouts of the prompts, and what losses and metrics compare against.

The model receives tensors only. Its graph part encodes each *distinct* graph of a batch once
(questions of one episode share their graphs), and every question gathers its own sequence from
them; its LLM part fills the soft-token slots that the prompt layouts leave.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor

from dygenc.data.clauses import clause_texts, split_anchor
from dygenc.data.embeddings import Embedder, LabelTable, table_of
from dygenc.data.graphs import EDGE_DURATION_FEATURES, edge_durations, episode_labels, textualize
from dygenc.data.prompts import AnswerDrafts, Continuations, PromptInput, PromptLayouts, TokenBatch
from dygenc.data.renaming import LabelRenamer
from dygenc.data.shards import QuestionSample
from dygenc.errors import DataError
from dygenc.model.config import ModelConfig

# The edge durations' unit, a share of the question's span: in tenths, log-compressed, the runs take
# values of order one, which the edge features' linear maps weigh from the first step (in whole
# spans, a run of a few hundredths would hardly move them)
DURATION_UNIT = 0.1


@dataclass
class GraphBatch:
    """The G distinct graphs of a batch (N nodes, E edges in all) and each question's sequence of them.

    Node features are the label's text embedding followed by its Laplacian PE; edge features are the
    label's embedding zero-padded to the same width, followed, with ``model.edge_durations``, by the
    edge's :func:`duration_features` in its question's sequence.
    """

    x: Tensor  # [N, F]
    edge_index: Tensor  # [2, E], batch-wide node ids
    edge_attr: Tensor  # [E, F] (F + EDGE_DURATION_FEATURES with the edge durations)
    node_graph: Tensor  # [N] graph of each node
    sequence: Tensor  # [B, m] graph of each question's i-th key frame, -1 past the question's last
    t_norm: Tensor  # [B, m] normalized original time of that frame (0 past the last)
    slot_nodes: Tensor  # [R] the nodes of each question's frames, question by question, frame by frame
    slot_index: Tensor  # [R] the (question * m + frame) slot of each of those nodes (question pooling)
    num_graphs: int  # G
    # with the anchor time (dygenc.data.clauses): each question's head and anchor clause embeddings
    head_emb: Tensor | None = None  # [B, D] the question itself where it has no anchor
    anchor_emb: Tensor | None = None  # [B, D] the head's again where it has none (has_anchor says which)
    has_anchor: Tensor | None = None  # [B] bool

    def to(self, device) -> GraphBatch:
        return GraphBatch(**{k: v.to(device) if isinstance(v, Tensor) else v for k, v in vars(self).items()})


@dataclass
class Batch:
    """B questions. ``graphs`` is absent for the variants without graph encoder; the token layouts
    are those the collator was asked for; ``records`` (ids, type, answer, choices) are for metrics,
    never read by the model."""

    question_emb: Tensor  # [B, D] text embedding of each question
    candidate_emb: Tensor  # [C, D] the batch's distinct answers and choices
    answer_index: Tensor  # [B] row of each question's answer in candidate_emb, -1 without answer
    choice_index: Tensor  # [B, c] rows of each question's choices (all candidates without), -1 padding
    choice_target: Tensor  # [B] position of the answer among the question's choices, -1 if absent
    graphs: GraphBatch | None = None
    answer_tokens: TokenBatch | None = None  # prompt + answer, right-padded: the loss
    prompt_tokens: TokenBatch | None = None  # prompt alone, left-padded: generation
    choice_tokens: Continuations | None = None  # each choice after its prompt: multiple-choice scoring
    answer_drafts: list[AnswerDrafts] | None = None  # per question, what its answer may copy: decoding drafts
    records: list[dict] = field(default_factory=list)

    @property
    def size(self) -> int:
        return int(self.question_emb.shape[0])

    def to(self, device) -> Batch:
        moved = {}
        for name, value in vars(self).items():
            moved[name] = value.to(device) if hasattr(value, "to") else value
        return Batch(**moved)


def slot_labels(samples: Sequence[QuestionSample]) -> list[tuple[int, str]]:
    """(question, node label) of each row of the collated :attr:`GraphBatch.slot_nodes`: question by
    question, frame by frame, node by node, as :func:`graph_batch` lays them out."""
    return [(b, label) for b, s in enumerate(samples) for f in s.frames for label in f.graph.nodes]


def sequence_text(sample: QuestionSample) -> str:
    """The full textualization of a question's graph sequence (the text baselines' context)."""
    return "\n".join(textualize(f.graph, int(f.t) if float(f.t).is_integer() else f.t) for f in sample.frames)


def batch_texts(samples: Sequence[QuestionSample]) -> list[str]:
    """Every string a collated batch of ``samples`` looks up: node and edge labels, questions (and
    their temporal clauses), answers and choices."""
    texts = [label for s in samples for f in s.frames for label in f.graph.nodes]
    texts += [label for s in samples for f in s.frames for *_, label in f.graph.edges]
    texts += [t for s in samples for t in (s.question.question, s.question.answer, *s.question.choices) if t]
    texts += [t for s in samples for t in clause_texts(s.question.question)]
    return list(dict.fromkeys(texts))


def _graph_key(sample: QuestionSample, i: int) -> tuple:
    frame = sample.frames[i]
    return sample.episode_id, frame.frame_id, frame.graph


def flip_pe_signs(samples: Sequence[QuestionSample]) -> list[QuestionSample]:
    """Training augmentation: each distinct graph's Laplacian eigenvectors times random signs, which
    are arbitrary (Dwivedi et al.); the questions that share a graph share its signs. Drawn from
    numpy's generator (Lightning seeds it), graph by graph in the batch's order."""
    signs: dict[tuple, np.ndarray] = {}
    out = []
    for sample in samples:
        flipped = []
        for i, pe in enumerate(sample.lap_pe):
            key = _graph_key(sample, i)
            if key not in signs:
                signs[key] = np.random.choice((-1.0, 1.0), pe.shape[1]).astype(np.float32)
            flipped.append(pe * signs[key])
        out.append(replace(sample, lap_pe=flipped))
    return out


def duration_features(sample: QuestionSample) -> list[list[tuple[float, float, float]]]:
    """Per frame and edge of a question, the features :func:`~dygenc.data.graphs.edge_durations`
    gives the model: its runs in ``DURATION_UNIT`` of the question's span, log1p-compressed."""
    runs = edge_durations(sample.frames, [t / DURATION_UNIT for t in sample.t_norm])
    return [[(math.log1p(action), going, math.log1p(joined)) for action, going, joined in frame] for frame in runs]


def graph_batch(
    samples: Sequence[QuestionSample], table: LabelTable, anchors: bool = False, durations: bool = False
) -> GraphBatch:
    """Each distinct graph of the batch once (an episode's questions share their key frames), the
    Laplacian PE of its first question, and every question's sequence of them; with ``anchors``, the
    embeddings of each question's head and anchor clauses too; with ``durations``, each edge's
    durations in its question's sequence (a graph whose edges last otherwise in another question's
    frames is another graph)."""
    graph_of: dict[tuple, int] = {}
    first_node: list[int] = []  # of each distinct graph
    slot_nodes, slot_index = [], []
    node_labels, edge_labels, pes, edges, node_graph, edge_times = [], [], [], [], [], []
    runs: dict[tuple, list] = {}  # questions that read the same frames share their durations
    m = max(len(s.frames) for s in samples)
    sequence = torch.full((len(samples), m), -1, dtype=torch.long)
    t_norm = torch.zeros((len(samples), m), dtype=torch.float32)
    offset = 0
    for b, sample in enumerate(samples):
        if durations:
            frames_read = (tuple(sample.frames), tuple(sample.t_norm))
            if frames_read not in runs:
                runs[frames_read] = duration_features(sample)
        for slot, (frame, pe, t) in enumerate(zip(sample.frames, sample.lap_pe, sample.t_norm)):
            times = tuple(runs[frames_read][slot]) if durations else ()
            key = (*_graph_key(sample, slot), times)
            graph = frame.graph
            if key not in graph_of:
                graph_of[key] = len(graph_of)
                first_node.append(offset)
                node_labels += graph.nodes
                node_graph += [graph_of[key]] * len(graph.nodes)
                pes.append(pe)
                edge_labels += [label for _, _, label in graph.edges]
                edge_times += times
                edges += [(s + offset, d + offset) for s, d, _ in graph.edges]
                offset += len(graph.nodes)
            sequence[b, slot] = graph_of[key]
            t_norm[b, slot] = t
            start = first_node[graph_of[key]]
            slot_nodes += range(start, start + len(graph.nodes))
            slot_index += [b * m + slot] * len(graph.nodes)
    pe = torch.from_numpy(np.concatenate(pes))
    clauses = {}
    if anchors:
        heads, anchor_texts = zip(*(split_anchor(s.question.question) for s in samples))
        clauses = {
            "head_emb": _vectors(table, list(heads), samples),
            "anchor_emb": _vectors(table, [a or h for h, a in zip(heads, anchor_texts)], samples),
            "has_anchor": torch.tensor([bool(a) for a in anchor_texts]),
        }
    return GraphBatch(
        x=torch.cat([_vectors(table, node_labels, samples), pe], dim=1),
        edge_index=torch.tensor(edges, dtype=torch.long).reshape(-1, 2).t().contiguous(),
        edge_attr=torch.cat(
            [
                _vectors(table, edge_labels, samples),
                torch.zeros(len(edge_labels), pe.shape[1]),
                torch.tensor(edge_times, dtype=torch.float32).reshape(
                    len(edge_labels), EDGE_DURATION_FEATURES if durations else 0
                ),
            ],
            dim=1,
        ),
        node_graph=torch.tensor(node_graph, dtype=torch.long),
        sequence=sequence,
        t_norm=t_norm,
        slot_nodes=torch.tensor(slot_nodes, dtype=torch.long),
        slot_index=torch.tensor(slot_index, dtype=torch.long),
        num_graphs=len(graph_of),
        **clauses,
    )


def _vectors(table: LabelTable, texts: list[str], samples: Sequence[QuestionSample]) -> Tensor:
    """[len(texts), D] the texts' rows of the table; a text it lacks names the batch's episodes."""
    try:
        return table.vectors[table.rows(texts)].reshape(len(texts), table.dim)
    except KeyError as err:
        episodes = ", ".join(dict.fromkeys(s.episode_id for s in samples))
        raise DataError(f"episode {episodes}: {err.args[0]}; re-run `dygenc embed`") from None


class Collator:
    """QuestionSamples -> :class:`Batch`, looking every string up in the embedding ``table``.

    ``model`` decides the graph part (graphs to encode, graphs as text, or none) and the number of
    soft tokens; ``layouts`` (absent for stage 1, which trains the graph path alone) builds the token
    layouts; ``flip_pe_signs`` (training) applies :func:`flip_pe_signs`; ``rename`` (training)
    renames the labels of some episodes first (:mod:`dygenc.data.renaming`), the renamed strings the
    table lacks embedded through the cached :class:`~dygenc.data.embeddings.Embedder`. Sequences
    longer than ``max_graphs`` are refused here, naming the question, rather than running out of
    memory later.
    """

    def __init__(
        self,
        table: LabelTable,
        model: ModelConfig,
        max_graphs: int,
        layouts: PromptLayouts | None = None,
        flip_pe_signs: bool = False,
        closed_answers: Sequence[str] = (),
        rename: LabelRenamer | None = None,
    ) -> None:
        self.table = table
        self.model = model
        self.max_graphs = max_graphs
        self.layouts = layouts
        self.flip_pe_signs = flip_pe_signs
        self.closed_answers = list(closed_answers)
        self.rename = rename
        self.embedder = Embedder(table.encoder, table.dtype) if rename is not None else None

    def __call__(self, samples: list[QuestionSample]) -> Batch:
        for sample in samples:
            if len(sample.frames) > self.max_graphs:
                raise DataError(
                    f"episode {sample.episode_id} question {sample.question.question_id} has "
                    f"{len(sample.frames)} graphs, more than runtime.max_graphs={self.max_graphs}"
                )
        if self.flip_pe_signs:
            samples = flip_pe_signs(samples)
        table = self.table
        if self.rename is not None:
            samples = self.rename(samples)
            table = table_of(batch_texts(samples) + self.closed_answers, self.embedder, self.table)
        questions = [s.question for s in samples]
        asked = [text for q in questions for text in [q.answer, *q.choices] if text]
        candidates = list(dict.fromkeys(asked + self.closed_answers))
        position = {text: i for i, text in enumerate(candidates)}
        rows = [[position[c] for c in q.choices] or list(range(len(candidates))) for q in questions]
        choice_index = torch.full((len(samples), max(1, max(len(r) for r in rows))), -1, dtype=torch.long)
        for b, r in enumerate(rows):
            choice_index[b, : len(r)] = torch.tensor(r, dtype=torch.long)
        answer_index = [position.get(q.answer, -1) for q in questions]
        layouts = self.layouts(self.prompt_inputs(samples)) if self.layouts is not None else {}
        return Batch(
            question_emb=_vectors(table, [q.question for q in questions], samples),
            candidate_emb=_vectors(table, candidates, samples),
            answer_index=torch.tensor(answer_index, dtype=torch.long),
            choice_index=choice_index,
            choice_target=torch.tensor(
                [r.index(a) if a in r else -1 for r, a in zip(rows, answer_index)], dtype=torch.long
            ),
            graphs=(
                graph_batch(samples, table, self.model.anchor_time, self.model.edge_durations)
                if self.model.uses_graph_encoder
                else None
            ),
            records=[record(s) for s in samples],
            **layouts,
        )

    def prompt_inputs(self, samples: list[QuestionSample]) -> list[PromptInput]:
        """What each question's prompts are built from: its texts, the labels its answer may copy,
        its soft tokens or (the text baselines) its graphs as text."""
        return [
            PromptInput(
                question=s.question.question,
                answer=s.question.answer,
                choices=s.question.choices,
                copyable=[*episode_labels(s.frames), *s.question.choices],
                soft_tokens=self.model.soft_tokens_per_question(len(s.frames)),
                graph_text=sequence_text(s) if self.model.graph_text_in_prompt else None,
            )
            for s in samples
        ]


def record(sample: QuestionSample) -> dict:
    """What metrics and prediction files know of a question."""
    q = sample.question
    return {
        "question_id": q.question_id,
        "episode_id": sample.episode_id,
        "position": sample.position,
        "type": q.type,
        "question": q.question,
        "answer": q.answer,
        "choices": q.choices,
        "categories": q.categories,
    }
