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
        "000100": {"rel_pairs": [["o000", "o003"]], "rel_labels": ["r002"], "actions": ["a000"],
                   "bbox": [[0, 0, 1, 1]], "bbox_labels": ["o003"]},
        "000009": {"rel_pairs": [["o000", "o001"], ["o000", "o001"], ["o001", "o002"]],
                   "rel_labels": ["r001", "r002", "r000"], "actions": ["a001"],
                   "bbox": [[0, 0, 1, 1], [0, 0, 1, 1]], "bbox_labels": ["o001", "o002"]},
        "000010": {"rel_pairs": [["o000", "o001"], ["o000", "o001"], ["o001", "o002"]],
                   "rel_labels": ["r001", "r002", "r000"], "actions": ["a001"],
                   "bbox": [[0, 0, 1, 1], [0, 0, 1, 1]], "bbox_labels": ["o001", "o002"]},
        "000050": {"rel_pairs": [], "rel_labels": [], "actions": [], "bbox": [], "bbox_labels": []},
        "000060": {"rel_pairs": [], "rel_labels": [], "actions": ["a002"], "bbox": [], "bbox_labels": []},
    }  # fmt: skip


def write_star(root: Path, records=None, split="train") -> Path:
    mapping = root / "mapping_annotations"
    mapping.mkdir(parents=True, exist_ok=True)
    for name, text in STAR_MAPPING.items():
        (mapping / name).write_text(text)
    if records is None:
        records = [
            {"question_id": "Interaction_T1_1", "question": "Which object was taken by the person?",
             "answer": "The cup/glass/bottle.", "video_id": "V1", "start": 0.0, "end": 4.0,
             "choices": [{"choice_id": 1, "choice": "The book."}, {"choice_id": 0, "choice": "The cup/glass/bottle."}],
             "situations": star_situations()},
            {"question_id": "Sequence_T1_2", "question": "Which object did the person close after they took the cup/glass/bottle?",
             "answer": "The closet/cabinet.", "video_id": "V1", "start": 0.0, "end": 4.0,
             "choices": [{"choice_id": 0, "choice": "The closet/cabinet."}], "situations": star_situations()},
        ]  # fmt: skip
    (root / f"STAR_{split}.json").write_text(json.dumps(records))
    return root


@pytest.fixture
def star_dir(tmp_path):
    return write_star(tmp_path / "star")


@pytest.fixture(scope="session")
def prepared(tmp_path_factory):
    """A small embedded sample, prepared and embedded: {"root", "shards", "embeddings"}."""
    from dygenc.cli import main

    root = tmp_path_factory.mktemp("prepared")
    assert main(["sample", str(root / "data"), "--train-questions", "48", "--val-questions", "24"]) == 0
    assert main(["prepare", "--dataset", "star", "--raw", str(root / "data"), "--out", str(root / "shards")]) == 0
    assert main(["embed", "--shards", str(root / "shards"), "--out", str(root / "embeddings")]) == 0
    return {"root": root, "shards": root / "shards", "embeddings": root / "embeddings"}


@pytest.fixture(scope="session")
def tiny_llm_dir(tmp_path_factory):
    """A randomly initialized 2-layer Llama with SmolLM2's tokenizer, saved like any HF checkpoint."""
    import torch
    from transformers import AutoTokenizer, LlamaConfig, LlamaForCausalLM

    from dygenc.model.llm import packaged_gguf

    gguf = packaged_gguf()
    tokenizer = AutoTokenizer.from_pretrained(gguf.parent, gguf_file=gguf.name)
    torch.manual_seed(0)
    config = LlamaConfig(vocab_size=len(tokenizer), hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=512,
                         bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                         tie_word_embeddings=True)  # fmt: skip
    out = tmp_path_factory.mktemp("tiny-llm")
    LlamaForCausalLM(config).save_pretrained(out)
    tokenizer.save_pretrained(out)
    return out


@pytest.fixture
def tiny_params(tiny_llm_dir):
    """Model params sized for tests, on the tiny LLM."""
    from dygenc.params import from_dict

    return from_dict({
        "model": {"llm": str(tiny_llm_dir), "graph_dim": 32, "num_query_tokens": 2,
                  "gnn": {"layers": 2, "heads": 2, "hidden_dim": 32},
                  "qformer": {"heads": 2, "ffn_mult": 2, "question_aware": True}},
        "train": {"precision": "32-true"},
    })  # fmt: skip


def save_untrained_model(out, params, prepared):
    """Builds the model ``params`` describe (freshly initialized) and saves it as the train stage does."""
    import torch

    from dygenc.data.datamodule import DyGEncDataModule
    from dygenc.model.checkpoint import build_model, save_model

    dm = DyGEncDataModule(prepared["shards"], prepared["embeddings"], batch_size=4, max_graphs=256)
    dm.setup()
    torch.manual_seed(0)
    model = build_model(params.model, dm.feature_dim, dm.table.dim)
    save_model(out, model, {"feature_dim": dm.feature_dim, "question_dim": dm.table.dim,
                            "text_encoder": "sentence-transformers/all-MiniLM-L6-v2", "lap_pe_k": 4})  # fmt: skip
    return out
