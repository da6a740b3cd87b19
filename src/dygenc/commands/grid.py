"""``dygenc grid run|table NAME``: the paper's ablation grids as DVC experiments, and their table."""

from __future__ import annotations

import argparse
from pathlib import Path

from dygenc.params import Params

# -S settings go to every variant, validated together with the variant's own (which win), not to the
# params the grid starts from
OVERRIDES_PARAMS = False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=("run", "table"))
    parser.add_argument(
        "name", help="temporal | query_tokens | components | learning | profiles | open_vocabulary | wording"
    )
    parser.add_argument("--queue", action="store_true", help="queue the experiments (then: dvc exp run --run-all)")
    parser.add_argument("--dry-run", action="store_true", help="print the dvc commands only")
    parser.add_argument("--only", action="append", help="run only this variant (repeatable)")
    parser.add_argument(
        "--force", action="store_true", help="rerun variants that already ran on this commit (dvc exp run -f)"
    )
    parser.add_argument("--out", type=Path, help="table: also write it to this markdown file")


def main(args: argparse.Namespace, params: Params) -> None:
    from dygenc.ablation import run_grid, write_table
    from dygenc.cli import overrides

    if args.action == "run":
        run_grid(
            args.name,
            params,
            overrides(args.set),
            queue=args.queue,
            dry_run=args.dry_run,
            only=args.only,
            force=args.force,
        )
    else:
        print(write_table(args.name, params, args.out), end="")
