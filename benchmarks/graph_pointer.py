"""The graph path as a pointer over the episode's own labels, beside the LLM's answers: how much of
an open-ended answer the graph path alone could name, on the in-vocabulary and open-vocabulary
splits.

The graph path of a model with an ``aligned`` projector ends in the text encoder's space (the
stage-1 head): its unit vector per question is compared by cosine with candidate answers built from
the episode, embedded by the same text encoder. Rows, open-ended accuracy by the evaluation's rule:

- ``llm``: the answers ``evaluate`` wrote (``artifacts/eval/predictions.jsonl``, grounded as
  ``grounding`` says);
- ``object by graph, w``: an answer that names no label of its episode keeps its leading words and
  takes the label that maximizes (cosine of the answer's final words with the label) + w x (cosine of
  the graph vector with the leading words + label): grounding with the graph path's vote;
- ``pointer, w``: grounding with the graph path's node attention at ``grounding.pointer_weight`` w
  (:class:`~dygenc.grounding.Grounder`, as ``evaluate`` grounds; w 0 is grounding by text alone),
  on the answers as generated;
- ``pointer + action, attended frame`` / ``latest frame``: grounding as ``evaluate`` does with
  ``grounding.actions`` (the answer's verb taken from the action edge to the node it names), the
  action taken from the frame the pointer weighs most for that node, or from the latest frame;
- ``answer by graph``: the graph path alone, the nearest of the episode's labels and of every
  training answer phrase (``answer_phrases`` of the model) followed by each label; its verbs are the
  training verbs, so it cannot name an unseen one.

The answers "as generated" are those of ``--predictions``: where ``evaluate`` translated the
episodes (``translation``), they are the translated answers told in the episode's own labels, so
the rows then measure grounding on top of translation; ``dygenc evaluate ... -S
translation.objects=false -S translation.actions=false`` writes untranslated ones to pass instead.

Prints each row per split (and per STAR template where a row differs), writes them as JSON to
``--out``. Run from the repository root after ``make demo``:

    .venv/bin/python benchmarks/graph_pointer.py [--model artifacts/model] [--out benchmarks/results/graph_pointer.json]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from dataclasses import replace

import numpy as np
import torch
from trained_model import add_arguments, graph_vote, load

from dygenc.data.embeddings import Embedder
from dygenc.data.graphs import answer_matches, episode_labels
from dygenc.data.shards import QuestionStream
from dygenc.evaluation.metrics import STAR_TEMPLATE
from dygenc.grounding import Grounder, node_attention_shares, object_slots
from dygenc.io import write_json

WEIGHTS = (0.5, 1.0, 2.0, 100.0)
POINTER_WEIGHTS = (0.0, 1.0, 3.0, 10.0, 100.0)


def unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-12)


def graph_vectors(trained, samples) -> tuple[np.ndarray, list[dict[str, float]]]:
    """[Q, text dim] each question's graph vote (unit length), and its node attention as label shares."""
    votes, shares = [], []
    for start in range(0, len(samples), 32):
        part = samples[start : start + 32]
        batch = trained.collate(part)
        with torch.no_grad(), trained.autocast():
            votes.append(graph_vote(trained.model, batch).numpy())
            shares += node_attention_shares(trained.model, batch, part)
    return np.concatenate(votes), shares


def pointed(generated: str, labels: list[str], vector: np.ndarray, embed, named: bool) -> dict[float, str]:
    """Per weight w of :data:`WEIGHTS`, the answer with its object chosen by text similarity plus w x
    the graph path's vote; an answer that ``named`` a label of its episode stays as it is."""
    runs = object_slots(generated)
    if named or not runs or not labels:
        return dict.fromkeys(WEIGHTS, generated)
    candidates = [(before, run, label) for before, run in runs for label in labels]
    answers = [f"{before} {label}".strip() for before, _, label in candidates]
    texts = list(dict.fromkeys([run for _, run in runs] + labels + answers))
    vectors = dict(zip(texts, unit(embed(texts))))
    text = np.array([vectors[run] @ vectors[label] for _, run, label in candidates])
    graph = np.array([vectors[answer] @ vector for answer in answers])
    return {weight: answers[int(np.argmax(text + weight * graph))] for weight in WEIGHTS}


