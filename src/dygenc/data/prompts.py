"""The one prompt assembly, shared by training and inference, and the token layouts built from it.

A prompt is ``Based on scene graph, <graph>{graph}</graph>, {question}`` in the tokenizer's own chat
template (a plain fallback for base models), followed by the answer and the template's end-of-turn
marker when the answer is trained or scored. The graph part is ``k`` soft-token slots between the
graph special tokens (DyGEnc), the textualized graphs (text baselines), or nothing (question only).
:class:`PromptLayouts` lays a batch's prompts out as each use needs them.

Text that comes from users or data (questions, labels, answers) is tokenized with special-token
parsing off, so a question that contains ``<|im_end|>`` or ``<graph>`` stays plain text and can never
end the user turn or open a graph. Only the template around the user turn and our own graph markers
become control tokens. Tokenizers split at special tokens before anything else, so tokenizing the
pieces one by one gives the ids the whole text would.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

GRAPH_START, GRAPH_END = "<graph>", "</graph>"
# a packed row holds prompts up to this many times the longest one (wider: less padding, dearer attention)
PACK_WIDTH_FACTOR = 3.0


@dataclass
class EncodedPrompt:
    """Token ids of one prompt; ``soft_slots`` are the positions the soft graph tokens fill."""

    input_ids: list[int]
    soft_slots: range
    answer_ids: list[int]


@dataclass
class TokenBatch:
    """R token sequences for the LLM, T positions each; row r holds the soft tokens of question
    ``question_of[r]`` (one row per question, or one per answer choice).

    Soft tokens and scored tokens are addressed by flat indices (row * T + position) computed at
    collate time, so that the model gathers and scatters without any host round trip. The first
    ``shared_prefix`` positions hold the same tokens in every row (the template and the text before
    the graph), none of them soft or scored: the LLM may run them once for all rows. Left padding
    comes after them, so that the prompts still end together.

    A packed layout (``segments`` set) lays several prompts after the shared prefix of one row: each
    attends to the prefix and to itself only (:func:`~dygenc.model.llm.packed_attention`) at the
    positions it would have alone (``positions``), so that no row pads its short prompts to the
    longest. ``rows`` counts the prompts either way.
    """

    input_ids: Tensor  # [R, T]
    attention_mask: Tensor  # [R, T]
    question_of: Tensor  # [R] question of each row
    soft_dst: Tensor  # [K] flat positions that take a soft token
    soft_src: Tensor  # [K] which soft token: question * n_soft + slot
    target_pos: Tensor  # [N] flat positions whose *next* token is scored (empty without targets)
    targets: Tensor  # [N] the scored token ids
    target_row: Tensor  # [N] the row of each scored token
    shared_prefix: int = 0
    segments: Tensor | None = None  # [R', T] packed: the prompt each position holds (-1: prefix, padding)
    positions: Tensor | None = None  # [R', T] packed: each position's index in its own prompt

    @property
    def rows(self) -> int:
        return int(self.question_of.shape[0])

    def to(self, device) -> TokenBatch:
        moved = {name: value.to(device) for name, value in vars(self).items() if isinstance(value, Tensor)}
        return TokenBatch(**moved, shared_prefix=self.shared_prefix)


@dataclass
class Continuations:
    """R token sequences that continue prompts already in the LLM's cache (each answer choice after
    its question's prompt), right-padded to C tokens; every real token is scored."""

    input_ids: Tensor  # [R, C]
    attention_mask: Tensor  # [R, C]
    question_of: Tensor  # [R] prompt of each row

    def to(self, device) -> Continuations:
        return Continuations(**{name: value.to(device) for name, value in vars(self).items()})


@dataclass
class AnswerDrafts:
    """Token sequences an answer may copy (an episode's labels, a question's choices), each followed
    by the end-of-turn marker, as it would be generated: as the answer's first word (``opening``)
    and after a space inside the answer (``inner``); and the phrases answers put before a label
    (:func:`~dygenc.data.graphs.answer_phrases`), in the same two forms, without the marker."""

    opening: list[list[int]]
    inner: list[list[int]]
    phrase_opening: list[list[int]] = field(default_factory=list)
    phrase_inner: list[list[int]] = field(default_factory=list)


