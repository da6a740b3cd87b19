"""Answering questions about episodes with a trained model: what the robot runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dygenc.data.batch import GraphCollator
from dygenc.data.embeddings import Embedder, LabelTable, laplacian_pe
from dygenc.data.episodes import parse_episode
from dygenc.data.graphs import DataError, DropCounts, Question, assemble_episode
from dygenc.data.shards import expand_questions
from dygenc.model.checkpoint import load_model
from dygenc.params import RetrievalParams
from dygenc.precision import inference_autocast
from dygenc.retrieval import retrieve


class Answerer:
    """Loads a saved model once; :meth:`answer` takes episode objects (the episode JSONL format).

    Labels and questions are embedded with the model's own text encoder through the embedding cache,
    so strings never seen in training work as well as known ones.
    """

    def __init__(self, model, config: dict, retrieval: RetrievalParams | None = None, max_new_tokens: int = 20):
        self.model = model
        self.config = config
        self.lap_pe_k = int(config["lap_pe_k"])
        self.embedder = Embedder(config["text_encoder"])
        self.retrieval = retrieval or RetrievalParams()
        self.max_new_tokens = max_new_tokens
        self.autocast = inference_autocast(model)

    @classmethod
    def from_dir(cls, model_dir: str | Path, **kwargs) -> "Answerer":
        model, config = load_model(model_dir)
        return cls(model, config, **kwargs)

    def answer(
        self, episode: object, questions: list[str] | None = None, where: str = "episode", retrieval: bool | None = None
    ) -> list[dict]:
        """Answers ``questions`` (or the episode's own ``qa``) about one episode object."""
        episode_id, frames, asked = parse_episode(episode, where)
        if questions:
            asked = [Question(question_id=f"{episode_id}/cli{i}", question=q) for i, q in enumerate(questions)]
        if not asked:
            raise DataError(f"{where}: episode {episode_id} has no 'qa' and no question was given")
        prepared = assemble_episode(episode_id, frames, asked, DropCounts())
        if prepared is None:
            raise DataError(f"{where}: episode {episode_id} has no frame with a non-empty graph")
        cap = self.model.cfg.max_graphs
        for q in prepared.questions:
            if len(q.frame_ids) > cap:
                raise DataError(
                    f"{where}: episode {episode_id} has {len(q.frame_ids)} distinct graphs, more than the model's cap "
                    f"model.max_graphs={cap}"
                )
        texts = [label for f in prepared.frames for label in f.graph.nodes]
        texts += [label for f in prepared.frames for _, _, label in f.graph.edges]
        texts += [q.question for q in prepared.questions]
        unique = list(dict.fromkeys(texts))
        table = LabelTable(self.embedder.encoder_name, unique, self.embedder.embed(unique))
        pe = np.concatenate([laplacian_pe(f.graph, self.lap_pe_k) for f in prepared.frames])
        samples = list(expand_questions(prepared, pe))
        if self.retrieval.enabled if retrieval is None else retrieval:
            samples = [retrieve(s, table, self.retrieval) for s in samples]
        batch = GraphCollator(table, cap, with_text=self.model.cfg.graph_text_in_prompt)(samples)
        with self.autocast():
            answers = self.model.generate(batch, self.max_new_tokens)
        return [
            {"episode_id": episode_id, "question": s.question.question, "answer": a}
            for s, a in zip(samples, answers)
        ]
