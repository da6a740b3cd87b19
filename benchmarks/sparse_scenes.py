"""Sparser scenes than the sample writes: the trained model on the sample's robot-format episodes
with fewer relations in every frame, as a perception that writes only some of them would give it,
answered through the one answering path (:func:`~dygenc.evaluation.passes.predictions`).

The sample's episodes are dense (every spatial and attention relation of the person to each object
in view, and what rests on what); a hand-written scene or a terse perception model writes a few
edges a frame. Views of the same episodes, each frame keeping its time and the person:

- ``as written``: the file's episodes (its accuracy is ``test_episodes``' in ``metrics/eval.json``);
- ``no support``: without the object -> object edges (*the cup on the table*);
- ``contacts and actions``: only the person's contact relations and actions (*holding*, *take*);
  the objects left without an edge dropped from the frame (as the sample writes a share of its
  training episodes, ``sample.episode_sparse_share``: :func:`dygenc.sample.episodes.contacts_and_actions`).

No AGQA question reads an object -> object edge, so ``no support`` keeps every answer right. A
question about relations (AGQA's ``obj-rel`` and ``rel-act`` families: *what were they looking at*,
*were they in front of the shelf*) may read the relations ``contacts and actions`` drops: every view
is scored on the questions about actions alone too (``actions``: the families without a relation),
and ``contacts and actions`` on those alone. Prints a table and writes it as JSON to ``--out``. Run
from the repository root after ``make demo``:

    .venv/bin/python benchmarks/sparse_scenes.py [--model artifacts/model] [--episodes data/episodes/test.jsonl ...]
    .venv/bin/python benchmarks/sparse_scenes.py --episodes data/episodes/train.jsonl --in-split val --out ...
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

from dygenc.answering import Answerer, AnswerSettings
from dygenc.data.shards import QuestionStream
from dygenc.evaluation.metrics import accuracy
from dygenc.evaluation.passes import predictions
from dygenc.io import write_json
from dygenc.params import load_params
from dygenc.sample.episodes import about_relations, contacts_and_actions, person_id


def without_support(frame: dict) -> dict:
    """A written frame without its object -> object edges."""
    person = person_id(frame)
    return {**frame, "edges": [e for e in frame["edges"] if e["source"] == person]}


VIEWS: dict[str, Callable[[dict], dict] | None] = {
    "as written": None,
    "no support": without_support,
    "contacts and actions": contacts_and_actions,
}
ANSWER_KEEPING = {"as written", "no support"}  # views whose every question keeps its answer


def scores(records: list[dict]) -> dict[str, float | int]:
    is_binary = ["binary" in (r.get("categories") or {}).get("ans_type", []) for r in records]
    binary = [r for r, b in zip(records, is_binary) if b]
    opened = [r for r, b in zip(records, is_binary) if not b]
    return {"n": len(records), "accuracy": accuracy(records), "binary": accuracy(binary), "open": accuracy(opened)}


def episodes_of(path: str, held: set[str] | None = None) -> list[dict]:
    """The episodes of a JSONL file, only those of ``held`` where given."""
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    episodes = [json.loads(line) for line in lines if line.strip()]
    return [e for e in episodes if held is None or e["episode_id"] in held]


def answered(answerer: Answerer, params, episodes: list[dict], path: str) -> list[dict]:
    """Every question of ``episodes`` answered through the answering path, as evaluation records."""
    samples = [s for i, e in enumerate(episodes) for s in answerer.episode_questions(e, None, f"{path} line {i + 1}")]
    return predictions(answerer, samples, None, params)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="artifacts/model")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--episodes", nargs="+", default=["data/episodes/test.jsonl"])
    parser.add_argument("--out", default="benchmarks/results/sparse_scenes.json")
    parser.add_argument("--shards", default="artifacts/shards")
    parser.add_argument(
        "--in-split", help="only the episodes this prepared split holds (val: the training file's share)"
    )
    args = parser.parse_args()
    held = {s.episode_id for s in QuestionStream(f"{args.shards}/{args.in_split}")} if args.in_split else None
    params = load_params(args.params)
    answerer = Answerer(args.model, AnswerSettings.from_params(params))
    result: dict[str, dict] = {}
    for path in args.episodes:
        episodes = episodes_of(path, held)
        result[path] = {}
        for view, rewrite in VIEWS.items():
            shown = [{**e, "frames": [rewrite(f) for f in e["frames"]]} if rewrite else e for e in episodes]
            records = answered(answerer, params, shown, path)
            edges = sum(len(f["edges"]) for e in shown for f in e["frames"])
            frames = sum(len(e["frames"]) for e in shown)
            result[path][view] = {
                "edges_per_frame": edges / frames,
                "actions": scores([r for r in records if not about_relations(r.get("categories") or {})]),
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
    write_json(args.out, {"model": args.model, "episodes": args.episodes, "in_split": args.in_split, "views": result})
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
