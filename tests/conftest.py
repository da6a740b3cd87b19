import json
import os
from pathlib import Path

import pytest

# Tests never reach a hub, and share one embedding / LLM cache per session.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


@pytest.fixture(scope="session", autouse=True)
def _cache_dir(tmp_path_factory):
    if "DYGENC_TEST_CACHE_DIR" in os.environ:  # reuse across runs (the dequantized LLM, embeddings)
        os.environ["DYGENC_CACHE_DIR"] = os.environ["DYGENC_TEST_CACHE_DIR"]
    else:
        os.environ["DYGENC_CACHE_DIR"] = str(tmp_path_factory.mktemp("dygenc-cache"))
    yield


STAR_MAPPING = {
    "object_classes.txt": "o000 person\no001 cup/glass/bottle\no002 table\no003 closet/cabinet\no004 book\n",
    "relationship_classes.txt": "r000 on\nr001 holding\nr002 touching\nr003 in_front_of\n",
    "verb_classes.txt": "v000 close\nv001 take\nv002 open\n",
    "action_classes.txt": "a000 close a closet/cabinet\na001 take a cup/glass/bottle from somewhere\na002 open a book\n",
    "action_mapping.txt": "a000 v000 o003\na001 v001 o001\na002 v002 o004\n",
}


def star_situations():
    """Frames of one clip, listed out of order: 9 < 10 < 100 numerically, "000010" sorts before "000009" never."""
    return {
        "000100": {
            "rel_pairs": [["o000", "o003"]],
            "rel_labels": ["r002"],
            "actions": ["a000"],
            "bbox": [[0, 0, 1, 1]],
            "bbox_labels": ["o003"],
        },
        "000009": {
            "rel_pairs": [["o000", "o001"], ["o000", "o001"], ["o001", "o002"]],
            "rel_labels": ["r001", "r002", "r000"],
            "actions": ["a001"],
            "bbox": [[0, 0, 1, 1], [0, 0, 1, 1]],
            "bbox_labels": ["o001", "o002"],
        },
        "000010": {
            "rel_pairs": [["o000", "o001"], ["o000", "o001"], ["o001", "o002"]],
            "rel_labels": ["r001", "r002", "r000"],
            "actions": ["a001"],
            "bbox": [[0, 0, 1, 1], [0, 0, 1, 1]],
            "bbox_labels": ["o001", "o002"],
        },
        "000050": {"rel_pairs": [], "rel_labels": [], "actions": [], "bbox": [], "bbox_labels": []},
        "000060": {"rel_pairs": [], "rel_labels": [], "actions": ["a002"], "bbox": [], "bbox_labels": []},
    }


def write_star(root: Path, records=None, split="train") -> Path:
    mapping = root / "mapping_annotations"
    mapping.mkdir(parents=True, exist_ok=True)
    for name, text in STAR_MAPPING.items():
        (mapping / name).write_text(text)
    if records is None:
        records = [
            {
                "question_id": "Interaction_T1_1",
                "question": "Which object was taken by the person?",
                "answer": "The cup/glass/bottle.",
                "video_id": "V1",
                "start": 0.0,
                "end": 4.0,
                "choices": [
                    {"choice_id": 1, "choice": "The book."},
                    {"choice_id": 0, "choice": "The cup/glass/bottle."},
                ],
                "situations": star_situations(),
            },
            {
                "question_id": "Sequence_T1_2",
                "question": "Which object did the person close after they took the cup/glass/bottle?",
                "answer": "The closet/cabinet.",
                "video_id": "V1",
                "start": 0.0,
                "end": 4.0,
                "choices": [{"choice_id": 0, "choice": "The closet/cabinet."}],
                "situations": star_situations(),
            },
        ]
    (root / f"STAR_{split}.json").write_text(json.dumps(records))
    return root


@pytest.fixture
def star_dir(tmp_path):
    return write_star(tmp_path / "star")


