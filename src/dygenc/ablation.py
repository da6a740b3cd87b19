"""The paper's ablation grids as DVC experiments, and their results table from MLflow.

Each grid is a list of named variants, each a set of params overrides. ``dygenc grid run NAME``
hands every variant to DVC (``dvc exp run --temp -S ...``, one after the other, or queued with
``--queue`` for ``dvc exp run --run-all``), tagged in MLflow with the grid and variant names;
``dygenc grid table NAME`` reads those runs back and prints a table shaped like the paper's.
"""

from __future__ import annotations

import copy
import shlex
from pathlib import Path

import yaml

from dygenc.environment import run_tool, tool_command, tool_env
from dygenc.evaluation.metrics import STAR_TYPES
from dygenc.params import PROFILES, Params, ParamsError, from_dict, overlay_settings, set_dotted, to_dict
from dygenc.tracking import tracking_uri

_NO_GRAPH = {
    "model.temporal_encoding": "none",
    "model.sequence_encoder": False,
    "model.qformer.question_aware": False,
    "model.qformer.frame_offsets": 0,
    "align.enabled": False,
    "model.projector": "mlp",
}
# The paper's architecture and recipe (profiles/paper.yaml: no stage 1, question-agnostic queries,
# mean pooling, an MLP projector, one learning rate of 2e-5, a warm-up epoch, 5 epochs).
_PAPER = overlay_settings(PROFILES / "paper.yaml")
_UNTRANSLATED = {"translation.objects": False, "translation.actions": False}
# a quarter of the training episodes renamed, in both stages, to words no training text has
_RENAMING = {"embed.rename_words": 5000, "align.rename_objects": 0.25, "train.rename_objects": 0.25}
_ACTION_RENAMING = {"align.rename_actions": 0.25, "train.rename_actions": 0.25}

GRIDS: dict[str, dict[str, dict]] = {
    # paper Table I: temporal encoding at k = 1
    "temporal": {
        name: {"model.temporal_encoding": name, "model.num_query_tokens": 1} for name in ("te", "ape", "rope")
    },
    # paper Table II: number of Q-Former query tokens
    "query_tokens": {f"k{k}": {"model.num_query_tokens": k} for k in (1, 2, 4, 16)},
    # paper Table III: components, with the text baselines and the question-only floor
    "components": {
        "zero_shot": {"model.variant": "zero_shot", "train.epochs": 0, **_NO_GRAPH},
        # every graph as text makes a long prompt: small micro-batches fit in a CPU machine's memory
        "full_text": {"model.variant": "full_text", "train.micro_batch_size": 4, **_NO_GRAPH},
        "GE": {
            "model.temporal_encoding": "none",
            "model.sequence_encoder": False,
            "model.qformer.question_aware": False,
            "model.qformer.frame_offsets": 0,
        },
        "GE+TE": {
            "model.temporal_encoding": "rope",
            "model.sequence_encoder": False,
            "model.qformer.question_aware": False,
            "model.qformer.frame_offsets": 0,
        },
        "GE+SE": {"model.temporal_encoding": "none", "model.sequence_encoder": True},
        "GE+TE+SE": {"model.temporal_encoding": "rope", "model.sequence_encoder": True},
        "question_only": {"model.variant": "question_only", **_NO_GRAPH},
    },
    # what makes the graph path learn from a small sample: each mechanism switched off in turn
    "learning": {
        "default": {},
        "no stage 1": {"align.enabled": False, "model.projector": "mlp"},
        "mlp projector": {"model.projector": "mlp"},
        "question-agnostic queries": {"model.qformer.question_aware": False, "model.qformer.frame_offsets": 0},
        "no frame offsets": {"model.qformer.frame_offsets": 0},
        "no null key": {"model.qformer.null_key": False},
        "no anchor time": {"model.anchor_time": False},
        "edge durations": {"model.edge_durations": True},  # off by default: on here
        "no question prize": {"model.gnn.question_prize": False},
        "mean pooling": {"model.gnn.pooling": "mean", "model.gnn.question_prize": False},
        "no closed answers": {"align.closed_answers": 0},
        "questions one by one": {"align.episode_batches": False, "train.episode_batches": False},
        "fixed PE signs": {"align.flip_pe_signs": False, "train.flip_pe_signs": False},
        "no grounding": {"grounding.enabled": False},
        "paper": dict(_PAPER),
    },
    # whole recipes: the paper's, for comparison
    "profiles": {"paper": dict(_PAPER)},
    # objects and verbs never seen in training (the sample's test_novel_* splits): each mechanism, alone and together
    # (each names grounding and translation: the demo's params.yaml does both, the paper neither)
    "open_vocabulary": {
        "paper": {"grounding.enabled": False, **_UNTRANSLATED},
        "grounding by text": {
            "grounding.enabled": True,
            "grounding.pointer_weight": 0.0,
            "grounding.actions": False,
            **_UNTRANSLATED,
        },
        "grounding with the pointer": {"grounding.enabled": True, "grounding.actions": False, **_UNTRANSLATED},
        "pointer + the action's verb": {"grounding.enabled": True, "grounding.actions": True, **_UNTRANSLATED},
        "translation": {"grounding.enabled": False, "translation.objects": True, "translation.actions": True},
        "translation + pointer + action": {
            "grounding.enabled": True,
            "grounding.actions": True,
            "translation.objects": True,
            "translation.actions": True,
        },
        # label-renaming augmentation: reading a label off the graph the only way to name it
        "renaming + pointer + action": {
            "grounding.enabled": True,
            "grounding.actions": True,
            **_RENAMING,
            **_UNTRANSLATED,
        },
        "renaming + translation + pointer + action": {
            "grounding.enabled": True,
            "grounding.actions": True,
            **_RENAMING,
        },
        "renaming objects and actions + translation + pointer + action": {
            "grounding.enabled": True,
            "grounding.actions": True,
            **_RENAMING,
            **_ACTION_RENAMING,
        },
    },
    # a question in words no training question has (test_novel_phrasing against the same questions in
    # test_agqa): the question's embedding in the Q-Former's queries (and the frame offsets it weighs),
    # and the LLM's own language kept by a lighter LoRA (the same scale alpha / r, a quarter of the rank)
    "wording": {
        "default": {},
        "question-agnostic queries": {"model.qformer.question_aware": False, "model.qformer.frame_offsets": 0},
        "lighter LoRA": {"model.lora.r": 2, "model.lora.alpha": 4},
    },
}
NOVEL_SPLITS = ("test_novel_rooms", "test_novel_objects", "test_novel_verbs")


