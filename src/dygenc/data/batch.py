"""Batches as the model consumes them, built once on the data side: graphs, question embeddings,
the token layouts of the prompts, and what losses and metrics compare against.

The model receives tensors only. Its graph part encodes each *distinct* graph of a batch once
(questions of one episode share their graphs), and every question gathers its own sequence from
them; its LLM part fills the soft-token slots that the collator laid out in the prompts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from dygenc.data.embeddings import LabelTable
from dygenc.data.graphs import episode_labels, textualize
from dygenc.data.prompts import AnswerDrafts, Continuations, EncodedPrompt, PromptBuilder, TokenBatch
from dygenc.data.shards import QuestionSample
from dygenc.errors import DataError
from dygenc.model.config import ModelConfig
from dygenc.retrieval import subgraph_text

if TYPE_CHECKING:
    from dygenc.data.embeddings import Embedder
    from dygenc.data.renaming import LabelRenamer


@dataclass
class GraphBatch:
    """The G distinct graphs of a batch (N nodes, E edges in all) and each question's sequence of them.

    Node features are the label's text embedding followed by its Laplacian PE; edge features are the
    label's embedding zero-padded to the same width.
    """

    x: Tensor  # [N, F]
    edge_index: Tensor  # [2, E], batch-wide node ids
    edge_attr: Tensor  # [E, F]
    node_graph: Tensor  # [N] graph of each node
    sequence: Tensor  # [B, m] graph of each question's i-th key frame, -1 past the question's last
    t_norm: Tensor  # [B, m] normalized original time of that frame (0 past the last)
    slot_nodes: Tensor  # [R] the nodes of each question's frames, question by question, frame by frame
    slot_index: Tensor  # [R] the (question * m + frame) slot of each of those nodes (question pooling)
    num_graphs: int  # G

    def to(self, device) -> GraphBatch:
        return GraphBatch(**{k: v.to(device) if isinstance(v, Tensor) else v for k, v in vars(self).items()})


@dataclass
class Batch:
    """B questions. ``graphs`` is absent for the variants without graph encoder; the token layouts
    are those the collator was asked for; ``records`` (ids, type, answer, choices, token counts) are
    for metrics and predictions files, never read by the model."""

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
    question, frame by frame, node by node, as :class:`Collator` lays them out."""
    return [(b, label) for b, s in enumerate(samples) for f in s.frames for label in f.graph.nodes]


def sequence_text(sample: QuestionSample) -> str:
    """The full textualization of a question's graph sequence (the text baselines' context)."""
    return "\n".join(textualize(f.graph, int(f.t) if float(f.t).is_integer() else f.t) for f in sample.frames)


