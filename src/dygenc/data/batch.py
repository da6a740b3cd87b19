"""Batches of questions with their graph sequences, as the model consumes them."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
import torch
from torch import Tensor

from dygenc.data.embeddings import LabelTable
from dygenc.data.graphs import DataError, textualize
from dygenc.data.shards import QuestionSample


@dataclass
class GraphBatch:
    """B questions and the G graphs they read (N nodes, E edges in all).

    Node features are the label's text embedding followed by its Laplacian PE; edge features are the
    label's embedding zero-padded to the same width.
    """

    x: Tensor  # [N, F]
    edge_index: Tensor  # [2, E], global node ids
    edge_attr: Tensor  # [E, F]
    node_graph: Tensor  # [N] graph of each node
    graph_question: Tensor  # [G] question of each graph
    graph_slot: Tensor  # [G] position of the graph in its question's sequence
    t_norm: Tensor  # [G] normalized original time of each graph
    seq_lens: Tensor  # [B] graphs per question
    question_emb: Tensor  # [B, D] text embedding of each question
    candidate_emb: Tensor  # [C, D] text embeddings of the batch's distinct answers and choices
    answer_index: Tensor  # [B] row of each question's answer in candidate_emb (-1: no answer)
    choice_index: list[list[int]]  # rows of each question's choices in candidate_emb
    questions: list[str]
    answers: list[str | None]
    graph_texts: list[str] = field(default_factory=list)  # textualized graph sequences (text variants)
    meta: list[dict] = field(default_factory=list)  # question_id, episode_id, type, choices, categories

    @property
    def num_graphs(self) -> int:
        return int(self.graph_question.shape[0])

    @property
    def size(self) -> int:
        return len(self.questions)

    def to(self, device) -> "GraphBatch":
        moved = {f.name: getattr(self, f.name) for f in fields(self)}
        for name, value in moved.items():
            if isinstance(value, Tensor):
                moved[name] = value.to(device)
        return GraphBatch(**moved)

    def with_graphs_of(self, order: list[int]) -> "GraphBatch":
        """The same graphs paired with other questions: question i reads the graphs of order[i]."""
        rows = torch.as_tensor(order)
        inverse = torch.empty_like(rows)
        inverse[rows] = torch.arange(len(order))
        moved = {f.name: getattr(self, f.name) for f in fields(self)}
        moved["graph_question"] = inverse[self.graph_question]
        moved["seq_lens"] = self.seq_lens[rows]
        moved["graph_texts"] = [self.graph_texts[i] for i in order] if self.graph_texts else []
        return GraphBatch(**moved)


def sequence_text(sample: QuestionSample) -> str:
    """The full textualization of a question's graph sequence (the text baselines' context)."""
    return "\n".join(textualize(f.graph, int(f.t) if float(f.t).is_integer() else f.t) for f in sample.frames)


class GraphCollator:
    """QuestionSamples -> :class:`GraphBatch`, looking every label up in the embedding table.

    Sequences longer than ``max_graphs`` are refused here, with the question named, rather than
    running out of memory later. ``flip_pe_signs`` (training) flips each graph's Laplacian
    eigenvectors by random signs, which are arbitrary (Dwivedi et al.).
    """

    def __init__(self, table: LabelTable, max_graphs: int, with_text: bool = False, flip_pe_signs: bool = False):
        self.table = table
        self.max_graphs = max_graphs
        self.with_text = with_text
        self.flip_pe_signs = flip_pe_signs

    def __call__(self, samples: list[QuestionSample]) -> GraphBatch:
        node_rows, edge_rows, pes, edges, node_graph = [], [], [], [], []
        graph_question, graph_slot, t_norm, seq_lens = [], [], [], []
        offset = 0
        for b, sample in enumerate(samples):
            if len(sample.frames) > self.max_graphs:
                raise DataError(
                    f"episode {sample.episode_id} question {sample.question.question_id} has "
                    f"{len(sample.frames)} graphs, more than model.max_graphs={self.max_graphs}"
                )
            seq_lens.append(len(sample.frames))
            for slot, (frame, pe, t) in enumerate(zip(sample.frames, sample.lap_pe, sample.t_norm)):
                graph = frame.graph
                g = len(graph_question)
                graph_question.append(b)
                graph_slot.append(slot)
                t_norm.append(t)
                node_rows += self._rows(graph.nodes, sample)
                node_graph += [g] * len(graph.nodes)
                pes.append(pe * np.random.choice((-1.0, 1.0), pe.shape[1]).astype(np.float32) if self.flip_pe_signs else pe)
                edge_rows += self._rows([label for _, _, label in graph.edges], sample)
                edges += [(s + offset, d + offset) for s, d, _ in graph.edges]
                offset += len(graph.nodes)
        vectors = self.table.vectors
        pe = torch.from_numpy(np.concatenate(pes)) if pes else torch.zeros(0, 0)
        x = torch.cat([vectors[node_rows], pe], dim=1)
        edge_attr = torch.cat([vectors[edge_rows], torch.zeros(len(edge_rows), pe.shape[1])], dim=1)
        questions = [s.question.question for s in samples]
        candidates = list(dict.fromkeys(
            text for s in samples for text in [s.question.answer, *s.question.choices] if text
        ))  # fmt: skip
        position = {text: i for i, text in enumerate(candidates)}
        return GraphBatch(
            x=x,
            edge_index=torch.tensor(edges, dtype=torch.long).reshape(-1, 2).t().contiguous(),
            edge_attr=edge_attr,
            node_graph=torch.tensor(node_graph, dtype=torch.long),
            graph_question=torch.tensor(graph_question, dtype=torch.long),
            graph_slot=torch.tensor(graph_slot, dtype=torch.long),
            t_norm=torch.tensor(t_norm, dtype=torch.float32),
            seq_lens=torch.tensor(seq_lens, dtype=torch.long),
            question_emb=vectors[self._rows(questions, samples[0])],
            candidate_emb=vectors[self._rows(candidates, samples[0])],
            answer_index=torch.tensor([position.get(s.question.answer, -1) for s in samples], dtype=torch.long),
            choice_index=[[position[c] for c in s.question.choices] for s in samples],
            questions=questions,
            answers=[s.question.answer for s in samples],
            graph_texts=[sequence_text(s) for s in samples] if self.with_text else [],
            meta=[
                {"question_id": s.question.question_id, "episode_id": s.episode_id, "type": s.question.type,
                 "choices": s.question.choices, "categories": s.question.categories}
                for s in samples
            ],  # fmt: skip
        )

    def _rows(self, texts, sample: QuestionSample) -> list[int]:
        try:
            return self.table.rows(texts)
        except KeyError as err:
            raise DataError(f"episode {sample.episode_id}: {err.args[0]}; re-run `dygenc embed`") from None
