import json

import pytest
from conftest import TINY_MODEL, project_params, save_tiny_llm

from dygenc.stages import align as align_stage
from dygenc.stages import train as train_stage
from dygenc.tracking import data_version


@pytest.fixture
def params(tiny_llm_dir, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return project_params(
        **{
            **TINY_MODEL,
            "model.llm": str(tiny_llm_dir),
            "model.num_query_tokens": 1,
            "model.projector": "aligned",
            "align.enabled": True,
            "align.epochs": 2,
            "align.batch_size": 16,
            "train.epochs": 2,
            "train.batch_size": 16,
            "train.micro_batch_size": 8,
            "train.val_accuracy_questions": 8,
            "train.lr": 1e-3,
            "train.graph_lr": 1e-3,
            "train.warmup_epochs": 0.5,
            "mlflow.tracking_uri": f"sqlite:///{tmp_path}/mlflow.db",
        }
    )


def run_train(params, prepared, tmp_path, align=True):
    return train_stage.run(
        params,
        str(prepared["shards"]),
        str(prepared["embeddings"]),
        tmp_path / "model",
        align=tmp_path / "align" if align else None,
        checkpoints=tmp_path / "ckpt",
        metrics=str(tmp_path / "train.json"),
    )


def test_align_then_train_logs_to_mlflow_and_exports_the_model(params, prepared, tmp_path):
    import mlflow

    aligned = align_stage.run(params, str(prepared["shards"]), str(prepared["embeddings"]), tmp_path / "align")
    assert aligned["enabled"] and aligned["epochs"] == 2 and 0 <= aligned["val_accuracy"] <= 1
    result = run_train(params, prepared, tmp_path)
    assert (tmp_path / "model" / "config.json").is_file() and (tmp_path / "model" / "weights.safetensors").is_file()
    phrases = json.loads((tmp_path / "model" / "config.json").read_text())["answer_phrases"]
    assert phrases and all(
        isinstance(p, str) and p for p in phrases
    )  # the verbs the sample's answers put before labels
    config = json.loads((tmp_path / "model" / "config.json").read_text())
    relations = config["relation_labels"]
    assert "holding" in relations and "take" not in relations  # what grounding never takes for an action
    assert config["label_free_answers"] == []  # every answer of the sample names an object
    assert json.loads((tmp_path / "train.json").read_text())["run_id"] == result["run_id"]
    assert not (tmp_path / "ckpt" / "resume.json").exists()  # finished: nothing to resume
    client = mlflow.MlflowClient(params.mlflow.tracking_uri)
    run = client.get_run(result["run_id"])
    assert run.data.params["model.num_query_tokens"] == "1" and run.data.tags["dygenc.stage"] == "train"
    assert {
        "model/trainable_params",
        "model/total_params",
        "val/loss",
        "val/accuracy_subset",
        "train/loss",
        "align/val_accuracy",
    } <= set(run.data.metrics)
    assert run.data.tags["dygenc.align_run_id"] == aligned["run_id"]
    assert {"lr-AdamW/llm", "lr-AdamW/graph", "lr-AdamW/projector"} <= set(run.data.metrics)
    assert len(client.get_metric_history(run.info.run_id, "lr-AdamW/llm")) > 2  # per optimizer step
    assert len(client.get_metric_history(run.info.run_id, "val/loss")) == 2
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"checkpoints", "model"} <= artifacts
    # a model-training experiment (mlflow ui opens on its runs), every run naming the data it used
    experiment = client.get_experiment(run.info.experiment_id)
    assert experiment.tags["mlflow.experimentKind"] == "custom_model_development"
    for run_id in (aligned["run_id"], result["run_id"]):
        inputs = {i.dataset.name: i for i in client.get_run(run_id).inputs.dataset_inputs}
        assert set(inputs) == {"star/train", "star/val"}
        assert {i.tags[0].value for i in inputs.values()} == {"training", "validation"}
        assert inputs["star/train"].dataset.digest == data_version(str(prepared["shards"]))
        assert inputs["star/val"].dataset.source == json.dumps({"uri": str(prepared["shards"] / "val")})


