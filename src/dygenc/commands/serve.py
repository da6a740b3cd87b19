"""``dygenc serve``: ``mlflow models serve`` of a registered model, in this environment."""

from __future__ import annotations

import argparse
import os
import shlex

from dygenc.params import Params


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default="models:/dygenc@champion")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=5001)
    parser.add_argument(
        "--workers", type=int, default=1, help="server processes, each with its own copy of the model (default: 1)"
    )


def main(args: argparse.Namespace, params: Params) -> None:
    from dygenc.environment import tool_command, tool_env
    from dygenc.tracking import tracking_uri

    env = tool_env(MLFLOW_TRACKING_URI=tracking_uri(params.mlflow))  # the store params.yaml names
    serve = [
        "models",
        "serve",
        "-m",
        args.model,
        "--env-manager",
        "local",
        "-h",
        args.host,
        "-p",
        str(args.port),
        "-w",
        str(args.workers),
    ]
    print("serve: mlflow", shlex.join(serve), flush=True)
    command = tool_command("mlflow", *serve)
    os.execve(command[0], command, env)
