"""The README's results table, written from metrics/summary.json (the headline of the committed
`make demo`), so that the table and the committed results cannot drift apart.

    .venv/bin/python tools/readme_results.py           # rewrite the table in README.md
    .venv/bin/python tools/readme_results.py --check   # exit 1 if README.md's table differs
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN = "<!-- results: written by tools/readme_results.py from metrics/summary.json -->"
END = "<!-- end of results -->"
# the headline's keys that are not a question type, in the order the table shows them
FIGURES = {
    "accuracy": "accuracy (open-ended answers, the benchmarks' rule)",
    "mc_acc": "multiple-choice accuracy (four choices)",
    "shuffled": "accuracy when each question gets another episode's graphs",
    "novel_obj": "accuracy on objects no training episode has (`test_novel_objects`)",
    "novel_verb": "accuracy on verbs no training episode has (`test_novel_verbs`)",
    "compression": "the graphs' LLM input against the same graphs as text",
    "train_s": "stage-2 training time",
    "eval_s": "evaluation time, every split",
}


def table(summary: dict) -> str:
    """The markdown table of a headline: its figures, and accuracy per question type."""
    types = [k for k in summary if k not in FIGURES]
    rows = [("accuracy (open-ended answers, the benchmarks' rule)", f"**{summary['accuracy']:.3f}**")]
    if types:
        rows.append((f"accuracy per type: {' / '.join(types)}", " / ".join(f"{summary[t]:.2f}" for t in types)))
    for key, name in FIGURES.items():
        value = summary.get(key)
        if key == "accuracy" or value is None:
            continue
        if key == "compression":
            shown = f"{value:.3f}x"
        elif key.endswith("_s"):
            shown = f"{value:.0f} s"
        else:
            shown = f"{value:.3f}"
        rows.append((name, shown))
    return "\n".join(["| test split | |", "|---|---|", *(f"| {name} | {value} |" for name, value in rows)])


def rewritten(readme: str, summary: dict) -> str:
    """``readme`` with the text between its two markers replaced by the table of ``summary``."""
    if BEGIN not in readme or END not in readme:
        raise SystemExit(f"README.md lacks the markers {BEGIN!r} and {END!r}")
    head, rest = readme.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{table(summary)}\n{END}{tail}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the README's table differs")
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md")
    parser.add_argument("--summary", type=Path, default=ROOT / "metrics" / "summary.json")
    args = parser.parse_args()
    readme = args.readme.read_text(encoding="utf-8")
    expected = rewritten(readme, json.loads(args.summary.read_text(encoding="utf-8")))
    if args.check:
        if expected != readme:
            print(f"{args.readme}: the results table differs from {args.summary}; run {Path(__file__).name}")
            return 1
        return 0
    args.readme.write_text(expected, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
