"""The paper's models, Llama 3.2 and ModernBERT, as tiny random-weight copies of their architectures
built with their own ``transformers`` classes and tokenizers (offline), loaded by path through the
pipeline: chat template, special tokens, LoRA targets, embedding widths, one training run and one
answer on the CPU, so that a GPU user's first run meets no shape or template error."""

import json
from pathlib import Path

import pytest
import torch
from conftest import TINY_MODEL, project_params

from dygenc.cli import main
from dygenc.data.prompts import GRAPH_END, GRAPH_START, PromptBuilder
from dygenc.params import load_params, profile_path

# Llama 3.2 Instruct's template, less its tool-calling branches
LLAMA3_TEMPLATE = (
    "{{- bos_token }}"
    '{%- if not date_string is defined %}{%- set date_string = "26 Jul 2024" %}{%- endif %}'
    "{%- if messages[0]['role'] == 'system' %}{%- set system_message = messages[0]['content']|trim %}"
    "{%- set messages = messages[1:] %}{%- else %}{%- set system_message = '' %}{%- endif %}"
    '{{- "<|start_header_id|>system<|end_header_id|>\\n\\n" }}'
    '{{- "Cutting Knowledge Date: December 2023\\n" }}{{- "Today Date: " + date_string + "\\n\\n" }}'
    '{{- system_message }}{{- "<|eot_id|>" }}'
    "{%- for message in messages %}"
    "{{- '<|start_header_id|>' + message['role'] + '<|end_header_id|>\\n\\n' + message['content'] | trim + '<|eot_id|>' }}"
    "{%- endfor %}"
    "{%- if add_generation_prompt %}{{- '<|start_header_id|>assistant<|end_header_id|>\\n\\n' }}{%- endif %}"
)
LLAMA3_SPECIAL = ["<|begin_of_text|>", "<|end_of_text|>", "<|start_header_id|>", "<|end_header_id|>", "<|eot_id|>"]


def save_tiny_llama3(out: Path) -> Path:
    """A 2-layer Llama 3.2 (grouped-query attention, llama3 RoPE scaling, tied embeddings) with the
    packaged SmolLM2 vocabulary plus Llama 3's special tokens and chat template; no pad token, as
    Llama 3.2's tokenizer."""
    from transformers import AutoTokenizer, LlamaConfig, LlamaForCausalLM

    from dygenc.model.llm import packaged_gguf

    gguf = packaged_gguf()
    tokenizer = AutoTokenizer.from_pretrained(gguf.parent, gguf_file=gguf.name)
    tokenizer.add_special_tokens({"additional_special_tokens": LLAMA3_SPECIAL}, replace_extra_special_tokens=True)
    tokenizer.bos_token, tokenizer.eos_token, tokenizer.pad_token = "<|begin_of_text|>", "<|eot_id|>", None
    tokenizer.chat_template = LLAMA3_TEMPLATE
    torch.manual_seed(0)
    config = LlamaConfig(
        vocab_size=len(tokenizer),
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=16,
        max_position_embeddings=131072,  # Llama 3.2's context
        rope_theta=500000.0,
        rope_scaling={
            "rope_type": "llama3",
            "factor": 32.0,
            "high_freq_factor": 4.0,
            "low_freq_factor": 1.0,
            "original_max_position_embeddings": 8192,
        },
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=[tokenizer.convert_tokens_to_ids(t) for t in ("<|end_of_text|>", "<|eot_id|>")],
        tie_word_embeddings=True,
        initializer_range=0.2,
    )
    LlamaForCausalLM(config).save_pretrained(out)
    tokenizer.save_pretrained(out)
    return out