class PromptBuilder:
    """Tokenizes prompts for one tokenizer (which must already hold the graph special tokens)."""

    _USER = "\x00USER\x00"  # stands for the user turn while the template is rendered

    def __init__(self, tokenizer, system_prompt: str) -> None:
        self.tokenizer = tokenizer
        self.system_prompt = system_prompt
        self.graph_start = tokenizer.convert_tokens_to_ids(GRAPH_START)
        self.graph_end = tokenizer.convert_tokens_to_ids(GRAPH_END)
        self.pad_id = tokenizer.pad_token_id
        self.has_template = bool(getattr(tokenizer, "chat_template", None))
        self.turn_end = self._turn_end()
        self.turn_end_ids = tokenizer(self.turn_end, add_special_tokens=False).input_ids
        # generation stops at the end of the answer: the end-of-turn marker or end of text
        self.stop_ids = sorted({tokenizer.eos_token_id, *self.turn_end_ids[:1]} - {None})
        before, after = self.prompt_text(self._USER).split(self._USER)
        self.before_user = tokenizer(before, add_special_tokens=not self.has_template).input_ids
        self.after_user = tokenizer(after, add_special_tokens=False).input_ids
        self.graph_prefix = self.plain("Based on scene graph, ")

    def _turn_end(self) -> str:
        if not self.has_template:
            return self.tokenizer.eos_token or ""
        marker = "\x00ANSWER\x00"
        text = self.tokenizer.apply_chat_template(
            [{"role": "user", "content": "q"}, {"role": "assistant", "content": marker}], tokenize=False
        )
        return text.split(marker, 1)[1].strip() or (self.tokenizer.eos_token or "")

    def plain(self, text: str) -> list[int]:
        """Token ids of user or data text: special-token strings in it stay ordinary text."""
        return self.tokenizer(text, add_special_tokens=False, split_special_tokens=True).input_ids

    def prompt_text(self, user: str) -> str:
        if self.has_template:
            messages = [{"role": "system", "content": self.system_prompt}, {"role": "user", "content": user}]
            return self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        return f"{self.system_prompt}\n\n{user}\nAnswer: "

    def encode(
        self, question: str, num_soft_tokens: int = 0, graph_text: str | None = None, answer: str | None = None
    ) -> EncodedPrompt:
        """The graph part is ``num_soft_tokens`` slots, else ``graph_text`` (the text baselines), else none."""
        if num_soft_tokens:
            user = [*self.graph_prefix, self.graph_start, *[self.pad_id] * num_soft_tokens, self.graph_end]
            user += self.plain(f", {question}")
        elif graph_text is not None:
            user = self.plain(f"Based on scene graph, {graph_text}, {question}")
        else:
            user = self.plain(question)
        ids = self.before_user + user + self.after_user
        start = len(self.before_user) + len(self.graph_prefix) + 1
        slots = range(start, start + num_soft_tokens) if num_soft_tokens else range(0)
        return EncodedPrompt(ids, slots, self.answer_ids(answer) if answer is not None else [])

    def answer_ids(self, answer: str) -> list[int]:
        return self.plain(answer) + self.turn_end_ids

    def drafts(self, texts: list[str], phrases: Sequence[str] = ()) -> AnswerDrafts:
        """What an answer may copy (labels, choices) and the phrases that precede a label, as
        decoding drafts."""
        end = (self.turn_end_ids or [self.tokenizer.eos_token_id])[:1]
        unique = list(dict.fromkeys(texts))
        return AnswerDrafts(
            [self.plain(t) + end for t in unique],
            [self.plain(f" {t}") + end for t in unique],
            [self.plain(p) for p in phrases],
            [self.plain(f" {p}") for p in phrases],
        )

    def continuations(self, answers: list[str], question_of: list[int]) -> Continuations:
        """Each answer (with the end-of-turn marker, as trained) as the continuation of the prompt of
        question ``question_of[r]``."""
        sequences = [self.answer_ids(a) for a in answers]
        width = max(len(s) for s in sequences)
        ids = torch.full((len(sequences), width), self.pad_id, dtype=torch.long)
        mask = torch.zeros((len(sequences), width), dtype=torch.long)
        for r, sequence in enumerate(sequences):
            ids[r, : len(sequence)] = torch.tensor(sequence)
            mask[r, : len(sequence)] = 1
        return Continuations(ids, mask, torch.tensor(question_of, dtype=torch.long))

    def count_tokens(self, text: str) -> int:
        return len(self.plain(text))

    def decode(self, ids: Tensor) -> list[str]:
        """Generated ids [B, new] -> answer strings, cut at the first stop token."""
        texts = []
        for row in ids.tolist():
            stop = next((i for i, token in enumerate(row) if token in self.stop_ids), len(row))
            texts.append(self.tokenizer.decode(row[:stop], skip_special_tokens=True).strip())
        return texts

    def layout(
        self, prompts: list[EncodedPrompt], question_of: list[int], n_soft: int, left_pad: bool, pack: bool = False
    ) -> TokenBatch:
        """Lays R encoded prompts (each continued by its ``answer_ids``, which become the targets) out
        in one :class:`TokenBatch`, the rows' common prefix (``shared_prefix``) at the start of every
        row. Left padding puts every prompt's end at the last position, as generation needs; right
        padding keeps the answer positions of teacher forcing simple; ``pack`` puts several prompts
        after the prefix of one row (:func:`pack_rows`), for teacher forcing."""
        if pack and left_pad:
            raise ValueError("a packed layout has no left padding: each prompt ends where the next begins")
        sequences = [p.input_ids + p.answer_ids for p in prompts]
        shared = _shared_prefix(prompts)
        tails = [len(s) - shared for s in sequences]
        if pack:
            placed = pack_rows(tails)
            width = shared + max(start + tail for (_, start), tail in zip(placed, tails))
            n_rows = max(row for row, _ in placed) + 1
        else:
            width = shared + max(tails)
            placed = [(r, width - shared - tail if left_pad else 0) for r, tail in enumerate(tails)]
            n_rows = len(prompts)
        ids = torch.full((n_rows, width), self.pad_id, dtype=torch.long)
        mask = torch.zeros((n_rows, width), dtype=torch.long)
        ids[:, :shared] = torch.tensor(sequences[0][:shared], dtype=torch.long)
        mask[:, :shared] = 1
        segments = torch.full((n_rows, width), -1, dtype=torch.long) if pack else None
        positions = torch.arange(width).repeat(n_rows, 1) if pack else None
        soft_dst, soft_src, target_pos, targets, target_row = [], [], [], [], []
        for r, (prompt, sequence, (row, offset)) in enumerate(zip(prompts, sequences, placed)):
            # index i >= shared of the sequence sits at column offset + i of row `row`
            columns = slice(offset + shared, offset + len(sequence))
            ids[row, columns] = torch.tensor(sequence[shared:])
            mask[row, columns] = 1
            if pack:
                segments[row, columns] = r
                positions[row, columns] = torch.arange(shared, len(sequence))
            for slot, position in enumerate(prompt.soft_slots):
                soft_dst.append(row * width + offset + position)
                soft_src.append(question_of[r] * n_soft + slot)
            first_answer = offset + len(prompt.input_ids)
            for i, token in enumerate(prompt.answer_ids):
                target_pos.append(row * width + first_answer + i - 1)  # position p predicts token p + 1
                targets.append(token)
                target_row.append(r)

        def longs(values: list[int]) -> Tensor:
            return torch.tensor(values, dtype=torch.long)

        return TokenBatch(
            ids,
            mask,
            longs(question_of),
            longs(soft_dst),
            longs(soft_src),
            longs(target_pos),
            longs(targets),
            longs(target_row),
            shared,
            segments,
            positions,
        )


