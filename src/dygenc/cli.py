"""The ``dygenc`` command: one subcommand per DVC stage, plus the tools around them.

Every subcommand reads ``params.yaml`` (``--params``), then each ``--profile`` overlay; its
``-S section.key=value`` overrides single values, as ``dvc exp run -S`` does. Only the chosen subcommand's module is imported, so that a DVC
stage depends on its own code and nothing of the others'.
"""

from __future__ import annotations

import argparse
import importlib
import sys

import yaml

from dygenc.errors import DataError, ParamsError

COMMANDS = {
    "sample": ("dygenc.commands.sample", "write the embedded STAR-format sample"),
    "prepare": ("dygenc.stages.prepare", "raw STAR / AGQA / episode files -> deduplicated WebDataset shards"),
    "embed": ("dygenc.stages.embed", "embed every distinct label and question once (cached)"),
    "align": ("dygenc.stages.align", "stage 1: pre-train the graph path against answer embeddings"),
    "train": ("dygenc.stages.train", "stage 2: train DyGEnc (or a baseline) and export the best model"),
    "evaluate": ("dygenc.stages.evaluate", "accuracy tables, shuffled-graph counterfactual, retrieval, text metrics"),
    "register": ("dygenc.stages.register", "log the model to MLflow, register it, promote it if it beats the champion"),
    "answer": ("dygenc.commands.answer", "answer questions about episodes with a registered or saved model"),
    "perceive": (
        "dygenc.commands.perceive",
        "camera video / frames / captions -> one scene graph per key frame -> an episode",
    ),
    "serve": ("dygenc.commands.serve", "serve a registered model over HTTP (mlflow models serve, this environment)"),
    "grid": ("dygenc.commands.grid", "the paper's ablation grids as DVC experiments, and their results table"),
    "inspect": ("dygenc.commands.inspect", "print every episode of a shard folder after preprocessing"),
}


def _global_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", default="params.yaml", help="parameters file (default: params.yaml)")
    parser.add_argument(
        "--profile",
        action="append",
        default=[],
        metavar="NAME|FILE",
        help="overlay a packaged profile (paper, paper-gpu) or a YAML file on the parameters (repeatable, in order)",
    )


def overrides(items: list[str]) -> dict:
    """``["train.epochs=1", "prepare.splits=[train]"]`` -> {"train.epochs": 1, ...} (values in YAML)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ParamsError(f"-S {item!r}: expected KEY=VALUE")
        out[key] = yaml.safe_load(value)
    return out


def build_parser(command: str | None) -> argparse.ArgumentParser:
    """The parser, with the arguments of ``command`` only (the others are listed by name)."""
    parser = argparse.ArgumentParser(prog="dygenc", description=__doc__.splitlines()[0])
    _global_options(parser)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument(
            "-S",
            "--set",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="override one parameter, e.g. -S train.epochs=1 (repeatable)",
        )
        if name == command:
            loaded = importlib.import_module(module)
            loaded.add_arguments(p)
            p.set_defaults(module=loaded)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    first = argparse.ArgumentParser(add_help=False)
    _global_options(first)
    first.add_argument("command", nargs="?")
    known, _ = first.parse_known_args(argv)
    command = known.command if known.command in COMMANDS else None
    args = build_parser(command).parse_args(argv)
    try:
        from dygenc.params import load_params

        applies = getattr(args.module, "OVERRIDES_PARAMS", True)
        from dygenc.params import profile_path

        profiles = [profile_path(name) for name in args.profile]
        params = load_params(args.params, profiles, overrides=overrides(args.set) if applies else None)
        args.module.main(args, params)
    except (DataError, ParamsError, FileNotFoundError) as err:
        print(f"dygenc {args.command}: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `dygenc inspect ... | head`
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
