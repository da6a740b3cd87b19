"""Sparser scenes than the sample writes: the trained model on the sample's robot-format episodes
with fewer relations in every frame, as a perception that writes only some of them would give it,
answered through the one answering path (:func:`~dygenc.evaluation.passes.predictions`).

The sample's episodes are dense (every spatial and attention relation of the person to each object
in view, and what rests on what); a hand-written scene or a terse perception model writes a few
edges a frame. Views of the same episodes, each frame keeping its time and the person:

- ``as written``: the file's episodes (its accuracy is ``test_episodes``' in ``metrics/eval.json``);
- ``no support``: without the object -> object edges (*the cup on the table*);
- ``contacts and actions``: only the person's contact relations and actions (*holding*, *take*);
  the objects left without an edge dropped from the frame.

No AGQA question reads an object -> object edge, so ``no support`` keeps every answer right. A
question about relations (AGQA's ``obj-rel`` and ``rel-act`` families: *what were they looking at*,
*were they in front of the shelf*) may read the relations ``contacts and actions`` drops: every view
is scored on the questions about actions alone too (``actions``: the families without a relation),
and ``contacts and actions`` on those alone. Prints a table and writes it as JSON to ``--out``. Run
from the repository root after ``make demo``:

    .venv/bin/python benchmarks/sparse_scenes.py [--model artifacts/model] [--episodes data/episodes/test.jsonl ...]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

from dygenc.answering import Answerer, AnswerSettings
from dygenc.evaluation.metrics import accuracy
from dygenc.evaluation.passes import predictions
from dygenc.io import write_json
from dygenc.params import load_params
from dygenc.sample.agqa import AG_SPATIAL, ATTENTION
from dygenc.sample.episodes import PERCEIVED_RELATIONS

RELATION_FAMILIES = {"obj-rel", "rel-act"}  # AGQA's reasoning categories that ask about relations
# the spatial and attention relations in both wordings the sample writes (STAR's names, perception's words)
NOT_CONTACT = {
    name
    for relation in ATTENTION + AG_SPATIAL + tuple(PERCEIVED_RELATIONS)
    for name in (relation, relation.replace("_", " "), *PERCEIVED_RELATIONS.get(relation, ()))
}


def person_of(frame: dict) -> str:
    """The id of the frame's node labelled *person*."""
    return next(node["id"] for node in frame["nodes"] if node["label"] == "person")


def without_support(frame: dict) -> dict:
    person = person_of(frame)
    return {**frame, "edges": [e for e in frame["edges"] if e["source"] == person]}


def contacts_and_actions(frame: dict) -> dict:
    person = person_of(frame)
    edges = [e for e in frame["edges"] if e["source"] == person and e["label"] not in NOT_CONTACT]
    kept = {person} | {e["target"] for e in edges}
    return {**frame, "nodes": [n for n in frame["nodes"] if n["id"] in kept], "edges": edges}


VIEWS: dict[str, Callable[[dict], dict] | None] = {
    "as written": None,
    "no support": without_support,
    "contacts and actions": contacts_and_actions,
}
ANSWER_KEEPING = {"as written", "no support"}  # views whose every question keeps its answer


def about_actions(record: dict) -> bool:
    """A question about actions alone: none of its reasoning categories asks about a relation."""
    return not set((record.get("categories") or {}).get("global", [])) & RELATION_FAMILIES


def scores(records: list[dict]) -> dict[str, float | int]:
    binary = [r for r in records if "binary" in (r.get("categories") or {}).get("ans_type", [])]
    opened = [r for r in records if r not in binary]
    return {"n": len(records), "accuracy": accuracy(records), "binary": accuracy(binary), "open": accuracy(opened)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="artifacts/model")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--episodes", nargs="+", default=["data/episodes/test.jsonl"])
    parser.add_argument("--out", default="benchmarks/results/sparse_scenes.json")
    args = parser.parse_args()
    params = load_params(args.params)
    answerer = Answerer(args.model, AnswerSettings.from_params(params))
    result: dict[str, dict] = {}
    for path in args.episodes:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
        episodes = [json.loads(line) for line in lines if line.strip()]
        result[path] = {}
        for view, rewrite in VIEWS.items():
            shown = [{**e, "frames": [rewrite(f) for f in e["frames"]]} if rewrite else e for e in episodes]
            samples = [
                s for i, e in enumerate(shown) for s in answerer.episode_questions(e, None, f"{path} line {i + 1}")
            ]
            records = predictions(answerer, samples, None, params)
            edges = sum(len(f["edges"]) for e in shown for f in e["frames"])
            frames = sum(len(e["frames"]) for e in shown)
            result[path][view] = {
                "edges_per_frame": edges / frames,
                "actions": scores([r for r in records if about_actions(r)]),
                **({"all": scores(records)} if view in ANSWER_KEEPING else {}),
            }
            row = result[path][view]
            every = f"{row['all']['accuracy']:.3f}" if "all" in row else "-"
            print(
                f"{path}  {view:<22} edges a frame {row['edges_per_frame']:5.2f}  every question {every:>5}  "
                f"actions {row['actions']['accuracy']:.3f} (binary {row['actions']['binary']:.3f}, "
                f"open {row['actions']['open']:.3f}, {row['actions']['n']} questions)",
                flush=True,
            )
    write_json(args.out, {"model": args.model, "episodes": args.episodes, "views": result})
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
