"""Ablation grids: every variant is valid, bad names and impossible combinations are refused with the
valid choices, and the results table is read back from MLflow in the paper's shape."""

from __future__ import annotations

import os
import re
import shlex
import sys
from pathlib import Path

import pytest

from dygenc.ablation import GRIDS, PROFILES, experiment_commands, grid, results, variant_params
from dygenc.cli import main
from dygenc.params import Params, ParamsError, load_params, to_dict

PROJECT_PARAMS = Path(__file__).resolve().parents[1] / "params.yaml"
GRID_CHOICES = "choose one of: temporal, query_tokens, components, learning, profiles, open_vocabulary, wording"
TABLE_HEADER = "| Setup | Interaction | Sequence | Prediction | Feasibility | Avg. | Shuffled | Compr. | Train s |"


def value_at(params: Params, dotted: str):
    """The value of a dotted params key, e.g. ``model.qformer.question_aware``."""
    value = params
    for name in dotted.split("."):
        value = getattr(value, name)
    return value


def with_store(tracking_uri: str) -> Params:
    """The project's params with an MLflow store of the test's own."""
    return load_params(PROJECT_PARAMS, overrides={"mlflow.tracking_uri": tracking_uri})


def write_params(folder: Path, tracking_uri: str) -> Path:
    """A params.yaml holding the project's params and an MLflow store in ``folder``."""
    import yaml

    path = folder / "params.yaml"
    path.write_text(yaml.safe_dump(to_dict(with_store(tracking_uri))), encoding="utf-8")
    return path


def log_run(client, experiment_id: str, start_time: int, tags: dict[str, str], metrics: dict[str, float]) -> str:
    """A finished MLflow run with these tags and metrics, started at ``start_time`` (ms)."""
    run_id = client.create_run(experiment_id, start_time=start_time, tags=tags).info.run_id
    for name, value in metrics.items():
        client.log_metric(run_id, name, value)
    client.set_terminated(run_id)
    return run_id


def train_tags(ablation: str, variant: str, stage: str = "train") -> dict[str, str]:
    return {"dygenc.stage": stage, "ablation": ablation, "variant": variant}


ROPE_METRICS = {
    "eval/accuracy_by_type_Interaction": 0.612,
    "eval/accuracy_by_type_Sequence": 0.5,
    "eval/accuracy_by_type_Prediction": 0.444,
    "eval/accuracy_by_type_Feasibility": 0.4,
    "eval/accuracy": 0.523,
    "eval/accuracy_shuffled_graphs": 0.261,
    "eval/compression": 0.0712,
    "train/seconds": 123.4,
    # also logged by the evaluate stage, and not columns of their own
    "eval/accuracy_by_type_Average": 0.523,
    "eval/shuffled_graphs_accuracy_by_type_Interaction": 0.25,
    "eval/shuffled_graphs_accuracy_by_type_Average": 0.261,
}
# te was evaluated on Interaction and Sequence questions only, and logged no training time
TE_METRICS = {
    "eval/accuracy_by_type_Interaction": 0.7,
    "eval/accuracy_by_type_Sequence": 0.333,
    "eval/accuracy": 0.5166,
    "eval/accuracy_shuffled_graphs": 0.25,
    "eval/compression": 0.125,
}


