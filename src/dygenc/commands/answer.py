"""``dygenc answer``: answers questions about the episodes of a JSONL file (what a robot runs)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dygenc.params import Params


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model",
        default="models:/dygenc@champion",
        help="models:/NAME@ALIAS, models:/NAME/VERSION, runs:/... or a folder",
    )
    parser.add_argument(
        "--episode",
        type=Path,
        required=True,
        help="episode file: JSONL (one episode per line), or one JSON episode or an array of them",
    )
    parser.add_argument(
        "--question",
        action="append",
        help="question to ask about every episode, repeatable (default: each episode's qa)",
    )
    parser.add_argument(
        "--retrieval", action=argparse.BooleanOptionalAction, default=None, help="PCST subgraph retrieval"
    )
    parser.add_argument(
        "--explain",
        action="store_true",
        help="with each answer, the episode node it names (label, frames, node ids), the action edge its verb "
        "was grounded in, the frames attended most, the frames the question's anchor clause was found in and the "
        "episode's labels asked about in training labels",
    )
    parser.add_argument("--format", choices=("text", "jsonl"), default="text")


def main(args: argparse.Namespace, params: Params) -> None:
    from dygenc.data.episodes import iter_episode_records
    from dygenc.errors import DataError
    from dygenc.registry import load_registered

    model = load_registered(args.model, params)
    for obj, where in iter_episode_records(args.episode):
        records = [{"episode": obj, "question": q} for q in args.question] if args.question else [{"episode": obj}]
        try:
            answers = model.predict(records, retrieval=args.retrieval, explain=args.explain)
        except DataError as err:
            raise DataError(f"{where}: {err}") from None
        for answer in answers:
            if args.format == "jsonl":
                print(json.dumps(answer))
            else:
                print(f"[{answer['episode_id']}] {answer['question']}\n  -> {answer['answer']}")
                if args.explain:
                    print(f"     {explanation_line(answer['explanation'])}")


def explanation_line(explanation: dict) -> str:
    """One line: the node the answer names (label, cosine, node id per frame), the action its verb was
    grounded in (if it was), the frames attended, where the question's anchor clause was found (if it
    has one) and the episode's labels the model was asked about in training labels (if any)."""
    node, action = explanation["node"], explanation.get("action")
    named = (
        f"node {node['label']!r} (cosine {node['similarity']:.2f}) in frames "
        + ", ".join(f"{frame}#{i}" for frame, i in node["node_ids"].items())
        if node
        else "no node"
    )
    acted = f"; action {action['label']!r} in frame {action['frame_id']}" if action else ""
    attended = _frame_list(explanation["attended_frames"])
    translated = explanation.get("translated") or {}
    pairs = [
        f"{own} as {known!r}" for kind in ("objects", "actions") for own, known in translated.get(kind, {}).items()
    ]
    asked = f"; asked with {', '.join(pairs)}" if pairs else ""
    anchor = explanation.get("anchor")
    anchored = f"; {anchor['clause']!r} in frames {_frame_list(anchor['frames'])}" if anchor else ""
    return f"{named}{acted}; attended frames: {attended or 'none'}{anchored}{asked}"


def _frame_list(frames: list[dict]) -> str:
    return ", ".join(f"{f['frame_id']} ({f['weight']:.2f})" for f in frames)