@pytest.fixture(scope="session")
def prepared(tmp_path_factory):
    """A small STAR-format sample, prepared and embedded: {"root", "shards", "embeddings"} (the
    AGQA-format part and the mix are tests/test_cli.py's and test_readme.py's)."""
    from dygenc.cli import main

    root = tmp_path_factory.mktemp("prepared")
    assert (
        main(
            [
                "sample",
                str(root / "data"),
                "-S",
                "sample.train_questions=48",
                "-S",
                "sample.val_questions=24",
                "-S",
                "sample.test_questions=24",
                "-S",
                "sample.novel_questions=16",
                "-S",
                "sample.agqa_train_questions=0",
                "-S",
                "sample.agqa_test_questions=0",
                "-S",
                "sample.episode_train_questions=0",
                "-S",
                "sample.episode_test_questions=0",
            ]
        )
        == 0
    )
    assert main(["prepare", "-S", "prepare.also={}", "--raw", str(root / "data"), "--out", str(root / "shards")]) == 0
    assert main(["embed", "--shards", str(root / "shards"), "--out", str(root / "embeddings")]) == 0
    return {"root": root, "shards": root / "shards", "embeddings": root / "embeddings"}


def save_tiny_llm(out: Path, initializer_range: float = 0.02) -> Path:
    """A randomly initialized 2-layer Llama with SmolLM2's tokenizer, saved like any HF checkpoint.
    A larger ``initializer_range`` lets LoRA move its logits far enough to learn answers quickly
    (with the default the final norm caps them near uniform)."""
    import torch
    from transformers import AutoTokenizer, LlamaConfig, LlamaForCausalLM

    from dygenc.model.llm import packaged_gguf

    gguf = packaged_gguf()
    tokenizer = AutoTokenizer.from_pretrained(gguf.parent, gguf_file=gguf.name)
    torch.manual_seed(0)
    config = LlamaConfig(
        vocab_size=len(tokenizer),
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=512,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        tie_word_embeddings=True,
        initializer_range=initializer_range,
    )
    LlamaForCausalLM(config).save_pretrained(out)
    tokenizer.save_pretrained(out)
    return out


@pytest.fixture(scope="session")
def tiny_llm_dir(tmp_path_factory):
    return save_tiny_llm(tmp_path_factory.mktemp("tiny-llm"))


PROJECT_PARAMS = Path(__file__).resolve().parents[1] / "params.yaml"


def write_project_params(path: Path, overlay: dict) -> Path:
    """The project's params.yaml with a nested ``overlay`` ({"perceive": {"method": ...}}) written to ``path``."""
    import yaml

    from dygenc.params import _overlay

    values = _overlay(yaml.safe_load(PROJECT_PARAMS.read_text()), overlay)
    path.write_text(yaml.safe_dump(values))
    return path


def project_params(**overrides):
    """The project's params.yaml with dotted overrides ({"train.epochs": 1})."""
    from dygenc.params import load_params

    return load_params(PROJECT_PARAMS, overrides=overrides)


TINY_MODEL = {
    "model.graph_dim": 32,
    "model.num_query_tokens": 2,
    "model.gnn.layers": 2,
    "model.gnn.heads": 2,
    "model.gnn.hidden_dim": 32,
    "model.qformer.heads": 2,
    "model.qformer.ffn_mult": 2,
    "model.qformer.question_aware": True,
    "runtime.precision": "32-true",
    "train.limit_train_batches": 1.0,  # the demo's quarter of an epoch is less than one batch of tiny data
}


@pytest.fixture
def tiny_params(tiny_llm_dir):
    """The project's params with a model sized for tests, on the tiny LLM."""
    return project_params(**TINY_MODEL, **{"model.llm": str(tiny_llm_dir)})


def tiny_data(prepared):
    """The prepared sample's embedding table and node feature width."""
    from dygenc.data.embeddings import LabelTable
    from dygenc.data.shards import shard_info

    table = LabelTable.load(prepared["embeddings"])
    return table, table.dim + shard_info(str(prepared["shards"]))["lap_pe_k"]


