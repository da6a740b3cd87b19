"""The ``evaluate`` stage: the trained model answers every evaluated split (the reported one first:
``test``; the splits that chose settings beside it), each scored overall and per type / category
with its shuffled-graph counterfactual (:mod:`dygenc.evaluation.passes`); then the predictions,
``metrics/eval.json``, the headline, the DVC plots and the same figures in the model's MLflow run.

The evaluated model is the folder the train stage wrote, with its own recorded config: the only
params read are evaluation's, answering's and the runtime's.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

from dygenc.answering import Answerer, AnswerSettings
from dygenc.data.embeddings import LabelTable
from dygenc.data.shards import QuestionStream, split_dirs
from dygenc.evaluation.passes import evaluate_split
from dygenc.evaluation.report import accuracy_plot_rows, headline, mlflow_metrics
from dygenc.io import atomic_dir, atomic_file, write_json
from dygenc.params import Params
from dygenc.tracking import log_datasets, tracking_uri

CURVES = {"train/loss": "train_loss.csv", "val/loss": "val_loss.csv", "val/accuracy_subset": "val_accuracy.csv"}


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


def evaluated_splits(params: Params, shards: str, log: callable) -> list[str]:
    """``evaluate.splits`` that the shards hold; the reported one (the first) always. A split this
    dataset lacks (the sample's open-vocabulary splits in STAR or AGQA) is left out, with a line."""
    reported, prepared = params.evaluate.splits[0], {p.name for p in split_dirs(shards)}
    evaluated = [s for s in params.evaluate.splits if s == reported or s in prepared]
    for split in params.evaluate.splits:
        if split not in evaluated:
            log(f"evaluate: no prepared split {split!r} in {shards}; left out")
    return evaluated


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
    answerer = Answerer(model_dir, AnswerSettings.from_params(params))
    table, config = LabelTable.load(embeddings), answerer.config
    splits = evaluated_splits(params, shards, log)
    result: dict = {
        "split": splits[0],
        "splits": splits,
        "variant": answerer.model.config.variant,
        "mlflow_run_id": config.get("mlflow_run_id"),
    }
    predictions: list[dict] = []
    for split in splits:
        split_start = time.perf_counter()
        stream = QuestionStream(f"{shards.rstrip('/')}/{split}")
        samples = list(itertools.islice(stream, params.evaluate.limit_questions))
        log(f"evaluate: {len(samples)} {split} questions ({answerer.model.config.variant})")
        result[split], records = evaluate_split(answerer, samples, table, params, reported=split == splits[0])
        predictions += [{**r, "split": split} for r in records]
        result[split]["seconds"] = round(time.perf_counter() - split_start, 1)
        log(f"evaluate: {split} took {result[split]['seconds']:.0f} s")

    with atomic_dir(out) as tmp:
        (tmp / "predictions.jsonl").write_text("".join(json.dumps(r) + "\n" for r in predictions), encoding="utf-8")
    write_json(metrics, result)
    if summary:
        write_json(summary, headline(result, config.get("train", {}), time.perf_counter() - start))
    if plots:
        write_plots(Path(plots), result, params)
    log_to_mlflow(params, result, metrics, Path(out) / "predictions.jsonl", shards, config.get("dataset", "data"), log)
    reported = result[splits[0]]
    log(
        f"evaluate {splits[0]}: "
        + ", ".join(f"{k} {v:.3f}" for k, v in reported["metrics"].items())
        + f"; shuffled graphs accuracy {reported['shuffled_graphs']['metrics']['accuracy']:.3f}"
    )
    return result


def log_to_mlflow(
    params: Params, result: dict, metrics_path: str, predictions: Path, shards: str, dataset: str, log=print
) -> None:
    """The figures, the evaluated data and the files, into the model's training run, where the
    tracking store holds it (a model trained elsewhere, or a store of its own for a variant's
    figures: the files alone)."""
    run_id = result.get("mlflow_run_id")
    if not run_id:
        return
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    uri = tracking_uri(params.mlflow)
    client = MlflowClient(uri)
    try:
        client.get_run(run_id)
    except MlflowException:
        log(f"evaluate: {uri} has no run {run_id} (the model's training run): the figures are in the files alone")
        return
    log_datasets(client, run_id, shards, dataset, {result["split"]: "evaluation"})
    for name, value in mlflow_metrics(result).items():
        client.log_metric(run_id, name, value)
    client.set_tag(run_id, "eval.split", result["split"])
    client.log_artifact(run_id, metrics_path, "eval")
    client.log_artifact(run_id, str(predictions), "eval")


def write_plots(plots: Path, result: dict, params: Params) -> None:
    """DVC plot data: accuracy per type on the reported split (with and without the episode's own
    graphs) and the training curves of the model's run."""
    write_json(plots / "accuracy_by_type.json", accuracy_plot_rows(result))
    history = {}
    if result.get("mlflow_run_id"):
        from mlflow.tracking import MlflowClient

        client = MlflowClient(tracking_uri(params.mlflow))
        history = {name: client.get_metric_history(result["mlflow_run_id"], name) for name in CURVES}
    for name, file in CURVES.items():
        with atomic_file(plots / file) as handle:
            handle.write(f"step,{name.split('/')[-1]}\n")
            for m in sorted(history.get(name, []), key=lambda m: m.step):
                handle.write(f"{m.step},{m.value}\n")
