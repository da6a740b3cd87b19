"""The one answering path: a trained model answers questions about episodes. Evaluation,
``dygenc answer`` and the MLflow pyfunc all answer through :class:`Answerer`.

A question is asked in the model's training labels (:mod:`dygenc.translation`), collated with its
graphs, answered by greedy decoding, grounded in its episode's graph (:mod:`dygenc.grounding`) and
told back in the episode's own labels. Strings the model never saw (a robot's labels, a translated
question) are embedded on the fly through the text encoder's cache.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dygenc.data.batch import Batch, Collator, batch_texts
from dygenc.data.clauses import split_anchor
from dygenc.data.embeddings import Embedder, LabelTable, laplacian_pe, table_of
from dygenc.data.episodes import parse_episode
from dygenc.data.graphs import DropCounts, Question, assemble_episode, episode_labels
from dygenc.data.prompts import PromptBuilder, PromptLayouts
from dygenc.data.shards import QuestionSample, expand_questions
from dygenc.errors import DataError, ParamsError
from dygenc.grounding import ActionMatch, Grounder, LabelAttention, Match, named_label, node_attention_shares
from dygenc.model.checkpoint import load_model
from dygenc.model.dygenc import DyGEnc
from dygenc.model.llm import CopyPrior, Prefix, verifies_drafts
from dygenc.params import GroundingParams, Params, RetrievalParams, TranslationParams, build_section
from dygenc.precision import inference_autocast
from dygenc.retrieval import retrieve
from dygenc.translation import Translation, Translator


@dataclass
class AnswerSettings:
    """How a saved model answers: the params evaluation answered with, recorded with a registered
    model so that serving answers as the evaluation did."""

    retrieval: RetrievalParams
    grounding: GroundingParams
    translation: TranslationParams
    max_new_tokens: int
    max_graphs: int
    attn_implementation: str
    precision: str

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
        )

    @classmethod
    def from_json(cls, values: dict, source: str) -> AnswerSettings:
        """The settings a registered model recorded (``dataclasses.asdict`` of them); every field
        must be there, as in params.yaml."""
        try:
            return build_section(cls, values, "")
        except ParamsError as err:
            raise DataError(f"{source}: {err}") from None


@dataclass
class Answer:
    """One question's answer, told in its episode's own labels."""

    text: str  # the answer given: grounded, or as generated where grounding is off
    generated: str
    grounded: str
    node: Match | None  # the episode label it names
    action: ActionMatch | None  # the action its verb was given (None: it kept its verb)
    translation: Translation  # the labels the model was asked in instead of the episode's own
    tokens: int  # generated tokens, the end-of-turn marker excluded
    choice: int | None = None  # the best-scoring choice, where choices were scored
    attended_frames: list[dict] = field(default_factory=list)  # where explained: the frames attended most
    anchor_frames: list[dict] = field(default_factory=list)  # where explained: the frames the anchor was found in


class Answerer:
    """A saved model loaded once, answering as ``settings`` say.

    ``merge_lora``, ``greedy_loop`` and ``drafts`` choose the decoding path: all true (the default)
    folds the LoRA adapter into the LLM's weights, decodes with a plain greedy loop over the KV
    cache and verifies drafts of what the answer may copy; all false is the reference path (the
    adapter beside the LLM, Hugging Face ``generate``), which gives the same tokens.
    """

    ATTENDED_FRAMES = 3  # frames listed by an explanation

    def __init__(
        self,
        model_dir: str | Path,
        settings: AnswerSettings,
        *,
        merge_lora: bool = True,
        greedy_loop: bool = True,
        drafts: bool = True,
    ) -> None:
        self.model, tokenizer, self.config = load_model(model_dir, settings.attn_implementation, merge_lora)
        self.prompts = PromptBuilder(tokenizer, self.model.config.system_prompt)
        self.embedder = Embedder(self.config["text_encoder"], self.config["text_encoder_dtype"])
        self.embedder.load_encoder()  # paid at load, never by the first new label
        self.autocast = inference_autocast(self.model, settings.precision)
        self.greedy_loop = greedy_loop
        self.draft_phrases = self.config["answer_phrases"] if drafts and greedy_loop else None
        self.configure(settings)

    def configure(self, settings: AnswerSettings) -> Answerer:
        """Answers with other settings from now on (the same loaded model)."""
        self.settings = settings
        self.grounder = Grounder.for_model(self.embedder, settings.grounding, self.config)
        self.translator = Translator.for_model(self.embedder, settings.translation, self.config)
        return self

    @property
    def points(self) -> bool:
        """Whether the graph path can point at nodes (question pooling and a Q-Former)."""
        return self.model.graph_path is not None and self.model.graph_path.points_at_nodes

    def answer(
        self,
        samples: Sequence[QuestionSample],
        table: LabelTable | None = None,
        *,
        batch_size: int = 32,
        choice_pointer_weight: float | None = None,
        explain: bool = False,
    ) -> list[Answer]:
        """One :class:`Answer` per question. ``table`` holds embeddings of the samples' strings
        (others are embedded on the fly); ``choice_pointer_weight`` also scores each question's
        choices (:func:`choice_scores`); ``explain`` adds the frames the Q-Former attended most."""
        asked, translations = self.translator(samples)
        table = table_of(batch_texts(asked), self.embedder, table)
        choices = choice_pointer_weight is not None

        def collator(drafts: bool) -> Collator:
            layouts = PromptLayouts.answering(self.prompts, self.draft_phrases or (), choices, drafts)
            return Collator(table, self.model.config, self.settings.max_graphs, layouts)

        # drafts are spelled out only for a batch small enough that decoding verifies them
        drafted, plain = collator(self.draft_phrases is not None), collator(False)
        # questions of about the same length go together: the left padding their prefill runs stays small
        order = sorted(range(len(asked)), key=lambda i: self.prompts.count_tokens(asked[i].question.question))
        out: list[Answer | None] = [None] * len(asked)
        for start in range(0, len(order), batch_size):
            rows = order[start : start + batch_size]
            part, told = [asked[i] for i in rows], [translations[i] for i in rows]
            collate = drafted if verifies_drafts(self.model.llm, len(part)) else plain
            for i, answer in zip(rows, self._answer_batch(collate(part), part, told, choice_pointer_weight, explain)):
                out[i] = answer
        return out

    def _answer_batch(
        self,
        batch: Batch,
        samples: list[QuestionSample],
        translations: list[Translation],
        choice_pointer_weight: float | None,
        explain: bool,
    ) -> list[Answer]:
        """One collated batch of translated questions answered, grounded and told back."""
        grounding_points = self.points and bool(self.settings.grounding.pointer_weight)
        choices_point = self.points and bool(choice_pointer_weight)
        copies = bool(self.settings.grounding.copy_weight)
        with self.autocast():
            pointing = self.points and (grounding_points or choices_point or copies)
            shares = node_attention_shares(self.model, batch, samples) if pointing else None
            soft = self.model.soft_tokens(batch)
            chosen, prefix = [None] * len(samples), None
            if choice_pointer_weight is not None:  # from a plain prefill, before decoding extends it
                prefix = self.model.prefill(batch, soft)
                pointer = shares if choices_point else None
                chosen = choice_scores(self.model, batch, prefix, samples, pointer, choice_pointer_weight)
            ids = self.model.generate(
                batch,
                self.settings.max_new_tokens,
                self.prompts.stop_ids,
                self.prompts.pad_id,
                soft,
                loop=self.greedy_loop,
                prefix=prefix if self.greedy_loop else None,
                copy=self.copy_prior(samples, shares) if copies else None,
            )
            attended = self.attended_frames(batch, samples) if explain else [[] for _ in samples]
            anchors = self.anchor_frames(batch, samples) if explain else [[] for _ in samples]
        generated = self.prompts.decode(ids)
        lengths = [next((i for i, t in enumerate(r) if t in self.prompts.stop_ids), len(r)) for r in ids.tolist()]
        pointer = shares if grounding_points else None
        matches = self.grounder.match(
            generated, [episode_labels(s.frames) for s in samples], pointer, [s.question.question for s in samples]
        )
        out = []
        for i, (sample, translation, text, match) in enumerate(zip(samples, translations, generated, matches)):
            told = translation.grounded(self.grounder, text, match, sample.frames, pointer[i] if pointer else None)
            out.append(
                Answer(
                    text=told.grounded if self.settings.grounding.enabled else told.generated,
                    generated=told.generated,
                    grounded=told.grounded,
                    node=told.node,
                    action=told.action,
                    translation=translation,
                    tokens=lengths[i],
                    choice=chosen[i],
                    attended_frames=attended[i],
                    anchor_frames=anchors[i],
                )
            )
        return out

    def copy_prior(self, samples: Sequence[QuestionSample], shares: list[LabelAttention] | None) -> CopyPrior:
        """What each answer may copy while it is decoded: its episode's labels, weighted by the
        graph path's attention on them (``shares``; equal weights for a model that cannot point)."""
        opening, inner, weights = [], [], []
        for i, sample in enumerate(samples):
            labels = episode_labels(sample.frames)
            drafts = self.prompts.drafts(labels)
            opening.append(drafts.opening)
            inner.append(drafts.inner)
            attention = [shares[i].share(label) for label in labels] if shares is not None else [1.0] * len(labels)
            total = sum(attention)
            weights.append([a / total if total > 0 else 1 / len(labels) for a in attention])
        return CopyPrior(opening, inner, weights, self.settings.grounding.copy_weight)

    def answer_episode(
        self,
        episode: object,
        questions: list[str] | None = None,
        where: str = "episode",
        retrieval: bool | None = None,
        explain: bool = False,
    ) -> list[dict]:
        """Answers ``questions`` (or the episode's own ``qa``) about one episode object (the episode
        JSONL format): per question ``episode_id``, ``question``, ``answer`` (and ``generated``
        where grounding is on). With ``explain`` each answer carries ``explanation``: ``node``
        (the episode label it names, its cosine, the frames it appears in and its node id in each;
        null without labels), ``action`` (the action edge its verb was given, null where it kept
        its verb), ``attended_frames`` (frame ids and Q-Former attention weights, highest first;
        empty without a Q-Former), ``anchor`` (the question's anchor clause and the frames the anchor
        time found it in, highest first; null without an anchor or the anchor time) and
        ``translated`` (the episode's labels the model was asked in training labels)."""
        samples = self.episode_questions(episode, questions, where)
        table = None
        if self.settings.retrieval.enabled if retrieval is None else retrieval:
            table = table_of(batch_texts(samples), self.embedder)
            samples = [retrieve(s, table, self.settings.retrieval) for s in samples]
        grounding = self.settings.grounding.enabled
        out = []
        for sample, answer in zip(samples, self.answer(samples, table, explain=explain)):
            record = {"episode_id": sample.episode_id, "question": sample.question.question, "answer": answer.text}
            if grounding:
                record["generated"] = answer.generated
            if explain:
                action = answer.action if grounding else None
                record["explanation"] = {
                    "node": answer.node.located(sample.frames) if answer.node else None,
                    "action": action.located(sample.frames) if action else None,
                    "attended_frames": answer.attended_frames,
                    "anchor": {"clause": split_anchor(sample.question.question)[1], "frames": answer.anchor_frames}
                    if answer.anchor_frames
                    else None,
                    "translated": {
                        "inflected": answer.translation.inflected,
                        "objects": answer.translation.objects,
                        "actions": answer.translation.actions,
                    },
                }
            out.append(record)
        return out

    def episode_questions(self, episode: object, questions: list[str] | None, where: str) -> list[QuestionSample]:
        """An episode object's questions (``questions``, else its ``qa``) prepared as ``prepare``
        prepares them: empty and repeated frames dropped, Laplacian PE, normalized times."""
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
        k = int(self.config["lap_pe_k"])
        return list(expand_questions(prepared, np.concatenate([laplacian_pe(f.graph, k) for f in prepared.frames])))

    @torch.no_grad()
    def attended_frames(self, batch: Batch, samples: Sequence[QuestionSample]) -> list[list[dict]]:
        """Per question the frames the Q-Former's cross-attention weighs most (mean over layers,
        heads and queries): ``{"frame_id", "weight"}``, highest first."""
        graph_path = self.model.graph_path
        if graph_path is None or graph_path.sequence_encoder is None:
            return [[] for _ in samples]
        attention = graph_path(batch.graphs, batch.question_emb, return_attention=True).attention
        weights = torch.stack([a.float() for a in attention]).mean(dim=(0, 2, 3)).cpu()  # [B, m]
        return [self._top_frames(row, s) for row, s in zip(weights, samples)]

    @torch.no_grad()
    def anchor_frames(self, batch: Batch, samples: Sequence[QuestionSample]) -> list[list[dict]]:
        """Per question the frames the anchor time located its anchor clause in (``{"frame_id",
        "weight"}``, highest first); empty for a question without one."""
        graph_path = self.model.graph_path
        if graph_path is None or graph_path.anchor_time is None:
            return [[] for _ in samples]
        graphs = batch.graphs
        located = graph_path.anchor_time.locate(graphs, graphs.sequence < 0).float().cpu()  # [B, m]
        return [
            self._top_frames(row, s) if has else [] for row, s, has in zip(located, samples, graphs.has_anchor.tolist())
        ]

    def _top_frames(self, weights: torch.Tensor, sample: QuestionSample) -> list[dict]:
        """The ``ATTENDED_FRAMES`` frames of ``sample`` that ``weights`` [m] weighs most, highest first."""
        weights = weights[: len(sample.frames)]
        top = torch.argsort(weights, descending=True)[: self.ATTENDED_FRAMES].tolist()
        return [{"frame_id": sample.frames[i].frame_id, "weight": round(float(weights[i]), 4)} for i in top]


