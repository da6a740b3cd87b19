"""Scores `dygenc answer --format jsonl` output against the episodes' reference answers, as the
paper's DRobot table does: accuracy (the benchmarks' containment rule), BLEU, METEOR and BERTScore.

    python -m dygenc.perception.scoring --episodes episodes.jsonl --answers answers.jsonl
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dygenc.data.episodes import iter_episode_records, parse_episode
from dygenc.data.graphs import answer_matches
from dygenc.errors import DataError
from dygenc.evaluation.metrics import text_metrics


def score(episodes: Path, answers: Path, bertscore_model: str) -> dict:
    """Pairs every answer line (``episode_id``, ``question``, ``answer``) with the reference answer of
    the same question in ``episodes``; a question without a reference is a :class:`DataError`."""
    references: dict[tuple[str, str], str] = {}
    for obj, where in iter_episode_records(episodes):
        episode_id, _, questions = parse_episode(obj, where)  # answers in their scoring form, as evaluate has them
        references.update({(episode_id, q.question): q.answer for q in questions if q.answer is not None})
    predictions, truths = [], []
    for obj, where in iter_episode_records(answers):
        key = (str(obj.get("episode_id")), obj.get("question")) if isinstance(obj, dict) else None
        if key not in references:
            raise DataError(
                f"{where}: no reference answer in {episodes} for episode {key[0] if key else '?'} "
                f"question {key[1] if key else '?'!r}"
            )
        predictions.append(str(obj.get("answer", "")))
        truths.append(references[key])
    hits = [answer_matches(p, t) for p, t in zip(predictions, truths)]
    return {
        "n_questions": len(hits),
        "accuracy": sum(hits) / len(hits),
        **text_metrics(predictions, truths, bertscore_model),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dygenc.perception.scoring", description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=Path, required=True, help="episode JSONL with the reference answers in qa")
    parser.add_argument("--answers", type=Path, required=True, help="output of `dygenc answer --format jsonl`")
    parser.add_argument("--bertscore-model", default="sentence-transformers/all-MiniLM-L6-v2")
    args = parser.parse_args(argv)
    try:
        print(json.dumps(score(args.episodes, args.answers, args.bertscore_model), indent=2))
    except DataError as err:
        print(f"scoring: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
