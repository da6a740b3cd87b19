"""The MLflow model: a pyfunc that answers questions about episodes, its registration, and champion
promotion.

The logged model holds the trained weights and config (``dygenc.model.checkpoint``) and this
package's code; the frozen LLM and the text encoder are referenced by id and loaded where the model
runs (the packaged SmolLM2 and MiniLM need no network).

Input (pyfunc ``predict`` and ``mlflow models serve``): records with ``episode`` (an episode object in
the episode JSONL format, or its JSON text) and optionally ``question``; without ``question`` every
question of the episode's ``qa`` is answered. Output: one record per question with ``episode_id``,
``question`` and ``answer``.
"""

from __future__ import annotations

import dataclasses
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import mlflow
from mlflow.exceptions import MlflowException
from mlflow.models.signature import ModelSignature
from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE
from mlflow.tracking import MlflowClient
from mlflow.types.schema import ParamSchema, ParamSpec

from dygenc.errors import DataError
from dygenc.io import load_json, write_json
from dygenc.params import Params
from dygenc.tracking import tracking_uri

PACKAGE_DIR = Path(__file__).resolve().parent
UI = "http://127.0.0.1:5000"  # where `mlflow ui` listens by default


class DyGEncPyfunc(mlflow.pyfunc.PythonModel):
    """Episode + question -> answer, embedding labels never seen in training on the fly.

    The model is loaded and run on one thread of its own. The scoring server calls ``predict`` from
    a pool of threads, and each thread that runs torch keeps its own team of OpenMP threads spinning:
    answering from another thread than the one that had run the model is much slower on few cores.
    """

    def load_context(self, context) -> None:
        self._torch_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dygenc-model")
        self.answerer = self._torch_thread.submit(self._load, context).result()

    @staticmethod
    def _load(context):
        from dygenc.answering import Answerer, AnswerSettings
        from dygenc.model.checkpoint import read_config

        model_dir = context.artifacts["model"]
        read_config(model_dir)  # a model of another format is refused first, naming it
        settings = AnswerSettings.from_json(load_json(context.artifacts["answering"]), "the registered answering.json")
        return Answerer(model_dir, settings)

    def predict(self, context, model_input: Any, params: dict | None = None) -> list[dict]:
        from dygenc.answering import answer_records

        params = params or {}
        try:
            return self._torch_thread.submit(
                answer_records, self.answerer, model_input, params.get("retrieval"), bool(params.get("explain"))
            ).result()
        except DataError as err:  # the scoring server turns this into a 400 response and keeps serving
            raise MlflowException(str(err), INVALID_PARAMETER_VALUE) from None


def _pyfunc_spec(model_dir: str | Path, settings, tmp: str) -> dict:
    """The arguments of ``mlflow.pyfunc.log_model`` / ``save_model`` for a trained model folder that
    answers with ``settings`` (an :class:`~dygenc.answering.AnswerSettings`)."""
    answering = Path(tmp) / "answering.json"
    write_json(answering, dataclasses.asdict(settings))
    # Episodes are nested and vary in shape: no input schema, only the call's parameters.
    signature = ModelSignature(
        inputs=None,
        outputs=None,
        params=ParamSchema([ParamSpec("retrieval", "boolean", False), ParamSpec("explain", "boolean", False)]),
    )
    return {
        "python_model": DyGEncPyfunc(),
        "artifacts": {"model": str(model_dir), "answering": str(answering)},
        "code_paths": [str(PACKAGE_DIR)],
        "pip_requirements": _requirements(),
        "signature": signature,
    }


def log_pyfunc(model_dir: str | Path, run_id: str, params: Params) -> str:
    """Logs the trained model to the run as an MLflow pyfunc model, with the settings it answers
    with (those of the evaluation); returns its model URI."""
    from dygenc.answering import AnswerSettings

    mlflow.set_tracking_uri(tracking_uri(params.mlflow))
    with tempfile.TemporaryDirectory() as tmp, mlflow.start_run(run_id=run_id):
        info = mlflow.pyfunc.log_model(
            name="dygenc", **_pyfunc_spec(model_dir, AnswerSettings.from_params(params), tmp)
        )
    return info.model_uri


def save_pyfunc(out: str | Path, model_dir: str | Path, settings) -> None:
    """Writes the pyfunc model that :func:`log_pyfunc` logs to the folder ``out`` instead (served
    with ``dygenc serve --model out``), answering with ``settings``."""
    with tempfile.TemporaryDirectory() as tmp:
        mlflow.pyfunc.save_model(str(out), **_pyfunc_spec(model_dir, settings, tmp))