def choice_scores(
    model: DyGEnc,
    batch: Batch,
    prefix: Prefix,
    samples: Sequence[QuestionSample],
    shares: list[LabelAttention] | None,
    weight: float,
) -> list[int | None]:
    """STAR's multiple-choice protocol: each choice's mean log-likelihood per token (the answer and
    the end-of-turn marker) after the same prompt and soft tokens, read from the prompts' cache,
    plus ``weight`` x the share of the question's node attention (``shares``) on the episode label
    the choice names; per question the index of the best choice (None without choices)."""
    if batch.choice_tokens is None:
        return [None] * batch.size
    best: list[int | None] = [None] * batch.size
    best_score = [float("-inf")] * batch.size
    first: dict[int, int] = {}  # each question's rows are consecutive, its choices in order
    owners = batch.choice_tokens.question_of.tolist()
    labels = [episode_labels(s.frames) for s in samples] if shares is not None and weight else None
    for row, (question, score) in enumerate(zip(owners, model.choice_logprobs(batch, prefix).tolist())):
        first.setdefault(question, row)
        if labels is not None:
            named = named_label(samples[question].question.choices[row - first[question]], labels[question])
            score += weight * shares[question].share(named)
        if score > best_score[question]:
            best[question], best_score[question] = row - first[question], score
    return best