def grid(name: str) -> dict[str, dict]:
    if name not in GRIDS:
        raise ParamsError(f"unknown grid {name!r}; choose one of: {', '.join(GRIDS)}")
    return GRIDS[name]


def variant_params(base: Params, overrides: dict) -> Params:
    """The params a variant trains with; refuses impossible combinations before any work."""
    values = copy.deepcopy(to_dict(base))
    for dotted, value in overrides.items():
        set_dotted(values, dotted, value)
    return from_dict(values).check_choices()


def experiment_commands(
    name: str, base: Params, extra: dict, queue: bool, only: list[str] | None = None, force: bool = False
) -> list[list[str]]:
    """One ``dvc exp run`` per variant (or the ``only`` ones), every variant validated first.

    ``force`` reruns variants that already ran on this commit: DVC refuses a second experiment of the
    same name on one baseline unless ``-f`` overwrites it."""
    variants = grid(name)
    unknown = sorted(set(only or []) - set(variants))
    if unknown:
        raise ParamsError(f"grid {name} has no variant {unknown[0]!r}; choose from: {', '.join(variants)}")
    commands = []
    for variant, overrides in variants.items():
        if only and variant not in only:
            continue
        settings = {
            **extra,
            **overrides,
            "mlflow.tags.ablation": name,
            "mlflow.tags.variant": variant,
            "mlflow.run_name": f"{name}/{variant}",
            "mlflow.tracking_uri": tracking_uri(base.mlflow),
        }
        try:
            variant_params(base, settings)
        except ParamsError as err:
            raise ParamsError(f"grid {name} variant {variant}: {err}") from None
        # --temp: each variant runs from the committed baseline, so one's settings never leak into the next
        command = ["dvc", "exp", "run", "--queue" if queue else "--temp", *(["-f"] if force else [])]
        command += ["-n", _exp_name(name, variant)]
        for key, value in settings.items():
            # ++: Hydra's add-or-override, as tags and run names are not in params.yaml yet
            command += [
                "-S",
                f"++{key}={yaml.safe_dump(value, default_flow_style=True).strip().removesuffix('...').strip()}",
            ]
        commands.append(command)
    return commands


def _exp_name(grid_name: str, variant: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in f"{grid_name}-{variant}").strip("-").lower()


def run_grid(
    name: str, base: Params, extra: dict, queue: bool, dry_run: bool, only=None, force=False, log=print
) -> None:
    commands = experiment_commands(name, base, extra, queue, only, force)
    for command in commands:
        log(shlex.join(command))
        if not dry_run:  # the DVC of this environment, whose stage commands find this environment's dygenc
            code = run_tool(tool_command(*command), env=tool_env())
            if code:
                raise SystemExit(f"grid {name}: `dvc exp run` of {command[command.index('-n') + 1]} exited with {code}")
    if queue and not dry_run:
        log(f"queued {len(commands)} experiments: run them with `dvc exp run --run-all` (add -j N for N at once)")


