"""What an evaluation's figures become beside ``metrics/eval.json``: the headline that
``dvc metrics show`` prints, the MLflow metric names and the DVC plot rows."""

from __future__ import annotations

from dygenc.evaluation.metrics import METRICS


def type_table(by_type: dict) -> dict[str, float]:
    """The per-type row of a metric's table: STAR's types, or AGQA's semantic categories."""
    if "semantic" in by_type:  # AGQA: the detailed categories stay in the metrics file
        return by_type["semantic"]
    return {name: value for name, value in by_type.items() if name != "Average"}


def headline(result: dict, train: dict, eval_seconds: float) -> dict:
    """The figures a terminal shows at a glance (short names: `dvc metrics show` prints one column
    each): on the reported split (test) accuracy, multiple-choice accuracy and accuracy with another
    episode's graphs; the open-vocabulary test splits' accuracy (new rooms, relabelled objects and verbs); on the AGQA-format test split
    accuracy overall, binary, open, binary with another episode's graphs, and its questions in
    held-out wordings; the same question families over episodes in the robot's format
    (``test_episodes``); training and evaluation time, each figure rounded to four places. Per type
    figures, AGQA's novel compositions and the compression stay in ``metrics/eval.json``."""
    split = result[result["split"]]
    out = {
        "accuracy": split["metrics"]["accuracy"],
        "mc_acc": split["metrics"].get("multiple_choice_accuracy"),
        "shuffled": split["shuffled_graphs"]["metrics"]["accuracy"],
    }
    for short, name in (
        ("rooms", "test_novel_rooms"),
        ("novel_obj", "test_novel_objects"),
        ("novel_verb", "test_novel_verbs"),
    ):
        if name in result:
            out[short] = result[name]["metrics"]["accuracy"]
    if "test_agqa" in result:
        by_type = result["test_agqa"]["by_type"]["accuracy"]
        shuffled = result["test_agqa"]["shuffled_graphs"]["by_type"]["accuracy"]
        out |= {
            "agqa": by_type["all"],
            "agqa_bin": by_type["ans_type"].get("binary"),
            "agqa_open": by_type["ans_type"].get("open"),
            "agqa_shuf": shuffled["ans_type"].get("binary"),
        }
    if "test_episodes" in result:
        out["episodes"] = result["test_episodes"]["metrics"]["accuracy"]
    if "test_novel_phrasing" in result:
        out["reworded"] = result["test_novel_phrasing"]["metrics"]["accuracy"]
    out = {key: None if value is None else round(value, 4) for key, value in out.items()}
    return out | {"train_s": train.get("train_seconds"), "eval_s": round(eval_seconds, 1)}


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


def accuracy_plot_rows(result: dict) -> list[dict]:
    """Accuracy per type on the reported split, with the episode's own graphs and with another's."""
    block = result[result["split"]]
    return [
        {"type": t, "setting": setting, "accuracy": v}
        for setting, scored in (("graphs", block), ("shuffled graphs", block["shuffled_graphs"]))
        for t, v in type_table(scored["by_type"]["accuracy"]).items()
    ]