def input_records(model_input: Any) -> list[dict]:
    """The records of a call (a DataFrame, a dict or a list of dicts: what serving and callers
    send). A DataFrame fills the fields a record lacks with NaN: those count as absent."""
    if hasattr(model_input, "to_dict"):
        import pandas as pd

        rows = model_input.to_dict(orient="records")
        return [{k: v for k, v in row.items() if not (pd.api.types.is_scalar(v) and pd.isna(v))} for row in rows]
    if isinstance(model_input, dict):
        return [model_input]
    if isinstance(model_input, list):
        return list(model_input)
    raise DataError(f"expected episode records, got {type(model_input).__name__}")


def answer_records(
    answerer: Answerer, model_input: Any, retrieval: bool | None = None, explain: bool = False
) -> list[dict]:
    """Answers every record (``episode``: an episode object or its JSON text; optionally
    ``question`` and ``explain``, which overrides the call's); a bad record raises
    :class:`DataError` naming the record and the problem."""
    out = []
    for i, record in enumerate(input_records(model_input)):
        if not isinstance(record, dict):
            raise DataError(f"record {i}: expected an object with 'episode' (and optionally 'question')")
        episode = record.get("episode")
        if isinstance(episode, str):
            try:
                episode = json.loads(episode)
            except json.JSONDecodeError as err:
                raise DataError(f"record {i}: 'episode' is not valid JSON ({err.msg})") from None
        if episode is None:
            raise DataError(f"record {i}: missing field 'episode'")
        question = record.get("question")
        if question is not None and not isinstance(question, str):
            raise DataError(f"record {i}: field 'question' must be a string, got {json.dumps(question, default=repr)}")
        explained = record.get("explain", explain)
        if not isinstance(explained, bool):
            raise DataError(
                f"record {i}: field 'explain' must be true or false, got {json.dumps(explained, default=repr)}"
            )
        questions = [question] if question else None
        out += answerer.answer_episode(episode, questions, f"record {i}", retrieval, explained)
    return out
