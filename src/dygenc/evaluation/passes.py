"""The passes of an evaluation, one split at a time: the model's answers and multiple-choice picks
(through the one answering path), the shuffled-graph counterfactual, the retrieval comparison and
the text metrics, and the block of figures they make in ``metrics/eval.json``."""

from __future__ import annotations

import hashlib
import random
from dataclasses import replace

from dygenc.answering import Answerer
from dygenc.data.batch import record, sequence_text
from dygenc.data.embeddings import LabelTable
from dygenc.data.shards import QuestionSample
from dygenc.evaluation.metrics import mark, metric_means, tables, template_tables, text_metrics
from dygenc.params import Params
from dygenc.retrieval import RetrievalStats, retrieve


def predictions(answerer: Answerer, samples: list[QuestionSample], table: LabelTable, params: Params) -> list[dict]:
    """One marked record per question: its ids, type, categories, texts, the answer given
    (``prediction``), as generated and as grounded, its length in tokens, the label and action it
    was grounded in, whether it was translated, the best-scoring choice (``mc_choice``) and the
    LLM's input tokens for its graphs."""
    cfg = params.evaluate
    answers = answerer.answer(
        samples, table, batch_size=cfg.batch_size, choice_pointer_weight=cfg.choice_pointer_weight
    )
    tokens = input_tokens(answerer, samples)
    records = []
    for sample, answer, counted in zip(samples, answers, tokens):
        choices = sample.question.choices
        records.append(
            {
                **record(sample),
                "prediction": answer.text,
                "generated": answer.generated,
                "grounded": answer.grounded,
                "answer_tokens": answer.tokens,
                "mc_choice": choices[answer.choice] if answer.choice is not None else None,
                "grounded_label": answer.node.label if answer.node else None,
                "grounding_similarity": answer.node.similarity if answer.node else None,
                "grounded_action": answer.action.action if answer.action else None,
                "translated": bool(answer.translation),
                **counted,
            }
        )
    return mark(records)


def input_tokens(answerer: Answerer, samples: list[QuestionSample]) -> list[dict[str, int]]:
    """Per question what its graphs cost the LLM (``graph_tokens``: the soft tokens with ``<graph>``
    and ``</graph>``, or the graphs as text for the text baselines) against the same graphs as text
    (``full_text_tokens``): the compression."""
    config, prompts = answerer.model.config, answerer.prompts
    out = []
    for sample in samples:
        full = prompts.count_tokens(sequence_text(sample))
        soft = config.soft_tokens_per_question(len(sample.frames))
        graph = soft + 2 if soft else (full if config.graph_text_in_prompt else 0)
        out.append({"graph_tokens": graph, "full_text_tokens": full})
    return out


def shuffled_graphs(samples: list[QuestionSample], seed: int) -> list[QuestionSample]:
    """Each question paired with the graph sequence of a question from another episode."""
    rng = random.Random(seed)
    order = list(range(len(samples)))
    rng.shuffle(order)
    donors = order[1:] + order[:1]  # a cyclic shift of a random order: nobody keeps their own
    for i in range(len(order)):
        a, b = order[i], donors[i]
        if samples[a].episode_id == samples[b].episode_id:  # move to the next donor of another episode
            for j in range(len(order)):
                c = donors[(i + j) % len(order)]
                if samples[c].episode_id != samples[a].episode_id:
                    donors[i] = c
                    break
    paired = dict(zip(order, donors))
    return [
        replace(s, frames=samples[paired[i]].frames, t_norm=samples[paired[i]].t_norm, lap_pe=samples[paired[i]].lap_pe)
        for i, s in enumerate(samples)
    ]


def question_set(samples: list[QuestionSample]) -> str:
    """A digest of the evaluated question ids: two evaluations compare only on the same set."""
    return hashlib.sha256("\n".join(s.question.question_id for s in samples).encode()).hexdigest()[:16]


def scores(records: list[dict]) -> dict:
    """Every metric overall, per type (or AGQA category) and, where the data names them, per template."""
    by_template = template_tables(records)
    return {
        "metrics": metric_means(records),
        "by_type": tables(records),
        **({"by_template": by_template} if by_template else {}),
    }


def grounding_report(records: list[dict]) -> dict:
    """Accuracy and exact match of the answers as generated and as grounded (whether or not
    grounding is on), the share grounding changed and the share whose verb it grounded."""
    n = max(1, len(records))
    out: dict = {
        "changed": sum(r["grounded"] != r["generated"] for r in records) / n,
        "actions_grounded": sum(r["grounded_action"] is not None for r in records) / n,
    }
    for name in ("generated", "grounded"):
        means = metric_means(mark([{**r, "prediction": r[name]} for r in records]))
        out[f"accuracy_{name}"] = means["accuracy"]
        out[f"exact_match_{name}"] = means["exact_match"]
    return out


def evaluate_split(
    answerer: Answerer, samples: list[QuestionSample], table: LabelTable, params: Params, reported: bool
) -> tuple[dict, list[dict]]:
    """One split's block of figures and its prediction records. The reported split also compares
    PCST retrieval (``evaluate.compare_retrieval``) and computes the text metrics."""
    cfg, retrieval = params.evaluate, params.retrieval
    stats = RetrievalStats()
    compared = reported and cfg.compare_retrieval
    retrieved = [retrieve(s, table, retrieval, stats) for s in samples] if retrieval.enabled or compared else None
    answered = retrieved if retrieval.enabled else samples
    records = predictions(answerer, answered, table, params)
    config = answerer.model.config
    reads_graphs = config.uses_graph_encoder or config.graph_text_in_prompt
    # without graphs the counterfactual is the model itself
    shuffled = (
        predictions(answerer, shuffled_graphs(answered, cfg.shuffle_seed), table, params) if reads_graphs else records
    )
    n = max(1, len(records))
    graph = sum(r["graph_tokens"] for r in records) / n
    full_text = sum(r["full_text_tokens"] for r in records) / n
    points = answerer.points
    block = {
        "n_questions": len(records),
        "question_set": question_set(samples),
        "chance_multiple_choice": sum(1 / len(r["choices"]) for r in records if r["choices"]) / n,
        **scores(records),
        "shuffled_graphs": scores(shuffled),
        "llm_input_tokens": {"graph": graph, "full_text": full_text},
        "compression": graph / max(1e-9, full_text),
        "grounding": {
            "enabled": params.grounding.enabled,
            "pointer_weight": params.grounding.pointer_weight if points else 0.0,
            "choice_pointer_weight": cfg.choice_pointer_weight if points else 0.0,
            "actions": params.grounding.actions,
            **grounding_report(records),
        },
        "translation": {
            "inflected_actions": params.translation.inflected_actions,
            "objects": bool(answerer.translator.objects),
            "actions": bool(answerer.translator.actions),
            "translated": sum(r["translated"] for r in records) / n,
        },
    }
    if compared:
        other = predictions(answerer, samples if retrieval.enabled else retrieved, table, params)
        on, off = (records, other) if retrieval.enabled else (other, records)
        block["retrieval"] = {
            "enabled": retrieval.enabled,
            "accuracy_with": metric_means(on)["accuracy"],
            "accuracy_without": metric_means(off)["accuracy"],
            **stats.to_json(),
        }
    if reported and cfg.text_metrics:
        predicted, answers = [r["prediction"] for r in records], [r["answer"] or "" for r in records]
        block["text"] = text_metrics(predicted, answers, cfg.bertscore_model)
    return block, records