OPEN_VOCABULARY_METRICS = {
    "eval/accuracy": 0.71,
    "eval/test_novel_rooms/accuracy": 0.58,
    "eval/test_novel_objects/accuracy": 0.64,
    "eval/test_novel_verbs/accuracy": 0.5,
    "eval/llm_input_tokens": 31.25,
    "eval/compression": 0.0312,
}
WORDING_METRICS = {
    "eval/accuracy": 0.8,
    "eval/test_agqa/accuracy": 0.75,
    "eval/test_agqa/accuracy_by_type_ans_type_binary": 0.9,
    "eval/test_agqa/accuracy_by_type_ans_type_open": 0.6,
    "eval/test_novel_phrasing/accuracy": 0.7,
}


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """An MLflow store with the temporal grid's rope and te train runs, beside runs the table must skip."""
    from mlflow.tracking import MlflowClient

    tmp_path = tmp_path_factory.mktemp("mlflow")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(uri)
    experiment = client.create_experiment("dygenc", artifact_location=(tmp_path / "mlartifacts").as_uri())
    stale = dict(ROPE_METRICS, **{"eval/accuracy": 0.1})
    log_run(client, experiment, 1_000, train_tags("temporal", "rope"), stale)  # superseded by the later rope run
    rope = log_run(client, experiment, 2_000, train_tags("temporal", "rope"), ROPE_METRICS)
    te = log_run(client, experiment, 3_000, train_tags("temporal", "te"), TE_METRICS)
    log_run(client, experiment, 4_000, train_tags("temporal", "ape"), {"eval/compression": 0.1})  # never evaluated
    log_run(client, experiment, 5_000, train_tags("temporal", "rope", stage="align"), {"eval/accuracy": 0.9})
    log_run(client, experiment, 6_000, train_tags("query_tokens", "k1"), {"eval/accuracy": 0.8})
    log_run(client, experiment, 7_000, train_tags("open_vocabulary", "translation"), OPEN_VOCABULARY_METRICS)
    log_run(client, experiment, 8_000, train_tags("wording", "lighter LoRA"), WORDING_METRICS)
    return {"uri": uri, "params": write_params(tmp_path, uri), "rope": rope, "te": te}


def test_results_keep_the_latest_evaluated_train_run_of_each_variant_in_grid_order(store):
    rows = results("temporal", with_store(store["uri"]))
    assert [(r["variant"], r["run_id"]) for r in rows] == [("te", store["te"]), ("rope", store["rope"])]
    assert rows[1] == {"variant": "rope", "run_id": store["rope"], **ROPE_METRICS}
    assert rows[0] == {"variant": "te", "run_id": store["te"], **TE_METRICS}


def test_grid_table_prints_and_writes_the_paper_shaped_markdown(store, tmp_path, capsys):
    out = tmp_path / "tables" / "temporal.md"
    assert main(["--params", str(store["params"]), "grid", "table", "temporal", "--out", str(out)]) == 0
    expected = (
        "\n".join(
            [
                "**Grid temporal (3 variants)**",
                "",
                TABLE_HEADER,
                "|---|---|---|---|---|---|---|---|---|",
                "| te | 0.70 | 0.33 | - | - | 0.52 | 0.25 | 0.125x | - |",
                "| rope | 0.61 | 0.50 | 0.44 | 0.40 | 0.52 | 0.26 | 0.071x | 123 |",
            ]
        )
        + "\n"
    )
    assert capsys.readouterr().out == expected
    assert out.read_text(encoding="utf-8") == expected


