"""The README's results tables, written from metrics/summary.json (the headline of the committed
`make demo`) and metrics/eval.json (accuracy per STAR type, the compression, AGQA's categories), so
that the tables and the committed results cannot drift apart.

    .venv/bin/python tools/readme_results.py           # rewrite the table in README.md
    .venv/bin/python tools/readme_results.py --check   # exit 1 if README.md's table differs
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN = "<!-- results: written by tools/readme_results.py from metrics/summary.json and eval.json -->"
END = "<!-- end of results -->"
AGQA_BEGIN = "<!-- AGQA results: written by tools/readme_results.py from metrics/eval.json -->"
AGQA_END = "<!-- end of AGQA results -->"
# the headline's keys (and AGQA's novel compositions and the new rooms per family, from eval.json), in the order
# the table shows them
FIGURES = {
    "accuracy": "accuracy (open-ended answers, the benchmarks' rule)",
    "mc_acc": "multiple-choice accuracy (four choices)",
    "shuffled": "accuracy when each question gets another episode's graphs",
    "rooms": "accuracy in rooms the household never has, its objects and verbs unseen (`test_novel_rooms`)",
    "rooms_star": "the new rooms, questions in STAR's four forms (multiple choice as well)",
    "rooms_agqa": "the new rooms, questions in AGQA's families (yes / no, before / after, first / last ...)",
    "novel_obj": "accuracy on objects no training episode has, household episodes relabelled (`test_novel_objects`)",
    "novel_verb": "accuracy on verbs no training episode has, household episodes relabelled (`test_novel_verbs`)",
    "agqa": "AGQA-format questions (`test_agqa`): accuracy",
    "agqa_bin": "AGQA-format binary questions (yes / no, before / after)",
    "agqa_open": "AGQA-format open questions (an object, an action, a relation)",
    "agqa_shuf": "AGQA-format binary questions with another episode's graphs (chance 0.5)",
    "agqa_comp": "AGQA-format questions about relation-object pairs no training question names (`novel_comp`)",
    "episodes": "AGQA's question families over episodes in the robot's format, some worded as perception words them (`test_episodes`)",
    "reworded": "the AGQA-format test questions in wordings no training question has (`test_novel_phrasing`)",
}
TIMES = {"train_s": "stage-2 training time", "eval_s": "evaluation time, every split"}
# AGQA's reasoning categories as the paper's Table V names them, then binary, open and all
AGQA_COLUMNS = {
    "obj-rel": "Obj.-Rel.",
    "rel-act": "Rel.-Act.",
    "obj-act": "Obj.-Act.",
    "superlative": "Sup.",
    "sequencing": "Seq.",
    "exists": "E.",
    "duration-comparison": "Dur.",
    "action-recognition": "Act.-Rec.",
    "binary": "B.",
    "open": "O.",
    "all": "A.",
}
PAPER_AGQA = (
    "DyGEnc, Llama-3.2-3B, AGQA 2.0's test split (the paper's Table V)",
    (0.77, 0.53, 0.55, 0.58, 0.53, 0.70, 0.49, 0.38, 0.63, 0.83, 0.73),
)


def table(summary: dict, evaluation: dict) -> str:
    """The markdown table of a headline, with the reported split's accuracy per question type and
    compression from the evaluation."""
    reported = evaluation[evaluation["split"]]
    types = {t: v for t, v in reported["by_type"]["accuracy"].items() if t != "Average"}
    rows = [("accuracy (open-ended answers, the benchmarks' rule)", f"**{summary['accuracy']:.3f}**")]
    if types and all(isinstance(v, float) for v in types.values()):
        rows.append((f"accuracy per type: {' / '.join(types)}", " / ".join(f"{v:.2f}" for v in types.values())))
    figures = dict(summary)
    novel_comp = evaluation.get("test_agqa", {}).get("by_type", {}).get("accuracy", {}).get("novel_comp", {})
    if "novel composition" in novel_comp:  # too few questions for the headline: eval.json has it
        figures["agqa_comp"] = novel_comp["novel composition"]
    rooms = evaluation.get("test_novel_rooms", {}).get("by_type", {}).get("accuracy", {})
    if "agqa" in rooms:  # the new rooms asked in STAR's forms and in AGQA's families (eval.json too)
        figures |= {"rooms_star": rooms["star"]["Average"], "rooms_agqa": rooms["agqa"]["all"]}
    rows += [(name, f"{figures[key]:.3f}") for key, name in FIGURES.items() if key in figures and key != "accuracy"]
    rows.append(("the graphs' LLM input against the same graphs as text", f"{reported['compression']:.3f}x"))
    rows += [(name, f"{summary[key]:.0f} s") for key, name in TIMES.items() if key in summary]
    return "\n".join(["| test split | |", "|---|---|", *(f"| {name} | {value} |" for name, value in rows)])


def agqa_table(evaluation: dict) -> str:
    """The paper's AGQA row beside the demo's AGQA-format test splits, per reasoning category."""
    rows = [(PAPER_AGQA[0], [f"{v:.2f}" for v in PAPER_AGQA[1]])]
    for split, name in (
        ("test_agqa", "this demo, `test_agqa`"),
        ("test_novel_phrasing", "this demo, `test_novel_phrasing`"),
        ("test_episodes", "this demo, `test_episodes`"),
        ("test_novel_rooms", "this demo, `test_novel_rooms` (its AGQA families)"),
    ):
        by_type = evaluation.get(split, {}).get("by_type", {}).get("accuracy", {})
        by_type = by_type.get("agqa", by_type)  # a split that mixes STAR's forms and AGQA's families
        if "global" in by_type:
            values = {**by_type["global"], **by_type["ans_type"], "all": by_type["all"]}
            rows.append((name, [f"{values[c]:.2f}" if c in values else "–" for c in AGQA_COLUMNS]))
    header = ["", *AGQA_COLUMNS.values()]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join([*lines, *(f"| {name} | {' | '.join(cells)} |" for name, cells in rows)])


def _between(readme: str, begin: str, end: str, text: str) -> str:
    if begin not in readme or end not in readme:
        raise SystemExit(f"README.md lacks the markers {begin!r} and {end!r}")
    head, rest = readme.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}\n{text}\n{end}{tail}"


def rewritten(readme: str, summary: dict, evaluation: dict) -> str:
    """``readme`` with the text between each pair of markers replaced by its table."""
    readme = _between(readme, BEGIN, END, table(summary, evaluation))
    return _between(readme, AGQA_BEGIN, AGQA_END, agqa_table(evaluation))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the README's table differs")
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md")
    parser.add_argument("--summary", type=Path, default=ROOT / "metrics" / "summary.json")
    parser.add_argument("--eval", type=Path, default=ROOT / "metrics" / "eval.json")
    args = parser.parse_args()
    readme = args.readme.read_text(encoding="utf-8")
    summary, evaluation = (json.loads(p.read_text(encoding="utf-8")) for p in (args.summary, args.eval))
    expected = rewritten(readme, summary, evaluation)
    if args.check:
        if expected != readme:
            print(
                f"{args.readme}: a results table differs from {args.summary} or {args.eval}; run {Path(__file__).name}"
            )
            return 1
        return 0
    args.readme.write_text(expected, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