def save_tiny_modernbert(out: Path, texts: list[str]) -> Path:
    """A 2-layer ModernBERT (alternating local / global attention) with a byte-level BPE tokenizer
    trained on ``texts`` and ModernBERT's special tokens, as a plain HF folder (no
    sentence-transformers config: it gets mean pooling)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import ModernBertConfig, ModernBertModel, PreTrainedTokenizerFast

    special = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]
    bpe = Tokenizer(models.BPE(unk_token="[UNK]"))
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    bpe.train_from_iterator(texts, trainers.BpeTrainer(vocab_size=400, special_tokens=special))
    bpe.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]", special_tokens=[(t, bpe.token_to_id(t)) for t in ("[CLS]", "[SEP]")]
    )
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=bpe,
        pad_token="[PAD]",
        unk_token="[UNK]",
        cls_token="[CLS]",
        sep_token="[SEP]",
        mask_token="[MASK]",
        model_max_length=512,
        model_input_names=["input_ids", "attention_mask"],
    )
    torch.manual_seed(0)
    config = ModernBertConfig(
        vocab_size=len(tokenizer),
        hidden_size=48,
        intermediate_size=96,
        num_hidden_layers=2,
        num_attention_heads=4,
        global_attn_every_n_layers=2,
        local_attention=16,
        max_position_embeddings=512,
        pad_token_id=tokenizer.pad_token_id,
        cls_token_id=tokenizer.cls_token_id,
        sep_token_id=tokenizer.sep_token_id,
        bos_token_id=tokenizer.cls_token_id,
        eos_token_id=tokenizer.sep_token_id,
    )
    ModernBertModel(config).save_pretrained(out)
    tokenizer.save_pretrained(out)
    return out


@pytest.fixture(scope="module")
def llama3(tmp_path_factory):
    return save_tiny_llama3(tmp_path_factory.mktemp("llama3"))


@pytest.fixture(scope="module")
def modernbert(tmp_path_factory, prepared):
    from dygenc.data.embeddings import LabelTable

    return save_tiny_modernbert(tmp_path_factory.mktemp("modernbert"), LabelTable.load(prepared["embeddings"]).texts)


def test_the_gpu_profile_names_the_papers_models_in_bf16():
    params = load_params(
        project_params.__defaults__ or "params.yaml", [profile_path("paper"), profile_path("paper-gpu")]
    )
    assert (params.model.llm, params.embed.encoder) == (
        "meta-llama/Llama-3.2-3B-Instruct",
        "answerdotai/ModernBERT-base",
    )
    assert (params.runtime.precision, params.runtime.attn_implementation) == ("bf16-mixed", "sdpa")
    assert (
        params.train.batch_size % params.train.micro_batch_size == 0 and params.train.lr == 2e-5
    )  # the paper's recipe kept
    assert list(params.model.lora.target_modules) == ["q_proj", "v_proj"]


def test_modernbert_embeds_through_the_text_encoder_with_mean_pooling(modernbert):
    from transformers import AutoModel, AutoTokenizer

    from dygenc.data.embeddings import TextEncoder

    encoder = TextEncoder(str(modernbert), batch_size=4, dtype="float64")
    texts = ["person", "a cup on the table", "Which object was taken by the person?"]
    vectors = encoder.encode(texts)
    assert encoder.dim == 48 and vectors.shape == (3, 48)
    tokenizer, bert = AutoTokenizer.from_pretrained(modernbert), AutoModel.from_pretrained(modernbert).double()
    inputs = tokenizer(texts, padding=True, return_tensors="pt")
    assert inputs.input_ids[0, 0] == tokenizer.cls_token_id  # [CLS] ... [SEP], as ModernBERT's own
    with torch.no_grad():
        hidden = bert(**inputs).last_hidden_state
    mask = inputs.attention_mask.unsqueeze(-1).double()
    mean = (hidden * mask).sum(1) / mask.sum(1)
    assert torch.allclose(torch.from_numpy(vectors).double(), mean, atol=1e-5)


def test_llama3_loads_with_its_template_special_tokens_and_lora_targets(llama3):
    from dygenc.model.checkpoint import build_model

    params = project_params(**TINY_MODEL, **{"model.llm": str(llama3)})
    model, tokenizer = build_model(params.model, feature_dim=52, question_dim=48, attn_implementation="sdpa")
    prompts = PromptBuilder(tokenizer, params.model.system_prompt)
    assert tokenizer.pad_token == "<|eot_id|>"  # Llama 3.2 has none: the end of turn pads
    assert prompts.turn_end == "<|eot_id|>" and prompts.stop_ids == [tokenizer.convert_tokens_to_ids("<|eot_id|>")]
    encoded = prompts.encode("Which object was taken?", num_soft_tokens=2, answer="The cup.")
    text = tokenizer.decode(encoded.input_ids)
    assert text.startswith("<|begin_of_text|><|start_header_id|>system<|end_header_id|>\n\nCutting Knowledge Date")
    assert text.endswith("<|eot_id|><|start_header_id|>assistant<|end_header_id|>\n\n")
    ids = [tokenizer.convert_tokens_to_ids(t) for t in (GRAPH_START, GRAPH_END)]
    assert [encoded.input_ids[encoded.soft_slots.start - 1], encoded.input_ids[encoded.soft_slots.stop]] == ids
    assert tokenizer.decode(encoded.answer_ids) == "The cup.<|eot_id|>"
    lora = {name.split(".lora_A")[0] for name, _ in model.llm.named_parameters() if ".lora_A" in name}
    assert sorted({n.rsplit(".", 1)[1] for n in lora}) == ["q_proj", "v_proj"] and len(lora) == 4  # 2 layers
    assert model.llm.get_input_embeddings().weight.shape == (len(tokenizer), 64)


def test_gradient_checkpointing_recomputes_each_llm_layer_in_backward(llama3, prepared):
    from conftest import SampleData

    from dygenc.model.checkpoint import build_model
    from dygenc.model.llm import enable_gradient_checkpointing
    from dygenc.training import DyGEncModule

    data = SampleData(prepared)
    params = project_params(**TINY_MODEL, **{"model.llm": str(llama3)})
    calls = []
    for checkpointing in (False, True):
        model, tokenizer = build_model(
            params.model, feature_dim=data.feature_dim, question_dim=data.table.dim, attn_implementation="sdpa"
        )
        if checkpointing:
            enable_gradient_checkpointing(model.llm)
        prompts = PromptBuilder(tokenizer, params.model.system_prompt)
        module = DyGEncModule(model, params.train, prompts)
        activation = model.llm.get_base_model().model.layers[0].mlp.act_fn  # inside the checkpointed layer
        seen = []
        activation.register_forward_hook(lambda *_, seen=seen: seen.append(1))
        loss, _ = module.loss(data.batch(data.questions("train", 4), params.model, prompts, layouts=("answer",)))
        in_forward = len(seen)
        loss.backward()
        calls.append((in_forward, len(seen) - in_forward))
    # without checkpointing the rows' common prefix runs apart from the rest of the rows; with it, whole
    # rows (a recomputed layer would write the prefix's keys into the cache again), recomputed in backward
    assert calls == [(2, 0), (1, 1)]


def test_a_training_run_and_an_answer_with_both_models(llama3, modernbert, prepared, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    sets = {
        **TINY_MODEL,
        "model.llm": str(llama3),
        "embed.encoder": str(modernbert),
        "runtime.attn_implementation": "sdpa",
        "runtime.gradient_checkpointing": True,
        "align.epochs": 1,
        "align.batch_size": 16,
        "train.epochs": 1,
        "train.batch_size": 16,
        "train.micro_batch_size": 8,
        "train.val_accuracy_questions": 4,
        "mlflow.tracking_uri": f"sqlite:///{tmp_path}/mlflow.db",
    }
    args = [a for key, value in sets.items() for a in ("-S", f"{key}={json.dumps(value)}")]
    common = ["--params", str(Path(__file__).resolve().parents[1] / "params.yaml")]
    shards = str(prepared["shards"])
    assert main([*common, "embed", *args, "--shards", shards, "--out", "embeddings"]) == 0
    assert json.loads((tmp_path / "embeddings" / "texts.json").read_text())["encoder"] == str(modernbert)
    data = ["--shards", shards, "--embeddings", "embeddings"]
    assert main([*common, "align", *args, *data, "--out", "align"]) == 0
    assert main([*common, "train", *args, *data, "--align", "align", "--out", "model", "--metrics", "train.json"]) == 0
    trained = json.loads((tmp_path / "train.json").read_text())
    assert trained["epochs"] == 1 and trained["skipped_batches"] == 0 and trained["best_val_loss"] > 0
    capsys.readouterr()
    episode = Path(__file__).resolve().parents[1] / "examples" / "episode.jsonl"
    assert main([*common, "answer", "--model", "model", "--episode", str(episode), "--format", "jsonl"]) == 0
    answers = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert answers and all(isinstance(a["answer"], str) for a in answers)