def load_registered(uri: str, params: Params) -> Predictor:
    """A model to ``predict`` with: a saved model folder, or any MLflow model URI
    (``models:/dygenc@champion``, ``models:/dygenc/3``, ``runs:/<id>/dygenc``)."""
    if Path(uri).is_dir():
        from dygenc.answering import Answerer, AnswerSettings, answer_records

        answerer = Answerer(uri, AnswerSettings.from_params(params))
        return Predictor(lambda data, retrieval, explain: answer_records(answerer, data, retrieval, explain))
    mlflow.set_tracking_uri(tracking_uri(params.mlflow))
    try:
        model = mlflow.pyfunc.load_model(uri)
    except MlflowException as err:
        raise DataError(f"cannot load model {uri!r} from {tracking_uri(params.mlflow)}: {err.message}") from None
    return Predictor(
        lambda data, retrieval, explain: model.predict(data, params={"retrieval": bool(retrieval), "explain": explain})
    )


class Predictor:
    """One ``predict(records, retrieval, explain)`` for a model folder and an MLflow model alike;
    errors come back as :class:`DataError`."""

    def __init__(self, predict):
        self._predict = predict

    def predict(self, data, retrieval: bool | None = None, explain: bool = False) -> list[dict]:
        try:
            return self._predict(data, retrieval, explain)
        except MlflowException as err:
            raise DataError(err.message) from None


def _requirements() -> list[str]:
    """The package's own runtime requirements (its code travels with the model)."""
    from importlib.metadata import PackageNotFoundError, requires

    try:
        return [r for r in (requires("dygenc") or []) if "extra ==" not in r]
    except PackageNotFoundError:  # running from a source checkout
        return []


GATE_SPLIT = "val"  # the split that chose the model: the gate compares on it, never on the reported split


def _gate_tags(result: dict, data: str) -> dict[str, str]:
    """What two versions must share to be compared, and the figures, as version tags."""
    gate = result.get(GATE_SPLIT)
    reported = result[result["split"]]
    return {
        "eval.split": result["split"],
        "eval.accuracy": str(reported["metrics"]["accuracy"]),
        "eval.accuracy_shuffled_graphs": str(reported["shuffled_graphs"]["metrics"]["accuracy"]),
        "gate.split": GATE_SPLIT if gate else "",
        "gate.accuracy": str(gate["metrics"]["accuracy"]) if gate else "",
        "gate.questions": gate["question_set"] if gate else "",
        "variant": result.get("variant", ""),
        "data": data,
    }


def _not_comparable(champion, new: dict[str, str]) -> list[str]:
    """Why a champion cannot be compared with a new version (empty: it can)."""
    old = champion.tags
    why = []
    if not new["gate.split"]:
        why.append(f"the new version was not evaluated on {GATE_SPLIT}")
    elif not old.get("gate.split"):
        why.append(f"champion v{champion.version} records no {GATE_SPLIT} evaluation")
    elif old.get("gate.questions") != new["gate.questions"]:
        why.append(f"the {GATE_SPLIT} questions differ (evaluate.limit_questions or the data changed)")
    if not new["data"] or not old.get("data"):
        why.append("a data version is missing")
    elif old["data"] != new["data"]:
        why.append(f"the data differ ({old['data']} against {new['data']})")
    return why


def champion_version(client: MlflowClient, name: str, alias: str):
    """The version carrying ``alias``, or None when no version does. Any other registry failure is an
    error: a registry that cannot be read never counts as "no champion yet"."""
    try:
        aliases = client.get_registered_model(name).aliases
        return client.get_model_version(name, aliases[alias]) if alias in aliases else None
    except MlflowException as err:
        raise DataError(f"the model registry could not be read ({err.message}); nothing was promoted") from None


def register(params: Params, model_dir: str, eval_metrics: str, log=print) -> dict:
    """Logs and registers the model, and moves the champion alias to it only when its accuracy on
    ``val`` (the split that chose it) beats the champion's on the same questions of the same data; a
    tie keeps the champion. The decision, both numbers and every reason are printed and logged."""
    cfg = params.registry
    result = load_json(eval_metrics)
    run_id = result.get("mlflow_run_id")
    if not run_id:
        raise DataError(f"{eval_metrics} names no MLflow run: run `dygenc train` and `dygenc evaluate` first")
    client = MlflowClient(tracking_uri(params.mlflow))
    champion = champion_version(client, cfg.registered_model, cfg.champion_alias) if _registered(client, cfg) else None
    uri = log_pyfunc(model_dir, run_id, params)
    tags = _gate_tags(result, _data_key(client, run_id))
    version = mlflow.register_model(uri, cfg.registered_model, tags=tags)
    new_acc = float(tags["gate.accuracy"]) if tags["gate.accuracy"] else None
    old_acc = float(champion.tags["gate.accuracy"]) if champion and champion.tags.get("gate.accuracy") else None
    promote, reason = decide(champion, tags, new_acc, old_acc)
    client.update_model_version(
        cfg.registered_model,
        version.version,
        description=_version_description(cfg.registered_model, version.version, result, tags["data"] or "unversioned"),
    )
    if promote:
        client.set_registered_model_alias(cfg.registered_model, cfg.champion_alias, version.version)
    champion_now = version if promote else champion
    if champion_now is not None:
        client.update_registered_model(
            cfg.registered_model,
            description=_model_description(cfg, champion_now.version, champion_now.tags),
        )
    decision = {
        "registered_model": cfg.registered_model,
        "version": int(version.version),
        "promoted": promote,
        "reason": reason,
        "gate_split": GATE_SPLIT,
        "accuracy": new_acc,
        "champion_accuracy_before": old_acc,
        "champion_version_before": int(champion.version) if champion else None,
        "model_uri": uri,
    }
    client.set_tag(run_id, "registry.decision", reason)
    client.set_tag(run_id, "registry.version", str(version.version))
    client.log_metric(run_id, "registry/promoted", float(promote))
    experiment = client.get_run(run_id).info.experiment_id
    state = "promoted to @" + cfg.champion_alias if promote else "not promoted"
    log(
        f"register: {cfg.registered_model} v{version.version} — {state}: {reason}\n"
        f"register: with `mlflow ui` running, the runs are at {UI}/#/experiments/{experiment}/runs?workflowType="
        f"machine_learning and the model at {UI}/#/models/{cfg.registered_model}"
    )
    return decision