def results(name: str, base: Params) -> list[dict]:
    """The latest finished train run of each variant of a grid, from MLflow."""
    from mlflow.tracking import MlflowClient

    variants = grid(name)  # an unknown name fails before the store is touched
    client = MlflowClient(tracking_uri(base.mlflow))
    experiment = client.get_experiment_by_name(base.mlflow.experiment)
    if experiment is None:
        return []
    runs = client.search_runs(
        [experiment.experiment_id],
        filter_string=f"tags.ablation = '{name}' and tags.`dygenc.stage` = 'train' and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
    )
    latest: dict[str, dict] = {}
    for run in runs:
        variant = run.data.tags.get("variant")
        if variant in latest or "eval/accuracy" not in run.data.metrics:
            continue
        latest[variant] = {"variant": variant, "run_id": run.info.run_id, **run.data.metrics}
    return [latest[v] for v in variants if v in latest]


def table(rows: list[dict], title: str) -> str:
    """Markdown table: per question type (STAR's four, else the AGQA categories the runs logged),
    Average, shuffled-graph accuracy, compression, training time."""
    prefix = "eval/accuracy_by_type_"
    logged = sorted({k[len(prefix) :] for r in rows for k in r if k.startswith(prefix) and k != f"{prefix}Average"})
    types = list(STAR_TYPES) if not logged or set(logged) <= set(STAR_TYPES) else logged
    body = [
        [
            r["variant"],
            *(_fmt(r.get(f"{prefix}{t}")) for t in types),
            _fmt(r.get("eval/accuracy")),
            _fmt(r.get("eval/accuracy_shuffled_graphs")),
            _fmt(r.get("eval/compression"), "{:.3f}x"),  # three decimals: k = 1 compresses to ~0.003x
            _fmt(r.get("train/seconds"), "{:.0f}"),
        ]
        for r in rows
    ]
    return _markdown(title, ["Setup", *types, "Avg.", "Shuffled", "Compr.", "Train s"], body)


def open_vocabulary_table(rows: list[dict], title: str) -> str:
    """Markdown table: accuracy on the in-vocabulary test split and on each open-vocabulary split
    (with the share of it grounding would reach), the LLM's graph tokens a question and compression."""
    body = [
        [
            r["variant"],
            _fmt(r.get("eval/accuracy")),
            *(_fmt(r.get(f"eval/{split}/accuracy")) for split in NOVEL_SPLITS),
            _fmt(r.get("eval/llm_input_tokens"), "{:.1f}"),
            _fmt(r.get("eval/compression"), "{:.3f}x"),
        ]
        for r in rows
    ]
    header = ["Setup", "In-vocab test", "Novel rooms", "Novel objects", "Novel verbs", "LLM tokens", "Compr."]
    return _markdown(title, header, body)


def wording_table(rows: list[dict], title: str) -> str:
    """Markdown table: the STAR-format test split, the AGQA-format one (all, binary, open), the same
    AGQA questions in held-out wordings and what the new wording cost."""
    body = []
    for r in rows:
        agqa, reworded = r.get("eval/test_agqa/accuracy"), r.get("eval/test_novel_phrasing/accuracy")
        body.append(
            [
                r["variant"],
                _fmt(r.get("eval/accuracy")),
                _fmt(agqa),
                *(_fmt(r.get(f"eval/test_agqa/accuracy_by_type_ans_type_{kind}")) for kind in ("binary", "open")),
                _fmt(reworded),
                _fmt(None if agqa is None or reworded is None else agqa - reworded),
            ]
        )
    header = ["Setup", "STAR test", "AGQA test", "binary", "open", "new wordings", "cost"]
    return _markdown(title, header, body)


def _markdown(title: str, header: list[str], body: list[list[str]]) -> str:
    lines = [f"**{title}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in body]) + "\n"


def _fmt(value, pattern: str = "{:.2f}") -> str:
    return "-" if value is None else pattern.format(value)


def write_table(name: str, base: Params, out: str | Path | None) -> str:
    render = {"open_vocabulary": open_vocabulary_table, "wording": wording_table}.get(name, table)
    text = render(results(name, base), f"Grid {name} ({len(grid(name))} variants)")
    if out:
        from dygenc.io import atomic_file

        with atomic_file(out) as handle:
            handle.write(text)
    return text
