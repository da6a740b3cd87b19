"""The README's results table, written from metrics/summary.json (the headline of the committed
`make demo`) and metrics/eval.json (accuracy per STAR type, the compression), so that the table and
the committed results cannot drift apart.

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
# the headline's keys, in the order the table shows them
FIGURES = {
    "accuracy": "accuracy (open-ended answers, the benchmarks' rule)",
    "mc_acc": "multiple-choice accuracy (four choices)",
    "shuffled": "accuracy when each question gets another episode's graphs",
    "novel_obj": "accuracy on objects no training episode has (`test_novel_objects`)",
    "novel_verb": "accuracy on verbs no training episode has (`test_novel_verbs`)",
    "agqa": "AGQA-format questions (`test_agqa`): accuracy",
    "agqa_bin": "AGQA-format binary questions (yes / no, before / after)",
    "agqa_open": "AGQA-format open questions (an object, an action, a relation)",
    "agqa_shuf": "AGQA-format binary questions with another episode's graphs (chance 0.5)",
    "reworded": "the AGQA-format test questions in wordings no training question has (`test_novel_phrasing`)",
}
TIMES = {"train_s": "stage-2 training time", "eval_s": "evaluation time, every split"}


def table(summary: dict, evaluation: dict) -> str:
    """The markdown table of a headline, with the reported split's accuracy per question type and
    compression from the evaluation."""
    reported = evaluation[evaluation["split"]]
    types = {t: v for t, v in reported["by_type"]["accuracy"].items() if t != "Average"}
    rows = [("accuracy (open-ended answers, the benchmarks' rule)", f"**{summary['accuracy']:.3f}**")]
    if types and all(isinstance(v, float) for v in types.values()):
        rows.append((f"accuracy per type: {' / '.join(types)}", " / ".join(f"{v:.2f}" for v in types.values())))
    rows += [(name, f"{summary[key]:.3f}") for key, name in FIGURES.items() if key in summary and key != "accuracy"]
    rows.append(("the graphs' LLM input against the same graphs as text", f"{reported['compression']:.3f}x"))
    rows += [(name, f"{summary[key]:.0f} s") for key, name in TIMES.items() if key in summary]
    return "\n".join(["| test split | |", "|---|---|", *(f"| {name} | {value} |" for name, value in rows)])


def rewritten(readme: str, summary: dict, evaluation: dict) -> str:
    """``readme`` with the text between its two markers replaced by the table of the headline."""
    if BEGIN not in readme or END not in readme:
        raise SystemExit(f"README.md lacks the markers {BEGIN!r} and {END!r}")
    head, rest = readme.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{table(summary, evaluation)}\n{END}{tail}"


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
            print(f"{args.readme}: the results table differs from {args.summary}; run {Path(__file__).name}")
            return 1
        return 0
    args.readme.write_text(expected, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