def test_an_interrupted_training_resumes_from_its_last_checkpoint_in_the_same_run(
    params, prepared, tmp_path, monkeypatch
):
    import mlflow

    from dygenc.training import DyGEncModule

    params.align.enabled = False
    params.model.projector = "mlp"

    def crash_in_second_epoch(self):
        if self.current_epoch == 1:
            raise RuntimeError("the machine went away")  # after epoch 1 was checkpointed

    monkeypatch.setattr(DyGEncModule, "on_train_epoch_start", crash_in_second_epoch, raising=False)
    with pytest.raises(RuntimeError, match="went away"):
        run_train(params, prepared, tmp_path / "x", align=False)
    state = json.loads((tmp_path / "x" / "ckpt" / "resume.json").read_text())
    assert (tmp_path / "x" / "ckpt" / "last.ckpt").is_file()
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    result = run_train(params, prepared, tmp_path / "x", align=False)
    assert result["run_id"] == state["run_id"] and result["epochs"] == 2
    history = mlflow.MlflowClient(params.mlflow.tracking_uri).get_metric_history(result["run_id"], "val/loss")
    assert len(history) == 2  # one per epoch, across both attempts


def test_stage_2_refuses_stage_1_weights_of_another_graph_path(params, prepared, tmp_path):
    from dygenc.errors import ParamsError

    align_stage.run(params, str(prepared["shards"]), str(prepared["embeddings"]), tmp_path / "align")
    params.model.gnn.layers = 3
    with pytest.raises(
        ParamsError,
        match=r"stage 1 in .*align was trained with model.gnn.layers=2, but the params ask "
        r"for model.gnn.layers=3",
    ):
        run_train(params, prepared, tmp_path)


def test_the_learning_rate_warms_up_then_decays_as_a_half_cosine_over_a_real_fit(params, prepared, tmp_path):
    import mlflow

    from dygenc.training import lr_multiplier

    params.align.enabled, params.model.projector = False, "mlp"
    result = run_train(params, prepared, tmp_path, align=False)
    history = mlflow.MlflowClient(params.mlflow.tracking_uri).get_metric_history(result["run_id"], "lr-AdamW/llm")
    logged = list({m.step: m.value for m in sorted(history, key=lambda m: m.step)}.values())  # one per step
    # 48 questions in micro-batches of 8, accumulated to 16: 3 optimizer steps an epoch, 6 in two epochs;
    # half an epoch of warm-up rounds to 2 steps
    steps, warmup = 6, 2
    assert logged == pytest.approx([1e-3 * lr_multiplier(s, warmup, steps) for s in range(steps)])
    assert logged[0] == pytest.approx(1e-3 / warmup) and max(logged) == pytest.approx(1e-3)  # the peak is train.lr
    assert logged[warmup:] == sorted(logged[warmup:], reverse=True) and logged[-1] < 0.2e-3  # half-cycle cosine


def test_early_stopping_fires_and_the_export_is_the_best_checkpoint(params, prepared, tmp_path):
    """Validation questions whose answer the training never teaches ("person": the training questions
    with that answer) make the validation loss rise once the model has learned the answers' format:
    training stops after `patience` epochs without improvement, and the exported weights are the
    best epoch's, loaded strictly."""
    import itertools

    import mlflow
    import torch
    from safetensors.torch import load_file

    from dygenc.data.shards import iter_episodes, write_split

    shards = tmp_path / "shards"
    episodes = [e for e, _ in itertools.islice(iter_episodes(prepared["shards"] / "train"), 6)]
    write_split(episodes, shards / "train", "train", lap_pe_k=4, max_episodes_per_shard=1000, dataset="star")
    for episode in episodes:
        for question in episode.questions:
            question.answer = "person"  # an answer the training never asks for
    write_split(episodes, shards / "val", "val", lap_pe_k=4, max_episodes_per_shard=1000, dataset="star")
    params.align.enabled, params.model.projector = False, "mlp"
    # the question prize hands the soft tokens the person node, which the questions name: the untaught
    # answer's loss then keeps creeping down instead of rising
    params.model.gnn.question_prize = False
    t = params.train
    t.epochs, t.patience, t.lr, t.graph_lr, t.grad_clip, t.warmup_epochs = 20, 2, 5e-2, 1e-2, 1.0, 0.0
    params.model.llm = str(save_tiny_llm(tmp_path / "llm", initializer_range=0.5))
    result = train_stage.run(
        params, str(shards), str(prepared["embeddings"]), tmp_path / "model", None, tmp_path / "ckpt", None
    )
    history = mlflow.MlflowClient(params.mlflow.tracking_uri).get_metric_history(result["run_id"], "val/loss")
    losses = [m.value for m in sorted(history, key=lambda m: m.step)]
    best_epoch = losses.index(min(losses))
    assert result["epochs"] == best_epoch + 1 + params.train.patience < params.train.epochs  # stopped early
    assert all(loss > losses[best_epoch] for loss in losses[best_epoch + 1 :])  # no improvement since
    assert result["best_val_loss"] == pytest.approx(losses[best_epoch])
    best = torch.load(tmp_path / "ckpt" / "best.ckpt", map_location="cpu", weights_only=True)
    assert best["epoch"] == best_epoch
    exported = load_file(str(tmp_path / "model" / "weights.safetensors"))
    assert exported.keys() == best["state_dict"].keys()
    assert all(torch.equal(exported[k], best["state_dict"][k]) for k in exported)