class SampleData:
    """The prepared sample as the model tests use it: questions, and batches of them."""

    def __init__(self, prepared):
        self.shards = str(prepared["shards"])
        self.table, self.feature_dim = tiny_data(prepared)

    def questions(self, split: str, n: int | None = None):
        import itertools

        from dygenc.data.shards import QuestionStream

        return list(itertools.islice(QuestionStream(f"{self.shards}/{split}"), n))

    def batch(
        self, samples, config, prompts=None, layouts=("answer", "prompt"), max_graphs=256, pack_answers=False, **kwargs
    ):
        from dygenc.data.batch import Collator
        from dygenc.data.prompts import PromptLayouts

        laid_out = PromptLayouts(prompts, layouts, pack_answers=pack_answers) if prompts else None
        return Collator(self.table, config, max_graphs, laid_out, **kwargs)(samples)


def save_untrained_model(out, params, prepared):
    """Builds the model ``params`` describe (freshly initialized) and saves it as the train stage does."""
    import torch

    from dygenc.data.shards import training_vocabulary
    from dygenc.model.checkpoint import build_model, save_model

    table, feature_dim = tiny_data(prepared)
    torch.manual_seed(0)
    model, _ = build_model(params.model, feature_dim=feature_dim, question_dim=table.dim, attn_implementation="auto")
    save_model(
        out,
        model,
        {
            "feature_dim": feature_dim,
            "question_dim": table.dim,
            "text_encoder": "sentence-transformers/all-MiniLM-L6-v2",
            "text_encoder_dtype": "float64",
            "lap_pe_k": 4,
            **training_vocabulary(prepared["shards"]),
        },
    )
    return out


def make_tiny_project(root: Path, tiny_llm_dir: Path, items=("dvc.yaml", "params.yaml", "src", "examples")) -> Path:
    """A copy of the project with tiny settings (a 2-layer random Llama, 48 training questions), its
    sample in data/ under DVC, committed as a fresh clone would be, with `.venv` pointing at the
    environment running the tests."""
    import shutil
    import subprocess
    import sys

    import yaml

    project_root = Path(__file__).resolve().parents[1]
    for item in items:
        (shutil.copytree if (project_root / item).is_dir() else shutil.copy)(project_root / item, root / item)
    (root / ".venv").symlink_to(sys.prefix)
    params = yaml.safe_load((root / "params.yaml").read_text())
    params["sample"].update(
        train_questions=48,
        val_questions=16,
        test_questions=16,
        novel_questions=8,
        agqa_train_questions=32,
        agqa_test_questions=16,
        episode_train_questions=16,
        episode_test_questions=8,
    )
    params["model"].update(llm=str(tiny_llm_dir), graph_dim=32)
    params["model"]["gnn"].update(layers=2, heads=2, hidden_dim=32)
    params["model"]["qformer"].update(heads=2, ffn_mult=2)
    params["align"].update(epochs=1, batch_size=16)
    params["train"].update(
        epochs=1, batch_size=16, micro_batch_size=16, val_accuracy_questions=8, limit_train_batches=1.0
    )
    params["runtime"].update(precision="32-true")
    params["evaluate"].update(max_new_tokens=3)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (root / ".gitignore").write_text("/.venv\n/mlflow.db\n/mlartifacts/\n/checkpoints/\n")
    env = {**os.environ, "DVC_NO_ANALYTICS": "1"}
    python = [sys.executable, "-m"]
    subprocess.run(["git", "init", "-q"], cwd=root, check=True)
    subprocess.run([*python, "dvc", "init", "-q"], cwd=root, check=True, env=env)
    subprocess.run([*python, "dygenc.cli", "sample", "data"], cwd=root, check=True, env=env, capture_output=True)
    subprocess.run([*python, "dvc", "add", "-q", "data"], cwd=root, check=True, env=env)
    git = ["git", "-c", "user.name=dygenc", "-c", "user.email=dygenc@localhost"]
    subprocess.run(["git", "add", "-A"], cwd=root, check=True)
    subprocess.run([*git, "commit", "-qm", "A clone of the project"], cwd=root, check=True)
    return root