def decide(champion, tags: dict[str, str], new_acc: float | None, old_acc: float | None) -> tuple[bool, str]:
    """Whether a new version (its ``tags``, its ``val`` accuracy ``new_acc``) takes the champion
    alias from ``champion`` (None: there is none), and why."""
    if champion is None:
        if new_acc is None:
            return False, f"not evaluated on {GATE_SPLIT}: cannot be a champion"
        return True, "no champion yet"
    if why := _not_comparable(champion, tags):
        return False, f"not comparable with champion v{champion.version}, kept: " + "; ".join(why)
    if new_acc > old_acc:
        return True, f"{GATE_SPLIT} accuracy {new_acc:.4f} beats champion v{champion.version}'s {old_acc:.4f}"
    verb = "ties" if new_acc == old_acc else "does not beat"
    return False, f"{GATE_SPLIT} accuracy {new_acc:.4f} {verb} champion v{champion.version}'s {old_acc:.4f}"


def _registered(client: MlflowClient, cfg) -> bool:
    """Whether the registered model exists yet (the first registration creates it)."""
    try:
        return bool(client.search_registered_models(filter_string=f"name = '{cfg.registered_model}'"))
    except MlflowException as err:
        raise DataError(f"the model registry could not be read ({err.message}); nothing was registered") from None


def _headline(result: dict) -> str:
    block = result[result["split"]]
    by_type = ", ".join(
        f"{k} {v:.3f}" for k, v in block["by_type"]["accuracy"].items() if isinstance(v, float) and k != "Average"
    )
    m = block["metrics"]
    text = f"accuracy {m['accuracy']:.3f}" + (f" ({by_type})" if by_type else "")
    text += f", exact match {m['exact_match']:.3f}"
    if "multiple_choice_accuracy" in m:
        text += f", multiple-choice accuracy {m['multiple_choice_accuracy']:.3f}"
    return text + f", {block['shuffled_graphs']['metrics']['accuracy']:.3f} with another episode's graphs"


def _version_description(name: str, version, result: dict, data: str) -> str:
    gate = result.get(GATE_SPLIT)
    chosen = f" Chosen on {GATE_SPLIT}: accuracy {gate['metrics']['accuracy']:.3f}." if gate else ""
    return (
        f"DyGEnc ({result.get('variant', 'dygenc')}): answers questions about an episode of textual scene graphs.\n\n"
        f"Data version {data}; reported on {result['split']} ({result[result['split']]['n_questions']} questions): "
        f"{_headline(result)}.{chosen} Trained in MLflow run {result.get('mlflow_run_id')}.\n\n"
        f"Serve: `dygenc serve --model models:/{name}/{version}`; "
        f"answer: `dygenc answer --model models:/{name}/{version} --episode EPISODE.jsonl`."
    )


def _model_description(cfg, champion_version, tags: dict) -> str:
    figures = ""
    if tags.get("gate.accuracy"):
        figures = f", {GATE_SPLIT} accuracy {float(tags['gate.accuracy']):.3f}"
    if tags.get("eval.accuracy"):
        figures += f", {tags.get('eval.split')} accuracy {float(tags['eval.accuracy']):.3f}"
    return (
        "DyGEnc: a graph transformer, temporal encoding and Q-Former compress a sequence of textual scene "
        "graphs (one per key frame) into soft tokens for a LoRA-tuned LLM, which answers questions about "
        "the scene. Input: records with an `episode` in the episode JSONL format and optionally a `question`; "
        "output: one answer per question.\n\n"
        f"@{cfg.champion_alias} is v{champion_version}{figures}: the best version on the same {GATE_SPLIT} questions "
        f"of the same data. Serve it with `dygenc serve --model models:/{cfg.registered_model}@{cfg.champion_alias}` "
        "(mlflow models serve in the current environment); each version's description names its data and figures."
    )


def _data_key(client: MlflowClient, run_id: str) -> str:
    """The data version the run trained on: its training dataset input's digest (empty: none logged)."""
    for item in client.get_run(run_id).inputs.dataset_inputs:
        if any(tag.key == "mlflow.data.context" and tag.value == "training" for tag in item.tags):
            return item.dataset.digest
    return ""