def test_open_vocabulary_table_shows_each_split_and_the_llm_tokens(store, capsys):
    assert main(["--params", str(store["params"]), "grid", "table", "open_vocabulary"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "**Grid open_vocabulary (9 variants)**",
        "",
        "| Setup | In-vocab test | Novel rooms | Novel objects | Novel verbs | LLM tokens | Compr. |",
        "|---|---|---|---|---|---|---|",
        "| translation | 0.71 | 0.58 | 0.64 | 0.50 | 31.2 | 0.031x |",
    ]


def test_wording_table_shows_what_a_new_wording_costs(store, capsys):
    assert main(["--params", str(store["params"]), "grid", "table", "wording"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "**Grid wording (3 variants)**",
        "",
        "| Setup | STAR test | AGQA test | binary | open | new wordings | cost |",
        "|---|---|---|---|---|---|---|",
        "| lighter LoRA | 0.80 | 0.75 | 0.90 | 0.60 | 0.70 | 0.05 |",
    ]


def test_grid_table_of_a_grid_without_runs_has_the_header_only(store, capsys):
    assert main(["--params", str(store["params"]), "grid", "table", "learning"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["**Grid learning (15 variants)**", "", TABLE_HEADER, "|---|---|---|---|---|---|---|---|---|"]


@pytest.mark.parametrize("base_name", ["paper profile", "project"])
@pytest.mark.parametrize(("grid_name", "variant"), [(g, v) for g, variants in GRIDS.items() for v in variants])
def test_every_variant_of_every_grid_is_valid_and_applies_its_overrides(base_name, grid_name, variant):
    overlays = [PROFILES / "paper.yaml"] if base_name == "paper profile" else []
    base = load_params(PROJECT_PARAMS, overlays=overlays)
    overrides = GRIDS[grid_name][variant]
    params = variant_params(base, overrides)
    for dotted, value in overrides.items():
        assert value_at(params, dotted) == value, dotted
    untouched = "model.llm"
    assert untouched not in overrides and value_at(params, untouched) == value_at(base, untouched)


def test_grids_hold_the_papers_variants():
    assert {name: list(variants) for name, variants in GRIDS.items()} == {
        "temporal": ["te", "ape", "rope"],
        "query_tokens": ["k1", "k2", "k4", "k16"],
        "components": ["zero_shot", "full_text", "GE", "GE+TE", "GE+SE", "GE+TE+SE", "question_only"],
        "learning": [
            "default",
            "no stage 1",
            "mlp projector",
            "question-agnostic queries",
            "no frame offsets",
            "no null key",
            "no anchor time",
            "edge durations",
            "no question prize",
            "mean pooling",
            "no closed answers",
            "questions one by one",
            "fixed PE signs",
            "no grounding",
            "paper",
        ],
        "profiles": ["paper"],
        "open_vocabulary": [
            "paper",
            "grounding by text",
            "grounding with the pointer",
            "pointer + the action's verb",
            "translation",
            "translation + pointer + action",
            "renaming + pointer + action",
            "renaming + translation + pointer + action",
            "renaming objects and actions + translation + pointer + action",
        ],
        "wording": ["default", "question-agnostic queries", "lighter LoRA"],
    }
    paper = variant_params(load_params(PROJECT_PARAMS), GRIDS["profiles"]["paper"])
    assert (paper.align.enabled, paper.model.qformer.question_aware, paper.model.gnn.pooling) == (False, False, "mean")
    assert paper.model.qformer.frame_offsets == 0
    assert (paper.model.projector, paper.train.lr, paper.train.graph_lr, paper.train.projector_lr) == (
        "mlp",
        2e-5,
        2e-5,
        None,
    )


def test_variant_params_leave_the_base_untouched():
    base = load_params(PROJECT_PARAMS)
    params = variant_params(base, GRIDS["components"]["question_only"])
    assert (params.model.variant, params.model.temporal_encoding, params.align.enabled) == (
        "question_only",
        "none",
        False,
    )
    assert (base.model.variant, base.model.temporal_encoding, base.align.enabled) == ("dygenc", "rope", True)


def test_experiment_commands_are_one_validated_dvc_run_per_variant():
    base = with_store("sqlite:////runs/mlflow.db")
    assert experiment_commands("temporal", base, {"train.epochs": 1}, queue=True, only=["rope"]) == [
        [
            "dvc",
            "exp",
            "run",
            "--queue",
            "-n",
            "temporal-rope",
            "-S",
            "++train.epochs=1",
            "-S",
            "++model.temporal_encoding=rope",
            "-S",
            "++model.num_query_tokens=1",
            "-S",
            "++mlflow.tags.ablation=temporal",
            "-S",
            "++mlflow.tags.variant=rope",
            "-S",
            "++mlflow.run_name=temporal/rope",
            "-S",
            "++mlflow.tracking_uri=sqlite:////runs/mlflow.db",
        ]
    ]
    for name, variants in GRIDS.items():
        commands = experiment_commands(name, base, {}, queue=False)
        experiments = [command[command.index("-n") + 1] for command in commands]
        assert len(set(experiments)) == len(variants), f"grid {name}: experiment names collide: {experiments}"
        assert len(commands) == len(variants)
        assert all(f"++mlflow.tags.variant={v}" in c for c, v in zip(commands, variants))


def test_grid_run_dry_run_prints_one_command_per_variant(tmp_path, capsys):
    params = write_params(tmp_path, f"sqlite:///{tmp_path}/mlflow.db")
    argv = ["--params", str(params), "grid", "run", "query_tokens", "--dry-run", "-S", "train.epochs=1"]
    assert main(argv) == 0
    commands = [shlex.split(line) for line in capsys.readouterr().out.splitlines()]
    assert [c[:6] for c in commands] == [
        ["dvc", "exp", "run", "--temp", "-n", f"query_tokens-k{k}"] for k in (1, 2, 4, 16)
    ]
    assert [c[6:10] for c in commands] == [
        ["-S", "++train.epochs=1", "-S", f"++model.num_query_tokens={k}"] for k in (1, 2, 4, 16)
    ]
    assert not (tmp_path / "mlflow.db").exists()
    # --force overwrites experiments of the same name from an earlier run on this commit
    assert main(argv + ["--force", "--only", "k2"]) == 0
    assert shlex.split(capsys.readouterr().out)[:7] == ["dvc", "exp", "run", "--temp", "-f", "-n", "query_tokens-k2"]


def test_unknown_grid_is_refused_with_the_grids_listed(store, capsys):
    with pytest.raises(ParamsError, match=f"unknown grid 'tempral'; {GRID_CHOICES}$"):
        grid("tempral")
    params = str(store["params"])
    assert main(["--params", params, "grid", "run", "tempral", "--dry-run"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == f"dygenc grid: error: unknown grid 'tempral'; {GRID_CHOICES}\n"
    assert main(["--params", params, "grid", "table", "tempral"]) == 2
    assert f"unknown grid 'tempral'; {GRID_CHOICES}" in capsys.readouterr().err


def test_unknown_variant_is_refused_with_the_grids_variants_listed(tmp_path, capsys):
    with pytest.raises(ParamsError, match="grid query_tokens has no variant 'k3'; choose from: k1, k2, k4, k16$"):
        experiment_commands("query_tokens", load_params(PROJECT_PARAMS), {}, queue=False, only=["k1", "k3"])
    params = write_params(tmp_path, f"sqlite:///{tmp_path}/mlflow.db")
    assert main(["--params", str(params), "grid", "run", "query_tokens", "--only", "k3", "--dry-run"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "grid query_tokens has no variant 'k3'; choose from: k1, k2, k4, k16" in captured.err


def test_unknown_grid_action_exits_non_zero_with_the_actions_listed(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["grid", "walk", "temporal"])
    assert exit_info.value.code == 2
    assert re.search(r"invalid choice: 'walk' \(choose from '?run'?, '?table'?\)", capsys.readouterr().err)


def test_temporal_encoding_without_a_graph_encoder_is_refused_naming_the_valid_settings():
    base = load_params(PROJECT_PARAMS)
    with pytest.raises(ParamsError) as refused:
        variant_params(
            base,
            {
                "model.variant": "question_only",
                "model.temporal_encoding": "rope",
                "model.sequence_encoder": False,
                "align.enabled": False,
            },
        )
    assert str(refused.value) == (
        "model.temporal_encoding='rope' needs the graph encoder, but model.variant='question_only' has none: "
        "set model.temporal_encoding to 'none' or model.variant to 'dygenc'"
    )
    with pytest.raises(
        ParamsError, match="model.temporal_encoding='sinusoid' is not valid; choose one of: none, rope, ape, te"
    ):
        variant_params(base, {"model.temporal_encoding": "sinusoid"})
    with pytest.raises(
        ParamsError, match=r"unknown parameter model\.temporal; valid keys here: .*, temporal_encoding, "
    ):
        variant_params(base, {"model.temporal": "rope"})


def test_frame_offsets_without_question_aware_queries_or_a_second_layer_are_refused():
    base = load_params(PROJECT_PARAMS)
    needs = "it needs model.qformer.question_aware=true and model.qformer.layers >= 2"
    with pytest.raises(ParamsError, match=needs):
        variant_params(base, {"model.qformer.question_aware": False})
    with pytest.raises(ParamsError, match=needs):
        variant_params(base, {"model.qformer.layers": 1})
    with pytest.raises(ParamsError, match="model.qformer.frame_offsets must be 0 or more, got -1"):
        variant_params(base, {"model.qformer.frame_offsets": -1})
    assert variant_params(base, {"model.qformer.question_aware": False, "model.qformer.frame_offsets": 0})


def test_a_question_prize_without_question_pooling_is_refused():
    base = load_params(PROJECT_PARAMS)
    with pytest.raises(ParamsError, match="model.gnn.question_prize=true steers question pooling: .* got 'mean'"):
        variant_params(base, {"model.gnn.pooling": "mean"})
    assert variant_params(base, {"model.gnn.pooling": "mean", "model.gnn.question_prize": False})


@pytest.fixture
def dvc_envs() -> list[dict]:
    return []


@pytest.fixture
def dvc_calls(monkeypatch: pytest.MonkeyPatch, dvc_envs) -> list[list[str]]:
    """Records the commands (and their environments) the grid would hand to DVC, running none of them."""
    calls: list[list[str]] = []

    def record(command, **kwargs):
        calls.append(command)
        dvc_envs.append(kwargs.get("env") or {})
        return 0

    monkeypatch.setattr("dygenc.ablation.run_tool", record)
    return calls


def test_grid_run_refuses_an_impossible_combination_before_any_training(tmp_path, capsys, dvc_calls, dvc_envs):
    params = write_params(tmp_path, f"sqlite:///{tmp_path}/mlflow.db")
    assert main(["--params", str(params), "grid", "run", "temporal", "-S", "model.variant=full_text"]) == 2
    assert capsys.readouterr().err == (
        "dygenc grid: error: grid temporal variant te: model.temporal_encoding='te' needs the graph encoder, but "
        "model.variant='full_text' has none: set model.temporal_encoding to 'none' or model.variant to 'dygenc'\n"
    )
    # the first two variants of components are valid, the third is not: nothing may start
    assert (
        main(
            [
                "--params",
                str(params),
                "grid",
                "run",
                "components",
                "-S",
                "align.enabled=false",
                "-S",
                "model.projector=aligned",
            ]
        )
        == 2
    )
    assert (
        "grid components variant GE: model.projector=aligned starts from the stage-1 head: set align.enabled=true"
        in (capsys.readouterr().err)
    )
    assert dvc_calls == []
    assert main(["--params", str(params), "grid", "run", "profiles", "--queue"]) == 0
    # the DVC of the running environment, with its scripts first on PATH for the stage commands
    assert [c[:8] for c in dvc_calls] == [
        [sys.executable, "-m", "dvc", "exp", "run", "--queue", "-n", "profiles-paper"]
    ]
    assert dvc_envs[0]["PATH"].split(os.pathsep)[0] == os.path.dirname(os.path.abspath(sys.executable))
    assert capsys.readouterr().out.splitlines()[-1] == (
        "queued 1 experiments: run them with `dvc exp run --run-all` (add -j N for N at once)"
    )


def test_a_failing_experiment_stops_the_grid_naming_it(tmp_path, monkeypatch):
    calls: list[list[str]] = []

    def fail(command, **kwargs):
        calls.append(command)
        return 255

    monkeypatch.setattr("dygenc.ablation.run_tool", fail)
    params = write_params(tmp_path, f"sqlite:///{tmp_path}/mlflow.db")
    with pytest.raises(SystemExit, match=r"grid temporal: `dvc exp run` of temporal-te exited with 255"):
        main(["--params", str(params), "grid", "run", "temporal"])
    assert len(calls) == 1  # the grid stops at the first failure
