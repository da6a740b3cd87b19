"""The ``evaluate`` stage: greedy answers and multiple-choice scores on the evaluated splits (the
reported one first: ``test``; ``val`` beside it), the four metrics overall and per type / category,
each again with every question paired with another episode's graphs (the shuffled-graph
counterfactual), subgraph retrieval and text metrics on the reported split, DVC plots and the same
figures in MLflow.

The evaluated model is the folder the train stage wrote, with its own recorded config: the only
params read are the evaluation's, retrieval's and the runtime's.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from dygenc.data.batch import Batch, Collator
from dygenc.data.datamodule import batches
from dygenc.data.embeddings import Embedder, LabelTable
from dygenc.data.graphs import episode_labels
from dygenc.data.prompts import PromptBuilder
from dygenc.data.shards import QuestionSample, QuestionStream, split_dirs
from dygenc.evaluation.metrics import METRICS, mark, metric_means, tables, template_tables, text_metrics
from dygenc.grounding import Grounder, LabelAttention, named_label, node_attention_shares
from dygenc.io import atomic_dir, atomic_file, write_json
from dygenc.model.checkpoint import load_model
from dygenc.model.dygenc import DyGEnc
from dygenc.model.llm import Prefix
from dygenc.params import EvaluateParams, Params
from dygenc.precision import inference_autocast
from dygenc.retrieval import RetrievalStats, retrieve
from dygenc.tracking import log_datasets, tracking_uri
from dygenc.translation import Translator


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="trained model folder (output of `dygenc train`)")
    parser.add_argument("--shards", required=True)
    parser.add_argument("--embeddings", required=True)
    parser.add_argument("--out", required=True, help="folder for the predictions")
    parser.add_argument("--metrics", required=True, help="metrics JSON: every figure")
    parser.add_argument("--summary", help="headline figures JSON (what `dvc metrics show` prints)")
    parser.add_argument("--plots", help="folder for DVC plot data")


def main(args: argparse.Namespace, params: Params) -> None:
    run(params, args.model, args.shards, args.embeddings, args.out, args.metrics, args.plots, args.summary)


def choice_scores(
    model: DyGEnc,
    batch: Batch,
    prefix: Prefix,
    samples: list[QuestionSample],
    shares: list[LabelAttention] | None = None,
    weight: float = 0.0,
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
            named = named_label(batch.records[question]["choices"][row - first[question]], labels[question])
            score += weight * shares[question].share(named)
        if score > best_score[question]:
            best[question], best_score[question] = row - first[question], score
    return best


@dataclass
class Evaluator:
    """A saved model with what evaluation answers it with: its prompts, a collator of the answering
    layouts (and choices), its grounder and its translator."""

    model: DyGEnc
    prompts: PromptBuilder
    collate: Collator
    grounder: Grounder
    translator: Translator
    autocast: Callable
    config: dict  # the model folder's record

    @classmethod
    def load(cls, params: Params, model_dir: str, embeddings: str) -> Evaluator:
        runtime = params.runtime
        model, tokenizer, config = load_model(model_dir, runtime.attn_implementation, runtime.merge_lora)
        embedder = Embedder(config["text_encoder"], config["text_encoder_dtype"])
        translator = Translator.for_model(embedder, params.translation, config)
        prompts = PromptBuilder(tokenizer, model.config.system_prompt)
        collate = Collator(
            LabelTable.load(embeddings),
            model.config,
            runtime.max_graphs,
            prompts,
            Collator.answering_layouts(runtime.greedy_loop and runtime.draft_answers, choices=True),
            count_text_tokens=True,
            embedder=embedder if translator else None,  # translated questions are new strings
            draft_phrases=config.get("answer_phrases", ()),
        )
        grounder = Grounder.for_model(embedder, params.grounding, config)
        return cls(model, prompts, collate, grounder, translator, inference_autocast(model, runtime.precision), config)

    def predict(self, samples: list[QuestionSample], cfg: EvaluateParams, loop: bool) -> list[dict]:
        """One record per question: its ids, type, categories, answer, token counts, the greedy
        prediction (``generated`` before grounding) and its length in tokens, the episode label it
        names (``grounded_label``, its cosine ``grounding_similarity``), and the best-scoring choice.
        The model answers the questions as the translator translates them; records tell them in
        their own labels."""
        model, prompts, grounder = self.model, self.prompts, self.grounder
        asked, translations = self.translator(samples)
        records, attention = [], []
        points = grounder.params.pointer_weight or cfg.choice_pointer_weight
        for batch in batches(asked, self.collate, cfg.batch_size):
            part = asked[len(records) : len(records) + batch.size]
            with self.autocast():
                shares = node_attention_shares(model, batch, part) if points else None
                attention.append(shares)
                soft = model.soft_tokens(batch)
                prefix = model.prefill(batch, soft)
                # before decoding, which extends the prefix's cache
                best = choice_scores(model, batch, prefix, part, shares, cfg.choice_pointer_weight)
                ids = model.generate(
                    batch, cfg.max_new_tokens, prompts.stop_ids, prompts.pad_id, soft, loop, prefix if loop else None
                )
            lengths = [next((i for i, t in enumerate(r) if t in prompts.stop_ids), len(r)) for r in ids.tolist()]
            for record, prediction, n, choice in zip(batch.records, prompts.decode(ids), lengths, best):
                own = samples[len(records)].question  # the question in its own labels
                texts = {"question": own.question, "answer": own.answer, "choices": own.choices}
                mc = own.choices[choice] if choice is not None else None
                records.append({**record, **texts, "prediction": prediction, "answer_tokens": n, "mc_choice": mc})
        pointed = attention and attention[0] is not None  # a model that points, asked to
        shares = [share for batch_shares in attention for share in batch_shares] if pointed else None
        labels = [episode_labels(s.frames) for s in asked]
        matches = grounder.match([r["prediction"] for r in records], labels, shares)
        for record, sample, translation, match, attended in zip(
            records, asked, translations, matches, shares or [None] * len(records)
        ):
            told = translation.grounded(grounder, record["prediction"], match, sample.frames, attended)
            record["generated"], record["grounded"], named, action = told
            record["prediction"] = record["grounded"] if grounder.params.enabled else record["generated"]
            record["grounded_label"] = named.label if named else None
            record["grounding_similarity"] = named.similarity if named else None
            record["grounded_action"] = action.action if action else None
            record["translated"] = bool(translation)
        return mark(records)


def grounding_report(records: list[dict]) -> dict:
    """Accuracy and exact match of the answers as generated and as grounded (at
    ``grounding.min_similarity``, whether or not grounding is on), the share grounding changed and
    the share whose verb it grounded."""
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
    by_template = template_tables(records)
    return {
        "metrics": metric_means(records),
        "by_type": tables(records),
        **({"by_template": by_template} if by_template else {}),
    }


def run(
    params: Params,
    model_dir: str,
    shards: str,
    embeddings: str,
    out: str,
    metrics: str,
    plots: str | None = None,
    summary: str | None = None,
    log: callable = print,
) -> dict:
    """Evaluates a trained model on ``evaluate.splits``; writes predictions, ``metrics`` (JSON, every
    figure), the short ``summary`` that `dvc metrics show` prints, and DVC plot data."""
    start = time.perf_counter()
    cfg, runtime = params.evaluate, params.runtime
    evaluator = Evaluator.load(params, model_dir, embeddings)
    model, config, grounder, translator = evaluator.model, evaluator.config, evaluator.grounder, evaluator.translator
    table = evaluator.collate.table
    points = model.graph_path is not None and model.graph_path.points_at_nodes  # grounding's pointer applies
    reads_graphs = model.graph_path is not None or model.config.graph_text_in_prompt
    reported = cfg.splits[0]
    # a split beside the reported one that this dataset lacks (the sample's open-vocabulary splits
    # in STAR or AGQA) is left out, with a line
    prepared = {p.name for p in split_dirs(shards)}
    evaluated = [s for s in cfg.splits if s == reported or s in prepared]
    for split in cfg.splits:
        if split not in evaluated:
            log(f"evaluate: no prepared split {split!r} in {shards}; left out")
    result: dict = {
        "split": reported,
        "splits": evaluated,
        "variant": model.config.variant,
        "mlflow_run_id": config.get("mlflow_run_id"),
    }
    predictions: dict[str, list[dict]] = {}
    for split in evaluated:
        split_start = time.perf_counter()
        samples = list(itertools.islice(QuestionStream(f"{shards.rstrip('/')}/{split}"), cfg.limit_questions))
        log(f"evaluate: {len(samples)} {split} questions ({model.config.variant})")
        stats = RetrievalStats()
        retrieved = None
        if params.retrieval.enabled or (split == reported and cfg.compare_retrieval):
            retrieved = [retrieve(s, table, params.retrieval, stats) for s in samples]
        answered = retrieved if params.retrieval.enabled else samples
        records = evaluator.predict(answered, cfg, runtime.greedy_loop)
        # without graphs the counterfactual is the model itself
        shuffled = (
            evaluator.predict(shuffled_graphs(answered, cfg.shuffle_seed), cfg, runtime.greedy_loop)
            if reads_graphs
            else records
        )
        n = len(records)
        graph = sum(r["graph_tokens"] for r in records) / max(1, n)
        full_text = sum(r["full_text_tokens"] for r in records) / max(1, n)
        note = sum(r["subgraph_text_tokens"] for r in records) / max(1, n)
        result[split] = {
            "n_questions": n,
            "question_set": question_set(samples),
            "chance_multiple_choice": sum(1 / len(r["choices"]) for r in records if r["choices"]) / max(1, n),
            **scores(records),
            "shuffled_graphs": scores(shuffled),
            "llm_input_tokens": {"graph": graph, "full_text": full_text, "subgraph_text": note},
            "compression": graph / max(1e-9, full_text),
            "grounding": {
                "enabled": params.grounding.enabled,
                "pointer_weight": params.grounding.pointer_weight if points else 0.0,
                "choice_pointer_weight": cfg.choice_pointer_weight if points else 0.0,
                "actions": params.grounding.actions and grounder.relations is not None,
                **grounding_report(records),
            },
            "translation": {
                "objects": bool(translator.objects),
                "actions": bool(translator.actions),
                "translated": sum(r["translated"] for r in records) / max(1, n),
            },
        }
        if split == reported and cfg.compare_retrieval and retrieved is not None:
            other = evaluator.predict(samples if params.retrieval.enabled else retrieved, cfg, runtime.greedy_loop)
            on, off = (records, other) if params.retrieval.enabled else (other, records)
            result[split]["retrieval"] = {
                "enabled": params.retrieval.enabled,
                "accuracy_with": metric_means(on)["accuracy"],
                "accuracy_without": metric_means(off)["accuracy"],
                **stats.to_json(),
            }
        if split == reported and cfg.text_metrics:
            result[split]["text"] = text_metrics(
                [r["prediction"] for r in records], [r["answer"] or "" for r in records], cfg.bertscore_model
            )
        predictions[split] = [{**r, "split": split} for r in records]
        result[split]["seconds"] = round(time.perf_counter() - split_start, 1)
        log(f"evaluate: {split} took {result[split]['seconds']:.0f} s")

    with atomic_dir(out) as tmp:
        with open(tmp / "predictions.jsonl", "w", encoding="utf-8") as handle:
            for split_records in predictions.values():
                for r in split_records:
                    handle.write(json.dumps(r) + "\n")
    write_json(metrics, result)
    if summary:
        write_json(summary, headline(result, config.get("train", {}), time.perf_counter() - start))
    if plots:
        write_plots(Path(plots), result, config.get("mlflow_run_id"), params)
    log_to_mlflow(params, result, metrics, Path(out) / "predictions.jsonl", shards, config.get("dataset", "data"))
    shown = result[reported]["metrics"]
    log(
        f"evaluate {reported}: "
        + ", ".join(f"{k} {v:.3f}" for k, v in shown.items())
        + f"; shuffled graphs accuracy {result[reported]['shuffled_graphs']['metrics']['accuracy']:.3f}"
    )
    return result


def type_table(by_type: dict) -> dict[str, float]:
    """The per-type row of a metric's table: STAR's types, or AGQA's semantic categories."""
    if "semantic" in by_type:  # AGQA: the detailed categories stay in the metrics file
        return by_type["semantic"]
    return {name: value for name, value in by_type.items() if name != "Average"}


