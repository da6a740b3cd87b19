"""Answering questions about episodes with a trained model: what the robot runs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dygenc.data.batch import Collator
from dygenc.data.embeddings import Embedder, LabelTable, laplacian_pe
from dygenc.data.episodes import parse_episode
from dygenc.data.graphs import DropCounts, Question, assemble_episode, episode_labels
from dygenc.data.prompts import PromptBuilder
from dygenc.data.shards import expand_questions
from dygenc.errors import DataError
from dygenc.grounding import Grounder, node_attention_shares
from dygenc.model.checkpoint import load_model
from dygenc.params import GroundingParams, Params, RetrievalParams, TranslationParams
from dygenc.precision import inference_autocast
from dygenc.retrieval import retrieve
from dygenc.translation import Translator


@dataclass
class AnswerSettings:
    """How a saved model answers: the params of evaluation it inherits (recorded with a registered
    model, so that serving answers as the evaluation did)."""

    retrieval: RetrievalParams
    grounding: GroundingParams
    translation: TranslationParams
    max_new_tokens: int
    max_graphs: int
    attn_implementation: str
    precision: str
    merge_lora: bool
    greedy_loop: bool
    draft_answers: bool

    @classmethod
    def from_params(cls, params: Params) -> AnswerSettings:
        r = params.runtime
        return cls(
            params.retrieval,
            params.grounding,
            params.translation,
            params.evaluate.max_new_tokens,
            r.max_graphs,
            r.attn_implementation,
            r.precision,
            r.merge_lora,
            r.greedy_loop,
            r.draft_answers,
        )


class Answerer:
    """Loads a saved model once; :meth:`answer` takes episode objects (the episode JSONL format).

    Labels and questions are embedded with the model's own text encoder through the embedding cache,
    so strings never seen in training work as well as known ones. Answers are grounded in the
    episode's node labels as ``grounding`` says; ``explain`` adds, to each answer, the node it names,
    the action edge its verb was grounded in (if it was) and the frames the Q-Former attended most.
    The model is asked in its training labels where ``translation`` says (:mod:`dygenc.translation`);
    answers and explanations are in the episode's own.
    """

    ATTENDED_FRAMES = 3  # frames listed by an explanation

    def __init__(self, model_dir: str | Path, settings: AnswerSettings) -> None:
        self.model, tokenizer, self.config = load_model(model_dir, settings.attn_implementation, settings.merge_lora)
        self.settings = settings
        self.prompts = PromptBuilder(tokenizer, self.model.config.system_prompt)
        self.lap_pe_k = int(self.config["lap_pe_k"])
        self.embedder = Embedder(self.config["text_encoder"], self.config["text_encoder_dtype"])
        self.embedder.load_encoder()  # seconds: paid at load, never by the first new label or answer
        self.autocast = inference_autocast(self.model, settings.precision)
        self.grounder = Grounder.for_model(self.embedder, settings.grounding, self.config)
        self.translator = Translator.for_model(self.embedder, settings.translation, self.config)

    def answer(
        self,
        episode: object,
        questions: list[str] | None = None,
        where: str = "episode",
        retrieval: bool | None = None,
        explain: bool = False,
    ) -> list[dict]:
        """Answers ``questions`` (or the episode's own ``qa``) about one episode object. With
        ``explain`` each answer carries ``explanation``: ``node`` (the episode label the answer names,
        its cosine, the frames it appears in and its node id in each; null without labels) and
        ``attended_frames`` (frame ids and Q-Former attention weights, highest first; empty without
        a Q-Former)."""
        episode_id, frames, asked = parse_episode(episode, where)
        if questions:
            asked = [Question(question_id=f"{episode_id}/cli{i}", question=q) for i, q in enumerate(questions)]
        if not asked:
            raise DataError(f"{where}: episode {episode_id} has no 'qa' and no question was given")
        prepared = assemble_episode(episode_id, frames, asked, DropCounts())
        if prepared is None:
            raise DataError(f"{where}: episode {episode_id} has no frame with a non-empty graph")
        cap = self.settings.max_graphs
        for q in prepared.questions:
            if len(q.frame_ids) > cap:
                raise DataError(
                    f"{where}: episode {episode_id} has {len(q.frame_ids)} distinct graphs, more than the model's cap "
                    f"runtime.max_graphs={cap}"
                )
        pe = np.concatenate([laplacian_pe(f.graph, self.lap_pe_k) for f in prepared.frames])
        samples = list(expand_questions(prepared, pe))
        asked, translations = self.translator(samples)
        texts = [label for s in asked for f in s.frames for label in f.graph.nodes]
        texts += [label for s in asked for f in s.frames for _, _, label in f.graph.edges]
        questions = [s.question for s in asked]  # answers, choices: the collator's candidates
        texts += [t for q in questions for t in (q.question, q.answer, *q.choices) if t]
        unique = list(dict.fromkeys(texts))
        table = LabelTable(self.embedder.encoder_name, unique, self.embedder.embed(unique), self.embedder.dtype)
        if self.settings.retrieval.enabled if retrieval is None else retrieval:
            asked = [retrieve(s, table, self.settings.retrieval) for s in asked]
        layouts = Collator.answering_layouts(self.settings.greedy_loop and self.settings.draft_answers)
        phrases = self.config.get("answer_phrases", ())
        batch = Collator(table, self.model.config, cap, self.prompts, layouts, draft_phrases=phrases)(asked)
        with self.autocast():
            attention = node_attention_shares(self.model, batch, asked) if self.grounder.params.pointer_weight else None
            ids = self.model.generate(
                batch,
                self.settings.max_new_tokens,
                self.prompts.stop_ids,
                self.prompts.pad_id,
                loop=self.settings.greedy_loop,
            )
        generated = self.prompts.decode(ids)
        matches = self.grounder.match(generated, [episode_labels(s.frames) for s in asked], attention)
        attention = attention or [None] * len(samples)
        out, nodes, actions = [], [], []
        for own, s, t, answer, match, attended in zip(samples, asked, translations, generated, matches, attention):
            told, grounded, named, action = t.grounded(self.grounder, answer, match, s.frames, attended)
            record = {"episode_id": episode_id, "question": own.question.question, "answer": told}
            if self.settings.grounding.enabled:
                record["answer"], record["generated"] = grounded, told
            else:
                action = None
            out.append(record)
            nodes.append(named.located(own.frames) if named else None)
            actions.append(action.located(own.frames) if action else None)
        if explain:
            attended = self.attended_frames(batch, asked)
            for record, t, node, action, frames in zip(out, translations, nodes, actions, attended):
                translated = {"objects": t.objects, "actions": t.actions}
                record["explanation"] = {
                    "node": node,
                    "action": action,
                    "attended_frames": frames,
                    "translated": translated,
                }
        return out

    @torch.no_grad()
    def attended_frames(self, batch, samples) -> list[list[dict]]:
        """Per question the frames the Q-Former's cross-attention weighs most (mean over layers,
        heads and queries): ``{"frame_id", "weight"}``, highest first."""
        graph_path = self.model.graph_path
        if graph_path is None or graph_path.sequence_encoder is None:
            return [[] for _ in samples]
        with self.autocast():
            attention = graph_path(batch.graphs, batch.question_emb, return_attention=True).attention
        weights = torch.stack([a.float() for a in attention]).mean(dim=(0, 2, 3)).cpu()  # [B, m]
        out = []
        for row, s in zip(weights, samples):
            row = row[: len(s.frames)]
            top = torch.argsort(row, descending=True)[: self.ATTENDED_FRAMES].tolist()
            out.append([{"frame_id": s.frames[i].frame_id, "weight": round(float(row[i]), 4)} for i in top])
        return out