def split_rows(trained, grounder: Grounder, split: str, shards: str, predictions: dict) -> dict:
    samples = list(QuestionStream(f"{shards}/{split}"))
    vectors, shares = graph_vectors(trained, samples)
    phrases = trained.config["answer_phrases"]
    embed = grounder.embedder.embed
    records = [predictions[split, sample.question.question_id] for sample in samples]
    labels = [episode_labels(sample.frames) for sample in samples]
    generated = [r["generated"] for r in records]
    matches = grounder.match(generated, labels)
    pointers = {}  # weight -> every question's answer grounded with the pointer at that weight
    for weight in POINTER_WEIGHTS:
        pointer = Grounder.for_model(grounder.embedder, replace(grounder.params, pointer_weight=weight), trained.config)
        pointers[weight] = [
            pointer.ground_object(g, m) for g, m in zip(generated, pointer.match(generated, labels, shares))
        ]
    actions = Grounder.for_model(grounder.embedder, replace(grounder.params, actions=True), trained.config)
    acted = {"attended frame": [], "latest frame": []}
    for sample, text, match, attention in zip(samples, generated, actions.match(generated, labels, shares), shares):
        acted["attended frame"].append(actions.ground(text, match, sample.frames, attention).grounded)
        acted["latest frame"].append(actions.ground(text, match, sample.frames).grounded)
    hits: dict[str, dict[str, list[bool]]] = defaultdict(lambda: defaultdict(list))
    for i, (sample, record, episode, match, vector) in enumerate(zip(samples, records, labels, matches, vectors)):
        answers = {"llm": record["prediction"]}
        named = match is not None and match.exact
        for weight, answer in pointed(record["generated"], episode, vector, embed, named).items():
            answers[f"object by graph, w {weight}"] = answer
        candidates = episode + [f"{phrase} {label}" for phrase in phrases for label in episode]
        if candidates:
            answers["answer by graph"] = candidates[int(np.argmax(unit(embed(candidates)) @ vector))]
        for weight, grounded in pointers.items():
            answers[f"pointer, w {weight}"] = grounded[i]
        for frame, grounded in acted.items():
            answers[f"pointer + action, {frame}"] = grounded[i]
        template = STAR_TEMPLATE.match(sample.question.question_id)
        for name, answer in answers.items():
            correct = answer_matches(answer, record["answer"])
            hits[name]["all"].append(correct)
            if template:
                hits[name][template[1]].append(correct)
    return {name: {k: sum(v) / len(v) for k, v in sorted(by.items())} for name, by in hits.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.add_argument("--predictions", default="artifacts/eval/predictions.jsonl")
    parser.add_argument("--out", default="benchmarks/results/graph_pointer.json")
    args = parser.parse_args()
    trained = load(args, ("prompt",))
    embedder = Embedder(trained.config["text_encoder"], trained.config["text_encoder_dtype"])
    grounder = Grounder.for_model(embedder, trained.params.grounding, trained.config)
    with open(args.predictions, encoding="utf-8") as lines:
        predictions = {(r["split"], r["question_id"]): r for r in map(json.loads, lines)}
    splits = list(dict.fromkeys(split for split, _ in predictions))
    result = {s: split_rows(trained, grounder, s, args.shards, predictions) for s in splits}
    width = max(len(name) for name in result[splits[0]]) + 2
    print(f"{'row':<{width}}" + "".join(f"{s:>20}" for s in splits))
    for name in result[splits[0]]:
        print(f"{name:<{width}}" + "".join(f"{result[s][name]['all']:>20.3f}" for s in splits))
    sequence = sorted(k for k in result[splits[0]]["llm"] if k.startswith("Sequence"))
    for name in result[splits[0]]:
        print(f"{name:<{width}} {splits[0]} " + ", ".join(f"{k} {result[splits[0]][name][k]:.2f}" for k in sequence))
    write_json(args.out, {"model": args.model, "splits": result})
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