def headline(result: dict, train: dict, eval_seconds: float) -> dict:
    """The figures a terminal shows at a glance, on the reported split (test): accuracy, exact match,
    multiple-choice accuracy, accuracy with another episode's graphs, accuracy per question type,
    compression, and time. Short names: `dvc metrics show` prints one column each."""
    split = result[result["split"]]
    m = split["metrics"]
    return {
        "accuracy": m["accuracy"],
        "exact": m["exact_match"],
        "mc_acc": m.get("multiple_choice_accuracy"),
        "shuffled": split["shuffled_graphs"]["metrics"]["accuracy"],
        **type_table(split["by_type"]["accuracy"]),
        "compression": split["compression"],
        "train_s": train.get("train_seconds"),
        "eval_s": round(eval_seconds, 1),
    }


def mlflow_metrics(result: dict) -> dict[str, float]:
    """MLflow names: the reported split as ``eval/<metric>``, ``eval/<metric>_by_type_<type>``,
    ``eval/<metric>_shuffled_graphs``, ``eval/compression``; another split under ``eval/<split>/``."""
    out: dict[str, float] = {}
    for split in result["splits"]:
        prefix = "eval/" if split == result["split"] else f"eval/{split}/"
        block = result[split]
        for name in METRICS:
            if name not in block["metrics"]:
                continue
            out[f"{prefix}{name}"] = block["metrics"][name]
            out[f"{prefix}{name}_shuffled_graphs"] = block["shuffled_graphs"]["metrics"][name]
            for group, value in _flat(block["by_type"][name]).items():
                out[f"{prefix}{name}_by_type_{group}"] = value
        out[f"{prefix}answer_tokens"] = block["metrics"]["answer_tokens"]
        out[f"{prefix}compression"] = block["compression"]
        out[f"{prefix}llm_input_tokens"] = block["llm_input_tokens"]["graph"]
        for key, value in {**block.get("retrieval", {}), **block.get("text", {})}.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                out[f"{prefix}{key}"] = value
        for key, value in block["grounding"].items():
            if not isinstance(value, bool):
                out[f"{prefix}grounding_{key}"] = value
        out[f"{prefix}translated"] = block["translation"]["translated"]
    return {k.replace(" ", "_"): float(v) for k, v in out.items()}


