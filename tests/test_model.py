import dataclasses
import math

import pytest
import torch

from dygenc.data.datamodule import DyGEncDataModule
from dygenc.data.graphs import DataError
from dygenc.model.checkpoint import build_model, load_model, save_model
from dygenc.model.graph_encoder import GraphTransformer
from dygenc.model.projector import Projector
from dygenc.model.qformer import QFormer
from dygenc.model.temporal import RotaryTimeEncoding, build_temporal_encoding
from dygenc.params import ParamsError
from dygenc.training import DyGEncModule, lr_multiplier


@pytest.fixture
def data(prepared):
    dm = DyGEncDataModule(prepared["shards"], prepared["embeddings"], batch_size=6, max_graphs=256, with_text=True)
    dm.setup()
    return dm


def small_batch(dm, n=6):
    return dm.batches(dm.questions("train", n), n)[0]


def model_for(params, dm, **overrides):
    cfg = dataclasses.replace(params.model, **overrides)
    torch.manual_seed(0)
    return build_model(cfg, dm.feature_dim, dm.table.dim)


def test_component_shapes():
    torch.manual_seed(0)
    x, edge_attr = torch.randn(7, 12), torch.randn(5, 12)
    edge_index = torch.tensor([[0, 0, 1, 4, 5], [1, 2, 2, 3, 6]])
    batch = torch.tensor([0, 0, 0, 1, 1, 2, 2])
    for pooling in ("mean", "attention"):
        gnn = GraphTransformer(12, 16, 8, layers=3, heads=2, pooling=pooling).eval()
        assert gnn(x, edge_index, edge_attr, batch, num_graphs=3).shape == (3, 8)
    tokens, t = torch.randn(2, 5, 8), torch.rand(2, 5)
    for kind in ("none", "rope", "ape", "te"):
        assert build_temporal_encoding(kind, 8)(tokens, t).shape == (2, 5, 8)
    qformer = QFormer(8, num_queries=3, layers=2, heads=4, question_dim=6).eval()
    out, attention = qformer(tokens, torch.zeros(2, 5, dtype=torch.bool), torch.randn(2, 6), return_attention=True)
    assert out.shape == (2, 3, 8)
    assert len(attention) == 2 and attention[0].shape == (2, 4, 3, 5)
    assert Projector(8, 20)(out).shape == (2, 3, 20)


def test_padding_frames_change_nothing():
    torch.manual_seed(0)
    qformer = QFormer(8, num_queries=2, heads=2).eval()
    tokens = torch.randn(1, 3, 8)
    padded = torch.cat([tokens, 100 * torch.randn(1, 4, 8)], dim=1)
    mask = torch.tensor([[False] * 3 + [True] * 4])
    alone = qformer(tokens, torch.zeros(1, 3, dtype=torch.bool))
    assert torch.allclose(alone, qformer(padded, mask), atol=1e-5)


def test_graph_path_output_of_a_question_does_not_depend_on_its_batch(tiny_params, data):
    model = model_for(tiny_params, data).eval()
    samples = data.questions("train", 6)
    longest = max(range(6), key=lambda i: len(samples[i].frames))
    shortest = min(range(6), key=lambda i: len(samples[i].frames))
    alone = model.graph_path(data.collate([samples[shortest]]))[0]
    together = model.graph_path(data.collate([samples[shortest], samples[longest]]))[0][:1]
    assert torch.allclose(alone, together, atol=1e-5)


def test_rope_depends_on_relative_time_only():
    rope = RotaryTimeEncoding(16)
    x, y = torch.randn(1, 1, 16), torch.randn(1, 1, 16)

    def score(t1, t2):
        return (rope(x, torch.tensor([[t1]])) * rope(y, torch.tensor([[t2]]))).sum().item()

    assert score(0.1, 0.4) == pytest.approx(score(0.5, 0.8), rel=1e-4, abs=1e-4)
    assert score(0.1, 0.4) != pytest.approx(score(0.1, 0.9), abs=1e-3)


def test_reordering_frames_changes_the_sequence_encoding(tiny_params, data):
    model = model_for(tiny_params, data).eval()
    batch = small_batch(data, 1)
    reordered = dataclasses.replace(batch, t_norm=batch.t_norm.flip(0))
    assert not torch.allclose(model.graph_path(batch)[0], model.graph_path(reordered)[0], atol=1e-4)


@pytest.mark.parametrize("temporal", ["te", "rope"])
def test_only_graph_modules_lora_and_graph_tokens_receive_gradients(tiny_params, data, temporal):
    model = model_for(tiny_params, data, temporal_encoding=temporal)
    model.loss(small_batch(data)).backward()
    with_grad = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert with_grad, "nothing received a gradient"
    for name in with_grad:
        assert name.startswith(("graph_path.", "projector.")) or "lora_" in name or "trainable_tokens" in name, name
    assert any(n.startswith("graph_path.encoder.") for n in with_grad)
    assert any(n.startswith("graph_path.sequence_encoder.") for n in with_grad)
    assert any(n.startswith("projector.") for n in with_grad)
    assert any("lora_" in n for n in with_grad)
    if temporal == "te":
        assert any(n.startswith("graph_path.temporal.") for n in with_grad)
    base = [p for n, p in model.llm.named_parameters() if "lora_" not in n and "trainable_tokens" not in n]
    assert base and all(not p.requires_grad and p.grad is None for p in base)


def test_warmup_then_half_cosine_schedule():
    assert lr_multiplier(0, 10, 110) == pytest.approx(0.1)
    assert lr_multiplier(9, 10, 110) == pytest.approx(1.0)
    assert lr_multiplier(10, 10, 110) == pytest.approx(1.0)
    assert lr_multiplier(60, 10, 110) == pytest.approx(0.5)
    assert lr_multiplier(110, 10, 110) == pytest.approx(0.0, abs=1e-12)
    assert lr_multiplier(35, 10, 110) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.25)))