def pack_rows(lengths: list[int], width_factor: float = PACK_WIDTH_FACTOR) -> list[tuple[int, int]]:
    """Where each of R token runs of ``lengths`` goes in a packed layout: (row, start). The rows are
    as few as hold the runs at ``width_factor`` times the longest run each, filled longest run first
    into the emptiest row, so that they end close together (little padding) and attention, which
    grows with a row's width, stays cheap."""
    n_rows = max(1, min(len(lengths), math.ceil(sum(lengths) / (width_factor * max(lengths)))))
    fill = [0] * n_rows
    placed: list[tuple[int, int]] = [(0, 0)] * len(lengths)
    for r in sorted(range(len(lengths)), key=lambda r: -lengths[r]):
        row = min(range(n_rows), key=fill.__getitem__)
        placed[r] = (row, fill[row])
        fill[row] += lengths[r]
    return placed


def _shared_prefix(prompts: list[EncodedPrompt]) -> int:
    """How many leading tokens all prompts have in common, short of a soft slot and of each prompt's
    last token (whose output predicts the answer's first token)."""
    first = prompts[0].input_ids
    shared = len(first) - 1
    for prompt in prompts:
        ids = prompt.input_ids
        same = next((i for i, (a, b) in enumerate(zip(first, ids)) if a != b), len(ids))
        shared = min(shared, same, len(ids) - 1, *prompt.soft_slots[:1])
    return max(shared, 0)