def _flat(table: dict, prefix: str = "") -> dict[str, float]:
    out = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}_"))
        else:
            out[f"{prefix}{key}"] = value
    return out


def log_to_mlflow(
    params: Params, result: dict, metrics_path: str, predictions: Path, shards: str, dataset: str
) -> None:
    run_id = result.get("mlflow_run_id")
    if not run_id:
        return
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri(params.mlflow))
    log_datasets(client, run_id, shards, dataset, {result["split"]: "evaluation"})
    for name, value in mlflow_metrics(result).items():
        client.log_metric(run_id, name, value)
    client.set_tag(run_id, "eval.split", result["split"])
    client.log_artifact(run_id, metrics_path, "eval")
    client.log_artifact(run_id, str(predictions), "eval")


def write_plots(plots: Path, result: dict, run_id: str | None, params: Params) -> None:
    """DVC plot data: accuracy per type on the reported split (with and without the episode's own
    graphs) and the training curves."""
    block = result[result["split"]]
    rows = [
        {"type": t, "setting": setting, "accuracy": v}
        for setting, scored in (("graphs", block), ("shuffled graphs", block["shuffled_graphs"]))
        for t, v in type_table(scored["by_type"]["accuracy"]).items()
    ]
    write_json(plots / "accuracy_by_type.json", rows)
    curves = {"train/loss": "train_loss.csv", "val/loss": "val_loss.csv", "val/accuracy_subset": "val_accuracy.csv"}
    history = {}
    if run_id:
        from mlflow.tracking import MlflowClient

        client = MlflowClient(tracking_uri(params.mlflow))
        history = {name: client.get_metric_history(run_id, name) for name in curves}
    for name, file in curves.items():
        with atomic_file(plots / file) as handle:
            handle.write(f"step,{name.split('/')[-1]}\n")
            for m in sorted(history.get(name, []), key=lambda m: m.step):
                handle.write(f"{m.step},{m.value}\n")
