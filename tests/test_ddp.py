"""Data parallelism: each rank's share of an epoch, and two CPU processes (gloo) through align and
train as a user launches them, compared with the same metrics computed in one process."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from conftest import TINY_MODEL, project_params
from safetensors.torch import load_file

from dygenc.cli import main
from dygenc.data.batch import Collator
from dygenc.data.datamodule import DyGEncDataModule
from dygenc.data.embeddings import LabelTable
from dygenc.data.prompts import PromptBuilder, PromptLayouts
from dygenc.data.shards import QuestionStream
from dygenc.model.checkpoint import load_model
from dygenc.model.dygenc import GraphPath
from dygenc.training import DyGEncModule, GraphAlignmentModule, choice_logits


def ids(stream: QuestionStream) -> list[str]:
    samples = list(stream)
    assert len(samples) == len(stream)  # __len__ is the rank's share
    return [s.question.question_id for s in samples]


@pytest.mark.parametrize("by_episode", [False, True])
@pytest.mark.parametrize("world_size", [2, 5])
def test_each_rank_reads_its_share_of_the_same_shuffled_order(prepared, world_size, by_episode):
    split = prepared["shards"] / "train"  # one shard: fewer shards than ranks

    def share(rank: int = 0, world: int = 1, pad: bool = True, seed: int = 3) -> list[str]:
        return ids(QuestionStream(split, 16, seed, by_episode, rank=rank, world_size=world, pad=pad))

    epoch = share()
    n = len(epoch)
    shares = [share(rank, world_size) for rank in range(world_size)]
    assert {len(s) for s in shares} == {math.ceil(n / world_size)}  # the same number of steps everywhere
    joined = [q for s in shares for q in s]
    # disjoint contiguous shares of the one order, completed with its first questions
    assert joined[:n] == epoch and joined[n:] == epoch[: len(joined) - n]
    if world_size == 5:
        assert len(joined) > n  # 48 questions: the last share is padded
    unpadded = [share(rank, world_size, pad=False) for rank in range(world_size)]
    assert [q for s in unpadded for q in s] == epoch  # validation: each question exactly once
    other = share(seed=4)
    assert other != epoch and sorted(other) == sorted(epoch)


def question_ids(loader) -> list[str]:
    return [r["question_id"] for batch in loader for r in batch.records]


def test_the_datamodule_shards_by_the_trainers_rank_and_shuffles_every_epoch(prepared):
    table = LabelTable.load(prepared["embeddings"])
    collate = Collator(table, project_params().model, 256)
    dm = DyGEncDataModule(
        str(prepared["shards"]),
        batch_size=8,
        train_collate=collate,
        val_collate=collate,
        shuffle_buffer=16,
        seed=0,
        num_workers=0,
        episode_batches=True,
    )

    def seen(rank: int, epoch: int) -> tuple[list[str], list[str], int]:
        dm.trainer = SimpleNamespace(global_rank=rank, world_size=2, current_epoch=epoch)
        train, val = dm.train_dataloader(), dm.val_dataloader()
        return question_ids(train), question_ids(val), len(train)

    (t0, v0, n0), (t1, v1, n1) = seen(0, 0), seen(1, 0)
    assert n0 == n1 and not set(t0) & set(t1) and not set(v0) & set(v1)
    whole = {split: sorted(s.question.question_id for s in dm.questions(split)) for split in ("train", "val")}
    assert sorted(t0 + t1) == whole["train"] and sorted(v0 + v1) == whole["val"]
    assert seen(0, 1)[0] != t0  # a new order in the next epoch


def run_cli(args: list[str], cwd: Path) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    dygenc = [sys.executable, "-m", "dygenc.cli"]
    done = subprocess.run([*dygenc, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-5000:]
    return done.stdout


def test_two_processes_train_align_and_train_as_one(prepared, tiny_llm_dir, tmp_path, capsys):
    import mlflow

    overrides = {
        **TINY_MODEL,
        "model.llm": str(tiny_llm_dir),
        "model.num_query_tokens": 1,
        "align.epochs": 1,
        "align.batch_size": 8,
        "train.epochs": 1,
        "train.batch_size": 8,
        "train.micro_batch_size": 8,
        "train.val_accuracy_questions": 8,
        "mlflow.tracking_uri": f"sqlite:///{tmp_path}/mlflow.db",
        "runtime.strategy": "ddp",
        "runtime.devices": 2,
        "runtime.accelerator": "cpu",
    }
    sets = [arg for key, value in overrides.items() for arg in ("-S", f"{key}={json.dumps(value)}")]
    params_file = Path(__file__).resolve().parents[1] / "params.yaml"
    data = ["--shards", str(prepared["shards"]), "--embeddings", str(prepared["embeddings"])]
    common = ["--params", str(params_file)]
    run_cli([*common, "align", *data, "--out", "align", *sets], tmp_path)
    out = run_cli(
        [*common, "train", *data, "--align", "align", "--out", "model", "--checkpoints", "ckpt", *sets], tmp_path
    )
    assert out.count("train: dygenc trained") == 1  # rank 0 alone reports

    # one MLflow run per stage, written by rank 0
    client = mlflow.MlflowClient(overrides["mlflow.tracking_uri"])
    runs = client.search_runs([client.get_experiment_by_name("dygenc").experiment_id])
    assert sorted(r.data.tags["dygenc.stage"] for r in runs) == ["align", "train"]

    # stage 1's validation accuracy is that of the whole split, computed here in one process
    params = project_params(**overrides)
    table = LabelTable.load(prepared["embeddings"])
    aligned = json.loads((tmp_path / "align" / "align.json").read_text())
    graph_path = GraphPath(params.model, feature_dim=aligned["feature_dim"], question_dim=table.dim)
    module = GraphAlignmentModule(graph_path, graph_dim=params.model.graph_dim, text_dim=table.dim, params=params.align)
    module.load_state_dict(load_file(str(tmp_path / "align" / "graph_path.safetensors")))
    module.eval()
    val = QuestionStream(prepared["shards"] / "val")
    samples = list(val)
    collate = Collator(table, params.model, 256)
    hits = []
    with torch.no_grad():
        for i in range(0, len(samples), 8):
            batch = collate(samples[i : i + 8])
            picked = choice_logits(module.scores(batch), batch).argmax(1)
            hits += [bool(p == t) for p, t in zip(picked, batch.choice_target) if t >= 0]
    assert aligned["val_accuracy"] == pytest.approx(sum(hits) / len(hits), abs=1e-6)

    # stage 2's best validation loss is the whole split's mean over answer tokens
    model, tokenizer, config = load_model(tmp_path / "model", "eager")
    prompts = PromptBuilder(tokenizer, params.model.system_prompt)
    collate = Collator(table, params.model, 256, PromptLayouts(prompts, ["answer"]))
    trained = DyGEncModule(model, params.train, prompts)
    model.eval()
    total, tokens = 0.0, 0
    with torch.no_grad():
        for i in range(0, len(samples), 5):  # batched unlike either rank: the loss does not depend on it
            loss, n = trained.loss(collate(samples[i : i + 5]))
            total, tokens = total + loss.item() * n, tokens + n
    assert config["train"]["best_val_loss"] == pytest.approx(total / tokens, rel=1e-4)

    # the exported model answers
    episode = params_file.parent / "examples" / "episode.jsonl"
    assert (
        main([*common, "answer", "--model", str(tmp_path / "model"), "--episode", str(episode), "--format", "jsonl"])
        == 0
    )
    answers = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert answers and all(isinstance(a["answer"], str) for a in answers)