@dataclass
class PromptInput:
    """What one question's prompts are built from."""

    question: str
    answer: str | None
    choices: list[str]
    copyable: list[str]  # what its answer may copy (the episode's labels, the choices): decoding drafts
    soft_tokens: int
    graph_text: str | None = None  # the text baselines' graphs


class PromptLayouts:
    """The token layouts of a batch's prompts, each as a use needs it: ``answer`` (prompt + answer,
    teacher forcing), ``prompt`` (left-padded, generation), ``choices`` (each choice after its
    prompt, multiple-choice scoring) and ``drafts`` (what each answer may copy and the
    ``draft_phrases`` the trained model's answers put before a label: decoding drafts).
    ``pack_answers`` packs the ``answer`` layout (an LLM whose attention takes custom masks)."""

    KINDS = ("answer", "prompt", "choices", "drafts")

    def __init__(
        self,
        prompts: PromptBuilder,
        kinds: Sequence[str],
        draft_phrases: Sequence[str] = (),
        pack_answers: bool = False,
    ) -> None:
        unknown = set(kinds) - set(self.KINDS)
        if unknown:
            raise ValueError(f"unknown layouts {sorted(unknown)}; choose from {self.KINDS}")
        if {"choices", "drafts"} & set(kinds) and "prompt" not in kinds:
            raise ValueError("the choices and drafts layouts continue the prompt layout: ask for it too")
        self.prompts = prompts
        self.kinds = tuple(kinds)
        self.draft_phrases = list(draft_phrases)
        self.pack_answers = pack_answers

    @classmethod
    def answering(
        cls, prompts: PromptBuilder, draft_phrases: Sequence[str] = (), choices: bool = False, drafts: bool = True
    ) -> PromptLayouts:
        """The layouts of greedy answering: the prompt, with the choices to score and the drafts to verify."""
        kinds = ("prompt",) + (("choices",) if choices else ()) + (("drafts",) if drafts else ())
        return cls(prompts, kinds, draft_phrases)

    def __call__(self, inputs: Sequence[PromptInput]) -> dict[str, Any]:
        """The :class:`~dygenc.data.batch.Batch` fields of the layouts asked for."""
        p, n_soft, everyone = self.prompts, max(i.soft_tokens for i in inputs), list(range(len(inputs)))
        out: dict[str, Any] = {}
        if "answer" in self.kinds:
            encoded = [p.encode(i.question, i.soft_tokens, i.graph_text, i.answer or "") for i in inputs]
            out["answer_tokens"] = p.layout(encoded, everyone, n_soft, left_pad=False, pack=self.pack_answers)
        if "prompt" in self.kinds:
            encoded = [p.encode(i.question, i.soft_tokens, i.graph_text) for i in inputs]
            out["prompt_tokens"] = p.layout(encoded, everyone, n_soft, left_pad=True)
        if "choices" in self.kinds:
            choices = [(b, choice) for b, i in enumerate(inputs) for choice in i.choices]
            if choices:
                owners, texts = zip(*choices)
                out["choice_tokens"] = p.continuations(list(texts), list(owners))
        if "drafts" in self.kinds:
            out["answer_drafts"] = [p.drafts(i.copyable, self.draft_phrases) for i in inputs]
        return out