def assert_same_weights(first, second):
    """Stage 1's and stage 2's weights in two run folders are equal bit for bit."""
    from safetensors.torch import load_file

    for weights in ("align/graph_path.safetensors", "model/weights.safetensors"):
        one, two = load_file(str(first / weights)), load_file(str(second / weights))
        assert one.keys() == two.keys() and all(bool((one[k] == two[k]).all()) for k in one), weights


def test_the_same_settings_give_the_same_weights_and_metrics(params, prepared, tmp_path):
    """Two runs repeat bit for bit: runtime.deterministic picks PyTorch's deterministic kernels
    (the default backward of the question pooling's gather accumulates with atomics)."""
    assert params.runtime.deterministic == "warn"
    runs = []
    for name in ("first", "second"):
        folder = tmp_path / name
        aligned = align_stage.run(params, str(prepared["shards"]), str(prepared["embeddings"]), folder / "align")
        trained = run_train(params, prepared, folder)
        runs.append((aligned, trained, folder))
    (a1, t1, f1), (a2, t2, f2) = runs
    assert (a1["val_accuracy"], a1["val_loss"]) == (a2["val_accuracy"], a2["val_loss"])
    assert t1["best_val_loss"] == t2["best_val_loss"]
    assert_same_weights(f1, f2)


def test_no_test_string_reaches_the_trained_weights(params, prepared, tmp_path):
    """A copy of the sample whose test split is another split (other questions about objects no
    training episode has) trains to the same weights: stage 1 and stage 2 fit, start and pick
    nothing from a split but train and val."""
    import shutil

    from dygenc.stages import embed as embed_stage

    poisoned = {"shards": tmp_path / "poisoned" / "shards", "embeddings": tmp_path / "poisoned" / "embeddings"}
    shutil.copytree(prepared["shards"], poisoned["shards"])
    shutil.rmtree(poisoned["shards"] / "test")
    shutil.copytree(prepared["shards"] / "test_novel_objects", poisoned["shards"] / "test")
    embed_stage.run(poisoned["shards"], poisoned["embeddings"], params.embed, log=lambda _: None)
    folders = []
    for name, data in (("clean", prepared), ("poisoned", poisoned)):
        folder = tmp_path / name
        align_stage.run(params, str(data["shards"]), str(data["embeddings"]), folder / "align")
        run_train(params, data, folder)
        folders.append(folder)
    assert_same_weights(*folders)


def test_both_stages_train_with_renamed_labels_and_repeat_bit_for_bit(params, prepared, tmp_path):
    """Label renaming in both stages (objects and actions), over a table with rename words: the
    renamed strings are embedded on the fly, and two runs still give the same weights."""
    from safetensors.torch import load_file

    from dygenc.stages import embed as embed_stage

    params.embed.rename_words = 300
    for section in (params.align, params.train):
        section.rename_objects, section.rename_actions = 0.5, 0.5
    embeddings = tmp_path / "renamed-embeddings"
    embed_stage.run(prepared["shards"], embeddings, params.embed, log=lambda _: None)
    data = {"shards": prepared["shards"], "embeddings": embeddings}
    for name in ("first", "second"):
        align_stage.run(params, str(data["shards"]), str(embeddings), tmp_path / name / "align")
        run_train(params, data, tmp_path / name)
    assert_same_weights(tmp_path / "first", tmp_path / "second")
    params.align.rename_objects = params.align.rename_actions = 0.0
    plain = tmp_path / "plain"
    align_stage.run(params, str(prepared["shards"]), str(prepared["embeddings"]), plain / "align")
    one, two = (load_file(str(folder / "align" / "graph_path.safetensors")) for folder in (tmp_path / "first", plain))
    assert any(not bool((one[k] == two[k]).all()) for k in one)  # renaming changed what stage 1 learned