class Collator:
    """QuestionSamples -> :class:`Batch`, looking every label up in the embedding table.

    ``model`` decides the graph part (graphs to encode, graphs as text, or none) and the number of
    soft tokens; ``prompts`` (absent for stage 1, which trains the graph path alone) builds the token
    ``layouts`` asked for: ``answer``, ``prompt``, ``choices``, and ``drafts`` (the episode's labels
    and the question's choices as decoding drafts, with ``draft_phrases``: the phrases the trained
    model's answers put before a label). ``count_text_tokens`` adds each
    question's full-text token count to its record (compression), which costs a tokenization of
    ~1,000 tokens a question. With ``model.subgraph_text`` each question's PCST subgraph of its episode
    follows its soft tokens as text (its tokens count as graph tokens). ``flip_pe_signs`` (training) flips each graph's Laplacian eigenvectors
    by random signs, which are arbitrary (Dwivedi et al.). ``rename`` (training) renames the objects
    (and actions) of some episodes to random words first; strings the table lacks (the renamed
    questions, answers, choices and edge labels) are then embedded through ``embedder``. Sequences longer than ``max_graphs`` are
    refused here, naming the question, rather than running out of memory later.
    """

    LAYOUTS = ("answer", "prompt", "choices", "drafts")

    @staticmethod
    def answering_layouts(drafts: bool, choices: bool = False) -> tuple[str, ...]:
        """The layouts of greedy answering: the prompt, with the choices to score and the drafts to
        verify when asked for."""
        return ("prompt",) + (("choices",) if choices else ()) + (("drafts",) if drafts else ())

    def __init__(
        self,
        table: LabelTable,
        model: ModelConfig,
        max_graphs: int,
        prompts: PromptBuilder | None = None,
        layouts: tuple[str, ...] = (),
        count_text_tokens: bool = False,
        flip_pe_signs: bool = False,
        rename: LabelRenamer | None = None,
        embedder: Embedder | None = None,
        draft_phrases: Sequence[str] = (),
    ) -> None:
        unknown = set(layouts) - set(self.LAYOUTS)
        if unknown or (layouts and prompts is None):
            raise ValueError(f"layouts {sorted(unknown) or layouts} need a PromptBuilder and one of {self.LAYOUTS}")
        if {"choices", "drafts"} & set(layouts) and "prompt" not in layouts:
            raise ValueError("the choices and drafts layouts continue the prompt layout: ask for it too")
        self.table = table
        self.draft_phrases = list(draft_phrases)
        self.model = model
        self.max_graphs = max_graphs
        self.prompts = prompts
        self.layouts = layouts
        self.count_text_tokens = count_text_tokens
        self.flip_pe_signs = flip_pe_signs
        self.rename = rename
        self.embedder = embedder

    def __call__(self, samples: list[QuestionSample]) -> Batch:
        if self.rename is not None:
            samples = self.rename(samples)
        for sample in samples:
            if len(sample.frames) > self.max_graphs:
                raise DataError(
                    f"episode {sample.episode_id} question {sample.question.question_id} has "
                    f"{len(sample.frames)} graphs, more than runtime.max_graphs={self.max_graphs}"
                )
        notes = (
            [subgraph_text(s, self.table, self.model.subgraph_text) for s in samples]
            if self.prompts is not None and self.model.subgraph_text.enabled and self.model.uses_graph_encoder
            else [None] * len(samples)
        )
        questions = [s.question for s in samples]
        candidates = list(dict.fromkeys(text for q in questions for text in [q.answer, *q.choices] if text))
        position = {text: i for i, text in enumerate(candidates)}
        rows = [[position[c] for c in q.choices] or list(range(len(candidates))) for q in questions]
        width = max(1, max(len(r) for r in rows))
        choice_index = torch.full((len(samples), width), -1, dtype=torch.long)
        for b, r in enumerate(rows):
            choice_index[b, : len(r)] = torch.tensor(r, dtype=torch.long)
        answer_index = [position.get(q.answer, -1) for q in questions]
        batch = Batch(
            question_emb=self._vectors([q.question for q in questions], samples[0]),
            candidate_emb=self._vectors(candidates, samples[0]),
            answer_index=torch.tensor(answer_index, dtype=torch.long),
            choice_index=choice_index,
            choice_target=torch.tensor(
                [r.index(a) if a in r else -1 for r, a in zip(rows, answer_index)], dtype=torch.long
            ),
            graphs=self._graphs(samples) if self.model.uses_graph_encoder else None,
            records=[self._record(s, note) for s, note in zip(samples, notes)],
        )
        if self.layouts:
            self._lay_out(batch, samples, notes)
        return batch

    # -- the graph part -------------------------------------------------------------------------------
    def _graphs(self, samples: list[QuestionSample]) -> GraphBatch:
        """Each distinct graph of the batch once (an episode's questions share their key frames)."""
        graph_of: dict[tuple, int] = {}
        first_node: list[int] = []  # of each distinct graph
        slot_nodes, slot_index = [], []
        node_rows, edge_labels, pes, edges, node_graph = [], [], [], [], []
        m = max(len(s.frames) for s in samples)
        sequence = torch.full((len(samples), m), -1, dtype=torch.long)
        t_norm = torch.zeros((len(samples), m), dtype=torch.float32)
        offset = 0
        for b, sample in enumerate(samples):
            for slot, (frame, pe, t) in enumerate(zip(sample.frames, sample.lap_pe, sample.t_norm)):
                key = (sample.episode_id, frame.frame_id, frame.graph)
                graph = frame.graph
                if key not in graph_of:
                    graph_of[key] = len(graph_of)
                    first_node.append(offset)
                    node_rows += self._rows(graph.nodes, sample)
                    node_graph += [graph_of[key]] * len(graph.nodes)
                    if self.flip_pe_signs:
                        pe = pe * np.random.choice((-1.0, 1.0), pe.shape[1]).astype(np.float32)
                    pes.append(pe)
                    edge_labels += [label for _, _, label in graph.edges]
                    edges += [(s + offset, d + offset) for s, d, _ in graph.edges]
                    offset += len(graph.nodes)
                sequence[b, slot] = graph_of[key]
                t_norm[b, slot] = t
                start = first_node[graph_of[key]]
                slot_nodes += range(start, start + len(graph.nodes))
                slot_index += [b * m + slot] * len(graph.nodes)
        vectors = self.table.vectors
        pe = torch.from_numpy(np.concatenate(pes))
        return GraphBatch(
            x=torch.cat([vectors[node_rows], pe], dim=1),
            edge_index=torch.tensor(edges, dtype=torch.long).reshape(-1, 2).t().contiguous(),
            edge_attr=torch.cat(
                [self._vectors(edge_labels, samples[0]), torch.zeros(len(edge_labels), pe.shape[1])], dim=1
            ),
            node_graph=torch.tensor(node_graph, dtype=torch.long),
            sequence=sequence,
            t_norm=t_norm,
            slot_nodes=torch.tensor(slot_nodes, dtype=torch.long),
            slot_index=torch.tensor(slot_index, dtype=torch.long),
            num_graphs=len(graph_of),
        )

    # -- the prompts ----------------------------------------------------------------------------------
    def _encoded(self, sample: QuestionSample, answer: str | None, note: str | None) -> EncodedPrompt:
        cfg, q = self.model, sample.question
        question = f"{q.question} Choices: {'; '.join(q.choices)}." if cfg.prompt_choices and q.choices else q.question
        return self.prompts.encode(
            question,
            num_soft_tokens=cfg.soft_tokens_per_question(len(sample.frames)),
            graph_text=sequence_text(sample) if cfg.graph_text_in_prompt else note,
            answer=answer,
        )

    def _lay_out(self, batch: Batch, samples: list[QuestionSample], notes: list[str | None]) -> None:
        n_soft = max(self.model.soft_tokens_per_question(len(s.frames)) for s in samples)
        everyone = list(range(len(samples)))
        if "answer" in self.layouts:
            prompts = [self._encoded(s, s.question.answer or "", n) for s, n in zip(samples, notes)]
            batch.answer_tokens = self.prompts.layout(prompts, everyone, n_soft, left_pad=False)
        if "prompt" in self.layouts:
            prompts = [self._encoded(s, None, n) for s, n in zip(samples, notes)]
            batch.prompt_tokens = self.prompts.layout(prompts, everyone, n_soft, left_pad=True)
        if "choices" in self.layouts:
            choices = [(b, choice) for b, s in enumerate(samples) for choice in s.question.choices]
            if choices:
                owners, texts = zip(*choices)
                batch.choice_tokens = self.prompts.continuations(list(texts), list(owners))
        if "drafts" in self.layouts:
            batch.answer_drafts = [
                self.prompts.drafts([*episode_labels(s.frames), *s.question.choices], self.draft_phrases)
                for s in samples
            ]

    def _record(self, sample: QuestionSample, note: str | None) -> dict:
        q = sample.question
        record = {
            "question_id": q.question_id,
            "episode_id": sample.episode_id,
            "position": sample.position,
            "type": q.type,
            "question": q.question,
            "answer": q.answer,
            "choices": q.choices,
            "categories": q.categories,
        }
        if self.count_text_tokens and self.prompts is not None:
            full = self.prompts.count_tokens(sequence_text(sample))
            soft = self.model.soft_tokens_per_question(len(sample.frames))
            # the soft part counts <graph> and </graph> too, and the subgraph text with its " (" and ")"
            note_tokens = self.prompts.count_tokens(f" ({note})") if note else 0
            record["graph_tokens"] = (
                soft + 2 + note_tokens if soft else (full if self.model.graph_text_in_prompt else 0)
            )
            record["subgraph_text_tokens"] = note_tokens
            record["full_text_tokens"] = full
        return record

    def _rows(self, texts, sample: QuestionSample) -> list[int]:
        try:
            return self.table.rows(texts)
        except KeyError as err:
            raise DataError(f"episode {sample.episode_id}: {err.args[0]}; re-run `dygenc embed`") from None

    def _vectors(self, texts: list[str], sample: QuestionSample) -> Tensor:
        missing = [t for t in dict.fromkeys(texts) if t not in self.table.index] if self.embedder else []
        if not missing:
            return self.table.vectors[self._rows(texts, sample)].reshape(len(texts), self.table.dim)
        extra = dict(zip(missing, torch.from_numpy(self.embedder.embed(missing))))
        rows = [self.table.vectors[self.table.index[t]] if t in self.table.index else extra[t] for t in texts]
        return torch.stack(rows).reshape(len(texts), self.table.dim)