def test_one_training_step_reduces_the_loss_on_a_fixed_batch(tiny_params, data):
    model = model_for(tiny_params, data)
    model.train()
    batch = small_batch(data)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=5e-3)
    torch.manual_seed(1)
    model.eval()  # no dropout: the same function before and after the step
    before = model.loss(batch)
    before.backward()
    optimizer.step()
    assert model.loss(batch).item() < before.item()


def test_nan_loss_batch_is_skipped_and_counted(tiny_params, data, monkeypatch):
    model = model_for(tiny_params, data)
    module = DyGEncModule(model, tiny_params.train)
    monkeypatch.setattr(module, "log", lambda *a, **k: None)
    monkeypatch.setattr(model, "loss", lambda batch: torch.tensor(float("nan")))
    loss = module.training_step(small_batch(data), 0)
    assert module.skipped_batches == 1
    assert loss.item() == 0.0 and loss.requires_grad


def test_a_sequence_longer_than_the_cap_is_refused_at_load_time(prepared):
    dm = DyGEncDataModule(prepared["shards"], prepared["embeddings"], batch_size=4, max_graphs=2)
    with pytest.raises(DataError, match=r"question \S+ has \d+ graphs, more than model.max_graphs=2"):
        dm.batches(dm.questions("train", 4))


def test_checkpoint_round_trip_and_mismatch_names_both_sides(tiny_params, data, tmp_path):
    model = model_for(tiny_params, data).eval()
    batch = small_batch(data, 2)
    info = {"feature_dim": data.feature_dim, "question_dim": data.table.dim, "text_encoder": "x", "lap_pe_k": 4}
    save_model(tmp_path / "model", model, info)
    loaded, config = load_model(tmp_path / "model", tiny_params.model)
    assert torch.allclose(model.graph_path(batch)[0], loaded.graph_path(batch)[0], atol=1e-6)
    assert torch.allclose(model.loss(batch), loaded.loss(batch), atol=1e-5)
    other_k = dataclasses.replace(tiny_params.model, num_query_tokens=4)
    with pytest.raises(ParamsError, match=r"trained with model.num_query_tokens=2, but the params ask for model.num_query_tokens=4"):
        load_model(tmp_path / "model", other_k)
    other_llm = dataclasses.replace(tiny_params.model, llm="meta-llama/Llama-3.2-3B")
    with pytest.raises(ParamsError, match=r"model.llm='.*tiny-llm.*'.*model.llm='meta-llama/Llama-3.2-3B'"):
        load_model(tmp_path / "model", other_llm)


def test_variants_build_the_intended_modules(tiny_params, data):
    full_text = model_for(tiny_params, data, variant="full_text", temporal_encoding="none", sequence_encoder=False,
                          qformer=dataclasses.replace(tiny_params.model.qformer, question_aware=False))  # fmt: skip
    assert full_text.graph_path is None and full_text.projector is None
    batch = small_batch(data, 2)
    prompt = full_text.encode_prompts(batch, None, with_answers=False)[0]
    text = full_text.tokenizer.decode(prompt.input_ids)
    assert "Start of graph" in text and "<graph>" not in text
    no_se = model_for(tiny_params, data, sequence_encoder=False,
                      qformer=dataclasses.replace(tiny_params.model.qformer, question_aware=False))  # fmt: skip
    assert no_se.graph_path.sequence_encoder is None
    tokens, padding = no_se.graph_path(batch)
    assert tokens.shape[1] == int(batch.seq_lens.max())  # all m graph tokens go to the LLM
    dygenc = model_for(tiny_params, data)
    prompt = dygenc.encode_prompts(batch, [2, 2], with_answers=False)[0]
    assert len(prompt.soft_slots) == 2 and "<graph>" in dygenc.tokenizer.decode(prompt.input_ids)


def test_learning_switches_build_their_modules_and_off_is_the_paper(tiny_params, data):
    from torch_geometric.nn import AttentionalAggregation

    qformer = tiny_params.model.qformer
    gnn = tiny_params.model.gnn
    paper = model_for(tiny_params, data, projector="mlp",
                      gnn=dataclasses.replace(gnn, pooling="mean"),
                      qformer=dataclasses.replace(qformer, question_aware=False))  # fmt: skip
    path = paper.graph_path
    assert path.encoder.pool is None
    assert path.sequence_encoder.question_proj is None and paper.projector.kind == "mlp"
    switched = model_for(tiny_params, data, projector="aligned",
                         gnn=dataclasses.replace(gnn, pooling="attention"),
                         qformer=dataclasses.replace(qformer, question_aware=True))  # fmt: skip
    path = switched.graph_path
    assert isinstance(path.encoder.pool, AttentionalAggregation)
    assert path.sequence_encoder.question_proj.in_features == data.table.dim
    assert switched.projector.kind == "aligned" and switched.projector.inner.out_features == data.table.dim


@pytest.mark.slow
def test_packaged_smollm2_runs_a_forward_pass_with_soft_tokens(data):
    from dygenc.params import from_dict

    params = from_dict({"model": {"num_query_tokens": 2}})
    model = model_for(params, data)
    batch = small_batch(data, 2)
    soft, counts = model.soft_tokens(batch)
    assert soft.shape == (2, 2, 576) and counts == [2, 2]
    loss = model.loss(batch)
    assert torch.isfinite(loss) and loss.item() > 0
    answers = model.eval().generate(batch, max_new_tokens=4)
    assert len(answers) == 2 and all(isinstance(a, str) for a in answers)
