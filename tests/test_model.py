import dataclasses
import math

import pytest
import torch
from conftest import TINY_MODEL, SampleData, project_params, save_tiny_llm

from dygenc.data.batch import GraphBatch, slot_labels
from dygenc.data.graphs import episode_labels
from dygenc.data.prompts import AnswerDrafts, PromptBuilder
from dygenc.errors import DataError, ParamsError
from dygenc.grounding import attention_shares
from dygenc.model.checkpoint import assert_same_architecture, build_model, load_model, save_model
from dygenc.model.graph_encoder import PRIZE_GAIN, GraphTransformer, QuestionPooling
from dygenc.model.projector import Projector
from dygenc.model.qformer import OFFSET_GAIN, QFormer
from dygenc.model.temporal import ANCHOR_GAIN, AnchorTime, RotaryTimeEncoding, build_temporal_encoding
from dygenc.training import DyGEncModule, lr_multiplier


@pytest.fixture
def data(prepared):
    return SampleData(prepared)


def model_for(params, data, **overrides):
    """A freshly built DyGEnc for ``params.model`` with ``overrides``, and its prompt builder."""
    cfg = dataclasses.replace(params.model, **overrides)
    torch.manual_seed(0)
    model, tokenizer = build_model(
        cfg, feature_dim=data.feature_dim, question_dim=data.table.dim, attn_implementation="auto"
    )
    return model, PromptBuilder(tokenizer, cfg.system_prompt)


def small_batch(data, model, prompts, n=6, **kwargs):
    return data.batch(data.questions("train", n), model.config, prompts, **kwargs)


def loss_of(model, prompts, params, batch, train_mode: bool = False):
    module = DyGEncModule(model, params.train, prompts)  # puts the model in train mode (LoRA dropout)
    if not train_mode:
        model.eval()
    return module.loss(batch)[0]


def test_component_shapes():
    torch.manual_seed(0)
    x, edge_attr = torch.randn(7, 12), torch.randn(5, 12)
    edge_index = torch.tensor([[0, 0, 1, 4, 5], [1, 2, 2, 3, 6]])
    batch = torch.tensor([0, 0, 0, 1, 1, 2, 2])
    for pooling in ("mean", "attention"):
        gnn = GraphTransformer(
            in_dim=12, edge_dim=12, hidden_dim=16, out_dim=8, layers=3, heads=2, dropout=0.1, pooling=pooling
        )
        assert gnn.eval()(x, edge_index, edge_attr, batch, num_graphs=3).shape == (3, 8)
    tokens, t = torch.randn(2, 5, 8), torch.rand(2, 5)
    for kind in ("none", "rope", "ape", "te"):
        assert build_temporal_encoding(kind, 8, 100.0)(tokens, t).shape == (2, 5, 8)
    qformer = QFormer(dim=8, num_queries=3, layers=2, heads=4, ffn_mult=4, dropout=0.1, question_dim=6).eval()
    out = qformer(tokens, torch.zeros(2, 5, dtype=torch.bool), torch.randn(2, 6), return_attention=True)
    assert out.queries.shape == (2, 3, 8)
    assert len(out.attention) == 2 and out.attention[0].shape == (2, 4, 3, 5)
    assert Projector(in_dim=8, out_dim=20, hidden_dim=20, kind="mlp")(out.queries).shape == (2, 3, 20)


def test_unknown_choices_are_errors_in_the_components_too():
    with pytest.raises(ParamsError, match=r"model.gnn.pooling='max' is not valid; choose one of: mean, attention"):
        GraphTransformer(in_dim=4, edge_dim=4, hidden_dim=4, out_dim=4, layers=1, heads=1, dropout=0.0, pooling="max")
    with pytest.raises(ParamsError, match=r"model.projector='linear' is not valid; choose one of: mlp, aligned"):
        Projector(in_dim=4, out_dim=4, hidden_dim=4, kind="linear")
    with pytest.raises(ParamsError, match=r"model.temporal_encoding='sin' is not valid; choose one of: none, rope"):
        build_temporal_encoding("sin", 4, 100.0)


def test_reset_parameters_resets_every_learned_module(tiny_params, data):
    model, _ = model_for(tiny_params, data)
    graph_params = {n: p for n, p in model.named_parameters() if n.startswith(("graph_path.", "projector."))}
    before = {n: p.detach().clone() for n, p in graph_params.items()}
    with torch.no_grad():
        for p in graph_params.values():
            p.add_(1.0)
    model.reset_parameters()
    # every parameter was initialized again: none kept the +1 shift
    for name, p in graph_params.items():
        assert not torch.allclose(p, before[name] + 1.0), name


def test_padding_frames_change_nothing():
    torch.manual_seed(0)
    qformer = QFormer(dim=8, num_queries=2, layers=2, heads=2, ffn_mult=4, dropout=0.1).eval()
    tokens = torch.randn(1, 3, 8)
    padded = torch.cat([tokens, 100 * torch.randn(1, 4, 8)], dim=1)
    mask = torch.tensor([[False] * 3 + [True] * 4])
    alone = qformer(tokens, torch.zeros(1, 3, dtype=torch.bool)).queries
    assert torch.allclose(alone, qformer(padded, mask).queries, atol=1e-5)


def test_the_question_prize_steers_pooling_and_rides_in_the_token():
    torch.manual_seed(0)
    h, question = torch.randn(5, 8), torch.randn(5, 6)
    index = torch.tensor([0, 0, 0, 1, 1])  # two frames: three nodes, then two
    prize = torch.tensor([0.1, 0.6, 0.2, 0.3, 0.3])
    plain, prized = QuestionPooling(8, 6), QuestionPooling(8, 6, prize=True)
    prized.load_state_dict(plain.state_dict(), strict=False)
    assert not any("prize" in name for name in plain.state_dict())
    # the gain starts at zero: the gate's weights are the plain pooling's
    assert torch.allclose(prized.weights(h, question, index, 2, prize), plain.weights(h, question, index, 2))
    with torch.no_grad():
        prized.prize_gate.fill_(1.0)
    weights = prized.weights(h, question, index, 2, prize).squeeze(-1)
    expected = plain.weights(h, question, index, 2).squeeze(-1) * torch.exp(PRIZE_GAIN * prize)
    expected = expected / torch.zeros(2).index_add(0, index, expected)[index]
    assert torch.allclose(weights, expected, atol=1e-5) and weights[1] > 0.99  # the named node's frame share
    # the token is the plain pooled state plus the pooled prize along the learned direction
    tokens = prized(h, question, index, 2, prize)
    pooled_prize = torch.zeros(2).index_add(0, index, weights * prize)
    states = torch.zeros(2, 8).index_add(0, index, weights[:, None] * h)
    assert torch.allclose(tokens, states + pooled_prize[:, None] * prized.prize_token, atol=1e-5)


def anchor_batch(has_anchor: bool) -> GraphBatch:
    """One question over four frames (person -> object), the third frame's edge the anchor's match."""
    basis = torch.eye(4)
    person, cup, holding, looking = basis
    x = torch.stack([person, cup] * 4)  # [8, 4]: each frame a person and a cup
    edge_attr = torch.stack([looking, looking, holding, looking])  # [4, 4]: one edge per frame
    anchor = (holding + cup) / 2  # "they held the cup"
    return GraphBatch(
        x=x,
        edge_index=torch.tensor([[0, 2, 4, 6], [1, 3, 5, 7]]),
        edge_attr=edge_attr,
        node_graph=torch.tensor([0, 0, 1, 1, 2, 2, 3, 3]),
        sequence=torch.tensor([[0, 1, 2, 3, -1]]),
        t_norm=torch.tensor([[0.0, 0.3, 0.6, 1.0, 0.0]]),
        slot_nodes=torch.arange(8),
        slot_index=torch.tensor([0, 0, 1, 1, 2, 2, 3, 3]),
        num_graphs=4,
        head_emb=basis[:1],
        anchor_emb=anchor[None] if has_anchor else torch.zeros(1, 4),
        has_anchor=torch.tensor([has_anchor]),
    )


def test_the_anchor_time_places_each_frame_relative_to_the_anchor_event():
    torch.manual_seed(0)
    anchor_time = AnchorTime(6)
    graphs, padding = anchor_batch(True), torch.tensor([[False] * 4 + [True]])
    scores = AnchorTime.scores(graphs)
    # cos(edge, anchor) + cos(cup, anchor): the holding frame scores highest
    match, other = 2 * 2**-0.5, 2**-0.5
    assert torch.allclose(scores[0, :4], torch.tensor([other, other, match, other]))
    place = anchor_time(graphs, padding)[0]  # [5, 6]
    after, on, before = anchor_time.directions
    sharp = torch.softmax(ANCHOR_GAIN * scores[0, :4], dim=0)[2]
    assert sharp > 0.99
    # frames 0 and 1 precede the anchor, frame 2 holds it, frame 3 follows it; padding gains nothing
    for frame, direction in ((0, after), (1, after), (2, on), (3, before)):
        assert torch.allclose(place[frame], direction, atol=0.02)
    assert torch.equal(place[4], torch.zeros(6))
    assert torch.equal(anchor_time(anchor_batch(False), padding), torch.zeros(1, 5, 6))


def test_with_durations_the_anchor_time_also_says_how_long_the_anchor_lasts():
    torch.manual_seed(0)
    anchor_time = AnchorTime(6, durations=True)
    graphs, padding = anchor_batch(True), torch.tensor([[False] * 4 + [True]])
    runs = torch.tensor([[0.0, 0.0, 0.2], [0.0, 0.0, 0.2], [1.5, 0.0, 0.4], [0.0, 0.0, 0.4]])  # the action's run first
    graphs = dataclasses.replace(graphs, edge_attr=torch.cat([graphs.edge_attr, runs], dim=1))
    assert float(anchor_time.anchor_run(graphs, anchor_time.locate(graphs, padding))) == pytest.approx(1.5, abs=0.02)
    place = anchor_time(graphs, padding)[0]
    after, on, before, lasting = anchor_time.directions
    # every frame learns the anchor's length, beside where it lies
    for frame, direction in ((0, after), (1, after), (2, on), (3, before)):
        assert torch.allclose(place[frame], direction + 1.5 * lasting, atol=0.05)
    assert torch.equal(place[4], torch.zeros(6))
    graphs = dataclasses.replace(graphs, anchor_emb=torch.zeros(1, 4), has_anchor=torch.tensor([False]))
    assert torch.equal(anchor_time(graphs, padding), torch.zeros(1, 5, 6))


def test_a_null_key_lets_a_query_attend_to_no_frame():
    torch.manual_seed(0)
    kwargs = dict(dim=8, num_queries=1, layers=1, heads=2, ffn_mult=4, dropout=0.0)
    padding = torch.zeros(1, 4, dtype=torch.bool)
    plain, null = QFormer(**kwargs).eval(), QFormer(**kwargs, null_key=True).eval()
    tokens = torch.randn(1, 4, 8)
    assert torch.allclose(plain(tokens, padding, return_attention=True).attention[0].sum(-1), torch.ones(1, 2, 1))
    weights = null(tokens, padding, return_attention=True).attention[0]
    assert weights.shape == (1, 2, 1, 4) and (weights.sum(-1) < 1).all()  # the null key holds the rest

    # a null key in the query's own direction takes all the attention: the output reads no frame
    attention, seen = null.layers[0].cross_attn, []
    hook = attention.register_forward_pre_hook(lambda module, args: seen.append(args[0][0, 0]))
    null(tokens, padding)
    hook.remove()
    with torch.no_grad():
        projected = torch.nn.functional.linear(seen[0], attention.in_proj_weight[:8], attention.in_proj_bias[:8])
        attention.bias_k.copy_(100.0 * projected)
    assert null(tokens, padding, return_attention=True).attention[0].sum() < 1e-3
    assert torch.allclose(null(tokens, padding).queries, null(torch.randn(1, 4, 8), padding).queries, atol=1e-4)


def test_frame_offsets_attend_relative_to_what_the_layer_before_found():
    torch.manual_seed(0)
    kwargs = dict(dim=8, num_queries=1, layers=2, heads=2, ffn_mult=4, dropout=0.0, question_dim=6)
    tokens, question = torch.randn(2, 6, 8), torch.randn(2, 6)
    padding = torch.tensor([[False] * 6, [False] * 4 + [True] * 2])
    plain = QFormer(**kwargs).eval()
    offsets = QFormer(**kwargs, frame_offsets=2).eval()
    offsets.load_state_dict(plain.state_dict(), strict=False)
    # zero offset weights at the start: exactly the paper's Q-Former
    assert torch.allclose(
        plain(tokens, padding, question).queries, offsets(tokens, padding, question).queries, atol=1e-6
    )

    # a weight on offset +1 only: layer 2 leans on the frame right after each frame layer 1 attended
    with torch.no_grad():
        offsets.offset_proj.bias.view(2, 5).copy_(torch.tensor([0.0, 0.0, 0.0, 3.0, 0.0]))
    out = offsets(tokens, padding, question, return_attention=True)
    first, second = out.attention
    logits_gain = torch.log(second) - torch.log(plain(tokens, padding, question, return_attention=True).attention[1])
    shifted = torch.nn.functional.pad(first, (1, 0))[..., :6]  # attention of frame j - 1
    centred = logits_gain - logits_gain[..., :1]  # softmax logits are known up to a constant per row
    expected = OFFSET_GAIN * 3.0 * (shifted - shifted[..., :1])
    assert torch.allclose(centred[0], expected[0], atol=1e-4)
    assert torch.allclose(centred[1, ..., :4], expected[1, ..., :4], atol=1e-4)
    assert (second[1, ..., 4:] == 0).all()  # padding stays unattended
    with pytest.raises(ValueError, match="question_dim"):
        QFormer(**{**kwargs, "question_dim": None}, frame_offsets=1)


def test_graph_path_output_of_a_question_does_not_depend_on_its_batch(tiny_params, data):
    model, _ = model_for(tiny_params, data)
    model.eval()
    samples = data.questions("train", 6)
    longest = max(range(6), key=lambda i: len(samples[i].frames))
    shortest = min(range(6), key=lambda i: len(samples[i].frames))

    def path(batch_samples):
        batch = data.batch(batch_samples, model.config)
        return model.graph_path(batch.graphs, batch.question_emb).tokens

    alone = path([samples[shortest]])[:1]
    together = path([samples[shortest], samples[longest]])[:1]
    assert torch.allclose(alone, together, atol=1e-5)


def test_node_attention_shares_each_questions_attention_among_its_nodes_in_slot_order(tiny_params, data):
    """The pointer grounding reads: one weight per (question, frame, node) row of the collated batch,
    summing per question to the share of the last Q-Former layer's attention on frames (1 less the
    null key's), and the rows are the labels :func:`slot_labels` names."""
    model, _ = model_for(tiny_params, data)
    model.eval()
    samples = data.questions("train", 6)
    batch = data.batch(samples, model.config)
    weights = model.graph_path.node_attention(batch.graphs, batch.question_emb)
    rows = slot_labels(samples)
    assert weights.shape == batch.graphs.slot_nodes.shape == (len(rows),)
    question = torch.tensor([q for q, _ in rows])
    on_frames = model.graph_path(batch.graphs, batch.question_emb, return_attention=True).attention[-1]
    on_frames = on_frames.float().mean(dim=(1, 2)).sum(-1)  # [B]
    assert model.config.qformer.null_key and (on_frames < 1).all()
    assert torch.allclose(torch.zeros(6).index_add_(0, question, weights), on_frames, atol=1e-5)
    features = batch.graphs.x[batch.graphs.slot_nodes, : data.table.dim]
    assert torch.equal(features, data.table.vectors[data.table.rows([label for _, label in rows])].float())
    shares = attention_shares(weights.numpy(), samples)
    assert [set(s.frames) for s in shares] == [set(episode_labels(q.frames)) for q in samples]  # the person left out
    assert all(0 < sum(s.share(label) for label in s.frames) <= 1 + 1e-5 for s in shares)
    for s, q in zip(shares, samples):  # frame by frame: a label's share sits in the frames that hold it
        assert all(label in q.frames[k].graph.nodes for label, by_frame in s.frames.items() for k in by_frame)
    mean_pooled, _ = model_for(tiny_params, data, gnn=dataclasses.replace(tiny_params.model.gnn, pooling="mean"))
    assert not mean_pooled.graph_path.points_at_nodes


def test_each_distinct_graph_of_a_batch_is_encoded_once(tiny_params, data):
    model, _ = model_for(tiny_params, data)
    samples = data.questions("train", 12)
    batch = data.batch(samples, model.config)
    per_question = sum(len(s.frames) for s in samples)
    distinct = len({(s.episode_id, f.frame_id) for s in samples for f in s.frames})
    assert batch.graphs.num_graphs == distinct < per_question  # questions of an episode share key frames
    assert int((batch.graphs.sequence >= 0).sum()) == per_question


def test_rope_depends_on_relative_time_only():
    rope = RotaryTimeEncoding(16, 100.0)
    x, y = torch.randn(1, 1, 16), torch.randn(1, 1, 16)

    def score(t1, t2):
        return (rope(x, torch.tensor([[t1]])) * rope(y, torch.tensor([[t2]]))).sum().item()

    assert score(0.1, 0.4) == pytest.approx(score(0.5, 0.8), rel=1e-4, abs=1e-4)
    assert score(0.1, 0.4) != pytest.approx(score(0.1, 0.9), abs=1e-3)


def test_reordering_frames_changes_the_sequence_encoding(tiny_params, data):
    model, _ = model_for(tiny_params, data)
    model.eval()
    batch = data.batch(data.questions("train", 1), model.config)
    graphs = batch.graphs
    reordered = dataclasses.replace(graphs, t_norm=graphs.t_norm.flip(1))
    assert not torch.allclose(
        model.graph_path(graphs, batch.question_emb).tokens,
        model.graph_path(reordered, batch.question_emb).tokens,
        atol=1e-4,
    )


@pytest.mark.parametrize("temporal", ["te", "rope"])
def test_only_graph_modules_lora_and_graph_tokens_receive_gradients(tiny_params, data, temporal):
    model, prompts = model_for(tiny_params, data, temporal_encoding=temporal)
    loss_of(model, prompts, tiny_params, small_batch(data, model, prompts)).backward()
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


@pytest.mark.parametrize("share_prefix", [True, False])
def test_packed_rows_give_the_logits_and_gradients_of_padded_rows(tiny_params, data, share_prefix):
    model, prompts = model_for(tiny_params, data)
    samples = data.questions("train", 6)
    padded = data.batch(samples, model.config, prompts, layouts=("answer",)).answer_tokens
    batch = data.batch(samples, model.config, prompts, layouts=("answer",), pack_answers=True)
    packed = batch.answer_tokens
    assert packed.input_ids.shape[0] < padded.input_ids.shape[0] == packed.rows  # several prompts a row
    assert packed.targets.tolist() == padded.targets.tolist()
    model.eval()
    torch.manual_seed(0)
    for name, p in model.llm.named_parameters():
        if "lora_B" in name:
            p.data.normal_(0, 0.02)
    outputs = []
    for tokens in (padded, packed):
        model.zero_grad()
        logits = model(batch, tokens, share_prefix=share_prefix)
        torch.nn.functional.cross_entropy(logits, tokens.targets).backward()
        outputs.append(
            (logits.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
        )
    (want, want_grads), (got, got_grads) = outputs
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
    assert want_grads.keys() == got_grads.keys() and any(n.startswith("graph_path.") for n in want_grads)
    for name, grad in want_grads.items():
        torch.testing.assert_close(got_grads[name], grad, atol=1e-5, rtol=1e-4, msg=name)


def test_the_rows_shared_prefix_run_once_gives_the_logits_and_gradients_of_whole_rows(tiny_params, data):
    model, prompts = model_for(tiny_params, data)
    batch = small_batch(data, model, prompts)
    assert batch.answer_tokens.shared_prefix > 0
    model.eval()  # no dropout: the same function on both paths
    torch.manual_seed(0)
    for name, p in model.llm.named_parameters():  # a LoRA that changes the keys and values of the prefix too
        if "lora_B" in name:
            p.data.normal_(0, 0.02)
    outputs = []
    for share in (False, True):
        model.zero_grad()
        logits = model(batch, batch.answer_tokens, share_prefix=share)
        torch.nn.functional.cross_entropy(logits, batch.answer_tokens.targets).backward()
        outputs.append(
            (logits.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
        )
    (whole, whole_grads), (shared, shared_grads) = outputs
    torch.testing.assert_close(shared, whole, atol=1e-5, rtol=1e-4)
    assert whole_grads.keys() == shared_grads.keys() and any("lora_" in n for n in whole_grads)
    for name, grad in whole_grads.items():
        torch.testing.assert_close(shared_grads[name], grad, atol=1e-5, rtol=1e-4, msg=name)


def test_warmup_then_half_cosine_schedule():
    assert lr_multiplier(0, 10, 110) == pytest.approx(0.1)
    assert lr_multiplier(9, 10, 110) == pytest.approx(1.0)
    assert lr_multiplier(10, 10, 110) == pytest.approx(1.0)
    assert lr_multiplier(60, 10, 110) == pytest.approx(0.5)
    assert lr_multiplier(110, 10, 110) == pytest.approx(0.0, abs=1e-12)
    assert lr_multiplier(35, 10, 110) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.25)))


def test_one_training_step_reduces_the_loss_on_a_fixed_batch(tiny_params, data):
    model, prompts = model_for(tiny_params, data)
    batch = small_batch(data, model, prompts)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=5e-3)
    torch.manual_seed(1)
    module = DyGEncModule(model, tiny_params.train, prompts)
    model.eval()  # no dropout: the same function before and after the step
    before = module.loss(batch)[0]
    before.backward()
    optimizer.step()
    assert module.loss(batch)[0].item() < before.item()


def test_nan_loss_batch_is_skipped_and_counted(tiny_params, data, monkeypatch):
    model, prompts = model_for(tiny_params, data)
    module = DyGEncModule(model, tiny_params.train, prompts)
    monkeypatch.setattr(module, "log", lambda *a, **k: None)
    monkeypatch.setattr(module, "loss", lambda batch: (torch.tensor(float("nan")), 1))
    loss = module.training_step(small_batch(data, model, prompts), 0)
    assert module.skipped_batches == 1
    assert loss.item() == 0.0 and loss.requires_grad


def test_a_sequence_longer_than_the_cap_is_refused_at_load_time(tiny_params, data):
    with pytest.raises(DataError, match=r"question \S+ has \d+ graphs, more than runtime.max_graphs=2"):
        data.batch(data.questions("train", 4), tiny_params.model, max_graphs=2)


def model_info(data) -> dict:
    """What the train stage records beside a saved model, for the sample's data."""
    from dygenc.data.shards import training_vocabulary

    return {
        "feature_dim": data.feature_dim,
        "question_dim": data.table.dim,
        "text_encoder": "x",
        "text_encoder_dtype": "float64",
        "lap_pe_k": 4,
        **training_vocabulary(data.shards),
    }


def test_a_model_saved_before_a_setting_existed_loads_without_it(tiny_params, data, tmp_path):
    import json

    model, _ = model_for(tiny_params, data)
    save_model(tmp_path / "model", model, model_info(data))
    config = tmp_path / "model" / "config.json"
    saved = json.loads(config.read_text())
    assert saved["model"].pop("edge_durations") is False
    config.write_text(json.dumps(saved))
    loaded, _, _ = load_model(tmp_path / "model", "eager")
    assert loaded.config.edge_durations is False


def test_a_model_of_another_format_is_refused_naming_both_versions(tiny_params, data, tmp_path):
    import json

    from dygenc.errors import DataError
    from dygenc.model.checkpoint import FORMAT_VERSION, read_config

    model, _ = model_for(tiny_params, data)
    save_model(tmp_path / "model", model, model_info(data))
    assert read_config(tmp_path / "model")["format_version"] == FORMAT_VERSION
    config = tmp_path / "model" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "format_version": FORMAT_VERSION - 1}))
    with pytest.raises(
        DataError, match=f"a model of format {FORMAT_VERSION - 1}; this dygenc reads format {FORMAT_VERSION}"
    ):
        load_model(tmp_path / "model", "eager")


def test_checkpoint_round_trip_and_mismatch_names_both_sides(tiny_params, data, tmp_path):
    model, prompts = model_for(tiny_params, data)
    model.eval()
    batch = small_batch(data, model, prompts, n=2)
    save_model(tmp_path / "model", model, model_info(data))
    loaded, _, config = load_model(tmp_path / "model", "auto")
    assert config["text_encoder"] == "x"
    assert torch.allclose(model.soft_tokens(batch), loaded.soft_tokens(batch), atol=1e-6)
    loss = loss_of(model, prompts, tiny_params, batch)
    assert torch.allclose(loss, loss_of(loaded, prompts, tiny_params, batch), atol=1e-5)
    # weights of one architecture are refused for another, naming both sides
    trained = dataclasses.asdict(loaded.config)
    other_k = dataclasses.asdict(dataclasses.replace(tiny_params.model, num_query_tokens=4))
    with pytest.raises(
        ParamsError, match=r"trained with model.num_query_tokens=2, but the params ask for model.num_query_tokens=4"
    ):
        assert_same_architecture(trained, other_k, str(tmp_path / "model"))
    other_llm = dataclasses.asdict(dataclasses.replace(tiny_params.model, llm="meta-llama/Llama-3.2-3B"))
    with pytest.raises(ParamsError, match=r"model.llm='.*tiny-llm.*'.*model.llm='meta-llama/Llama-3.2-3B'"):
        assert_same_architecture(trained, other_llm, str(tmp_path / "model"))
    with pytest.raises(ParamsError, match=r"does not fit this model: missing \['graph_path"):
        loaded.load_trained_state({}, "an empty file")


def test_variants_build_the_intended_modules(tiny_params, data):
    no_graph = {
        "temporal_encoding": "none",
        "sequence_encoder": False,
        "qformer": dataclasses.replace(tiny_params.model.qformer, question_aware=False),
    }
    full_text, prompts = model_for(tiny_params, data, variant="full_text", **no_graph)
    assert full_text.graph_path is None and full_text.projector is None
    batch = small_batch(data, full_text, prompts, n=2)
    text = prompts.tokenizer.decode(batch.prompt_tokens.input_ids[0])
    assert "Start of graph" in text and "<graph>" not in text and batch.graphs is None
    no_se, prompts = model_for(tiny_params, data, **{**no_graph, "temporal_encoding": "rope"})
    assert no_se.graph_path.sequence_encoder is None
    batch = small_batch(data, no_se, prompts, n=2)
    out = no_se.graph_path(batch.graphs, batch.question_emb)
    assert out.tokens.shape[1] == batch.graphs.sequence.shape[1]  # all m graph tokens go to the LLM
    dygenc, prompts = model_for(tiny_params, data)
    batch = small_batch(data, dygenc, prompts, n=2)
    assert batch.prompt_tokens.soft_src.numel() == 2 * 2  # k = 2 slots a question
    assert "<graph>" in prompts.tokenizer.decode(batch.prompt_tokens.input_ids[0])


def test_learning_switches_build_their_modules_and_off_is_the_paper(tiny_params, data):
    from torch_geometric.nn import AttentionalAggregation

    qformer = tiny_params.model.qformer
    gnn = tiny_params.model.gnn
    paper, _ = model_for(
        tiny_params,
        data,
        projector="mlp",
        gnn=dataclasses.replace(gnn, pooling="mean"),
        qformer=dataclasses.replace(qformer, question_aware=False, frame_offsets=0),
    )
    path = paper.graph_path
    assert path.encoder.pool is None and path.sequence_encoder.offset_proj is None
    asking = dataclasses.replace(gnn, pooling="question")
    per_question, prompts = model_for(tiny_params, data, gnn=asking)
    batch = small_batch(data, per_question, prompts, n=4)
    per_question.eval()
    tokens = per_question.graph_path(batch.graphs, batch.question_emb).tokens
    other = per_question.graph_path(batch.graphs, batch.question_emb.flip(0)).tokens
    assert not torch.allclose(tokens, other, atol=1e-5)  # the same frames pooled for another question
    assert path.sequence_encoder.question_proj is None and paper.projector.kind == "mlp"
    switched, _ = model_for(
        tiny_params,
        data,
        projector="aligned",
        gnn=dataclasses.replace(gnn, pooling="attention"),
        qformer=dataclasses.replace(qformer, question_aware=True, frame_offsets=2),
    )
    path = switched.graph_path
    assert isinstance(path.encoder.pool, AttentionalAggregation)
    # one weight per later layer, head and offset -2..2, read off the question
    assert path.sequence_encoder.offset_proj.out_features == (qformer.layers - 1) * qformer.heads * 5
    assert path.sequence_encoder.question_proj.in_features == data.table.dim
    assert switched.projector.kind == "aligned" and switched.projector.inner.out_features == data.table.dim


def test_init_from_alignment_loads_the_graph_path_and_starts_the_projector_at_the_head(tiny_params, data):
    from dygenc.model.dygenc import GraphPath
    from dygenc.training import GraphAlignmentModule

    aligned = dataclasses.replace(tiny_params.model, projector="aligned")
    torch.manual_seed(3)
    stage1 = GraphAlignmentModule(
        GraphPath(aligned, feature_dim=data.feature_dim, question_dim=data.table.dim),
        graph_dim=aligned.graph_dim,
        text_dim=data.table.dim,
        params=tiny_params.align,
    )
    weights = stage1.weights()
    assert set(weights) == {k for k in weights if k.startswith(("graph_path.", "head."))}
    model, prompts = model_for(tiny_params, data, projector="aligned")
    texts = ["person", "cup/glass/bottle", "table"]
    model.init_from_alignment(weights, data.table.vectors[data.table.rows(texts)], [prompts.plain(t) for t in texts])
    for key, value in weights.items():
        if key.startswith("graph_path."):
            assert torch.equal(model.state_dict()[key], value), key
    assert torch.equal(model.projector.inner.weight, weights["head.weight"])
    with pytest.raises(ParamsError, match="the stage-1 weights lack"):
        model.init_from_alignment({"head.weight": weights["head.weight"]}, data.table.vectors[:1], [[1]])


@pytest.mark.slow
def test_packaged_smollm2_runs_a_forward_pass_with_soft_tokens(data):
    params = project_params(**{"model.num_query_tokens": 2})
    model, prompts = model_for(params, data)
    batch = small_batch(data, model, prompts, n=2)
    soft = model.soft_tokens(batch)
    assert soft.shape == (2, 2, 576) and batch.prompt_tokens.soft_src.numel() == 4
    loss = loss_of(model, prompts, params, batch)
    assert torch.isfinite(loss) and loss.item() > 0
    model.eval()
    answers = prompts.decode(model.generate(batch, 4, prompts.stop_ids, prompts.pad_id))
    assert len(answers) == 2 and all(isinstance(a, str) for a in answers)


def _trained_looking(model) -> None:
    """Moves the adapter and the graph-token rows off their zero start, as training does."""
    torch.manual_seed(1)
    with torch.no_grad():
        for name, p in model.llm.named_parameters():
            if "lora_B" in name or "trainable_tokens_delta" in name:
                p.normal_(0.0, 0.05)


@pytest.mark.parametrize(
    "llm", ["tiny", pytest.param("packaged", marks=pytest.mark.slow)], ids=["tiny-llm", "packaged-smollm2"]
)
def test_merged_greedy_loop_answers_token_for_token_as_generate(data, tmp_path, llm):
    if llm == "tiny":  # wide initial weights: varied tokens instead of one repeated token
        params = project_params(**TINY_MODEL, **{"model.llm": str(save_tiny_llm(tmp_path / "llm", 0.5))})
    else:
        params = project_params(**{"model.num_query_tokens": 2})
    model, prompts = model_for(params, data)
    _trained_looking(model)
    save_model(tmp_path / "model", model, model_info(data))
    reference, _, _ = load_model(tmp_path / "model", "eager", merge_lora=False)
    batch = small_batch(data, reference, prompts, n=6)  # prompts of several lengths: left padding
    assert not batch.prompt_tokens.attention_mask.all()
    first = reference.generate(batch, 8, prompts.stop_ids, prompts.pad_id, loop=False)
    # stop tokens that rows meet at different steps, so some rows finish while others go on
    stops = sorted({int(first[0, 2]), int(first[1, 0]), *prompts.stop_ids})
    want = reference.generate(batch, 8, stops, prompts.pad_id, loop=False)
    assert (want == prompts.pad_id).any() and want.shape[1] > 1
    single = small_batch(data, reference, prompts, n=1)  # batch 1: no padding, no mask
    want_single = reference.generate(single, 8, stops, prompts.pad_id, loop=False)
    assert torch.equal(reference.generate(batch, 8, stops, prompts.pad_id), want)  # the loop over the adapter
    # drafted decoding gives the same tokens: a row's own answer (accepted whole), a draft that agrees
    # for one token and then diverges (rejected midway: its cache entries masked out), no draft at all,
    # and a phrase (each answer's first token) followed by every label
    answers = [row[: next((i for i, t in enumerate(row) if t in stops), len(row) - 1) + 1] for row in want.tolist()]
    diverging = [a[:2] + [(a[2] + 1) if len(a) > 2 else 0] + a[3:] for a in answers]
    labels = [a[1:] for a in answers] + [d[1:] for d in diverging]
    drafted = [[AnswerDrafts([a], [a]) for a in answers], [AnswerDrafts([d], [d]) for d in diverging]]
    drafted.append([AnswerDrafts([d, a], [d, a]) for d, a in zip(diverging, answers)])
    drafted.append([AnswerDrafts([], labels, [a[:1]], [a[:1]]) for a in answers])
    own = want_single[0].tolist()
    own = own[: next((i for i, t in enumerate(own) if t in stops), len(own) - 1) + 1]
    for attention in ("eager", "sdpa"):
        fast, _, _ = load_model(tmp_path / "model", attention, merge_lora=True)
        assert not any("lora" in name for name, _ in fast.named_parameters())
        assert torch.equal(fast.generate(batch, 8, stops, prompts.pad_id), want), attention
        assert torch.equal(fast.generate(single, 8, stops, prompts.pad_id), want_single), attention
        for drafts in drafted:
            result = fast.generate(dataclasses.replace(batch, answer_drafts=drafts), 8, stops, prompts.pad_id)
            assert torch.equal(result, want), attention
        calls = []
        hook = fast._base.get_decoder().register_forward_hook(lambda *args, seen=calls: seen.append(1))
        own_draft = [AnswerDrafts([own], [])]
        result = fast.generate(dataclasses.replace(single, answer_drafts=own_draft), 8, stops, prompts.pad_id)
        hook.remove()
        assert torch.equal(result, want_single), attention
        assert len(calls) == 1, attention  # the prompt's forward verified the whole drafted answer


def test_a_copy_prior_deals_the_llms_label_probability_out_by_the_pointer():
    """Of the probability the LLM gives the tokens that start (or continue) a label, a share goes
    to the labels by their weights; every other token keeps its probability."""
    from dygenc.model.llm import CopyPrior

    end = 19
    labels = [[[5, 6, end], [9, 10, end]]]
    inner = [[[15, 16, end], [9, 11, end]]]
    prior = CopyPrior(labels, inner, [[0.8, 0.2]], 0.5)
    logits = torch.randn(3, 20, generator=torch.Generator().manual_seed(0))
    p = logits.softmax(-1)
    mixed = prior.log_probs(logits, [0, 0, 0], [[], [5], [3]]).exp()
    assert torch.allclose(mixed.sum(-1), torch.ones(3))
    start = p[0, 5] + p[0, 9]  # the answer's first word: the opening forms start
    assert torch.isclose(mixed[0, 5], 0.5 * p[0, 5] + 0.5 * start * 0.8)
    assert torch.isclose(mixed[0, 9], 0.5 * p[0, 9] + 0.5 * start * 0.2)
    others = [t for t in range(20) if t not in (5, 9)]
    assert torch.allclose(mixed[0, others], p[0, others])
    assert torch.allclose(mixed[1], p[1])  # one label being spelled: its next token alone, nothing to deal
    start = p[2, 15] + p[2, 9]  # after another word: the inner forms start
    assert torch.isclose(mixed[2, 15], 0.5 * p[2, 15] + 0.5 * start * 0.8)


def test_a_copy_prior_decodes_the_same_on_both_paths_and_turns_a_label_into_the_pointers(data, tmp_path):
    """The greedy loop (drafts verified under the prior) answers token for token as generate with
    the copy logits processor; where the LLM starts a label, a heavy copy weight makes it start the
    one the pointer weighs most."""
    from dygenc.model.llm import CopyPrior

    params = project_params(**TINY_MODEL, **{"model.llm": str(save_tiny_llm(tmp_path / "llm", 0.5))})
    model, prompts = model_for(params, data)
    _trained_looking(model)
    save_model(tmp_path / "model", model, model_info(data))
    reference, _, _ = load_model(tmp_path / "model", "eager", merge_lora=False)
    batch = small_batch(data, reference, prompts, n=4)
    stops = prompts.stop_ids
    plain = reference.generate(batch, 8, stops, prompts.pad_id, loop=False).tolist()
    # per row two labels: its own answer's first tokens (weighed almost nothing) and another
    # (weighed almost all): the whole copy weight moves what the LLM gives the two starts onto the
    # other label's, which then outweighs every token, however flat the untrained LLM's distribution
    end = prompts.turn_end_ids[:1]
    labels = [[[*row[:2], *end], [row[0] + 1, row[0] + 2, *end]] for row in plain]
    prior = CopyPrior(labels, labels, [[0.001, 0.999]] * len(plain), 1.0)
    want = reference.generate(batch, 8, stops, prompts.pad_id, loop=False, copy=prior)
    assert [row[0] for row in want.tolist()] == [row[0] + 1 for row in plain]
    fast, _, _ = load_model(tmp_path / "model", "eager", merge_lora=True)
    assert torch.equal(fast.generate(batch, 8, stops, prompts.pad_id, copy=prior), want)
    drafted = dataclasses.replace(batch, answer_drafts=[AnswerDrafts(rows, rows) for rows in labels])
    assert torch.equal(fast.generate(drafted, 8, stops, prompts.pad_id, copy=prior), want)


@pytest.mark.parametrize("packed", [True, False], ids=["a row per prompt", "a row per choice"])
@pytest.mark.parametrize("attention", ["eager", "sdpa"])
def test_choice_scores_from_the_prompt_cache_equal_a_forward_of_prompt_and_choice(
    data, tmp_path, attention, packed, monkeypatch
):
    from dygenc.data.prompts import EncodedPrompt
    from dygenc.model import llm

    if not packed:  # as an attention that takes no custom mask (flash attention) scores them
        monkeypatch.setattr(llm, "takes_custom_masks", lambda model: False)

    params = project_params(**TINY_MODEL, **{"model.llm": str(save_tiny_llm(tmp_path / "llm", 0.5))})
    model, prompts = model_for(params, data)
    _trained_looking(model)
    model.llm.set_attn_implementation(attention)
    model.eval()
    samples = [s for s in data.questions("train", 12) if s.question.choices][:5]
    batch = data.batch(samples, model.config, prompts, layouts=("prompt", "choices", "drafts"))
    first = samples[0]  # drafts: the episode's labels and the question's choices, as they would be generated
    for text in [episode_labels(first.frames)[0], first.question.choices[0]]:
        assert prompts.plain(text) + prompts.turn_end_ids[:1] in batch.answer_drafts[0].opening, text
        assert prompts.plain(f" {text}") + prompts.turn_end_ids[:1] in batch.answer_drafts[0].inner, text
    assert not batch.prompt_tokens.attention_mask.all()  # left-padded prompts
    choices = batch.choice_tokens
    assert not choices.attention_mask.all()  # choices of several lengths
    soft = model.soft_tokens(batch)
    cached = model.choice_logprobs(batch, model.prefill(batch, soft))
    # the reference: every choice appended to its own copy of the prompt, one forward pass each
    rows, owners = [], []
    for b, s in enumerate(samples):
        for choice in s.question.choices:
            base = data.batch([s], model.config, prompts, layouts=("prompt",)).prompt_tokens
            ids = base.input_ids[0].tolist()
            rows.append(
                EncodedPrompt(ids, range(base.soft_dst.min(), base.soft_dst.max() + 1), prompts.answer_ids(choice))
            )
            owners.append(b)
    tokens = prompts.layout(rows, owners, model.config.soft_tokens_per_question(1), left_pad=False)
    logp = torch.log_softmax(model(batch, tokens, soft).float(), dim=-1).gather(1, tokens.targets[:, None]).squeeze(1)
    total = torch.zeros(tokens.rows).index_add_(0, tokens.target_row, logp)
    count = torch.zeros(tokens.rows).index_add_(0, tokens.target_row, torch.ones_like(logp))
    torch.testing.assert_close(cached, total / count, rtol=1e-5, atol=1e-5)
    assert cached.shape == (choices.input_ids.shape[0],) and len(set(cached.tolist())) > 1


def _trie(generated, drafts, limit, budget):
    from dygenc.model.llm import draft_tree

    trie = draft_tree(generated, drafts, limit=limit, budget=budget)
    return trie.tokens, trie.parents


def test_draft_tree_merges_the_continuations_of_the_longest_tail_and_every_candidate_start():
    drafts = AnswerDrafts(opening=[[3, 4, 2]], inner=[[5, 6, 7, 2], [1, 5, 9, 2], [5, 6, 8, 2]])
    # after [5]: 6 7 2 | 9 2 | (6) 8 2 (the tail's continuations), then the inner starts 5 6 7 2 | 1 5 9 2 | (5 6) 8 2
    tokens, parents = _trie([5], drafts, limit=8, budget=64)
    assert tokens[:7] == [6, 7, 2, 9, 2, 8, 2] and parents[:7] == [-1, 0, 1, -1, 3, 0, 5]
    assert len(tokens) == 7 + 4 + 4 + 2
    tokens, parents = _trie([1, 5], drafts, limit=8, budget=64)
    assert tokens[:2] == [9, 2] and parents[:2] == [-1, 0]  # a longer tail wins
    assert _trie([0], drafts, limit=1, budget=64) == ([5, 1], [-1, -1])  # no tail: the starts, cut at limit
    assert _trie([], drafts, limit=8, budget=64) == ([3, 4, 2], [-1, 0, 1])  # the answer's first word
    assert _trie([3], drafts, limit=8, budget=2) == ([4, 2], [-1, 0])  # within the opening form too
    assert _trie([5], drafts, limit=8, budget=3) == ([6, 7, 2], [-1, 0, 1])
    assert _trie([5], AnswerDrafts([], []), limit=8, budget=64) == ([], [])


def test_draft_tree_follows_a_phrase_with_every_label():
    # labels 7 and 8 (inner forms 17 2 and 18 2), the phrase 3 4 ("put down"; inner form 13 4)
    drafts = AnswerDrafts([[7, 2], [8, 2]], [[17, 2], [18, 2]], [[3, 4]], [[13, 4]])
    tokens, parents = _trie([3], drafts, limit=8, budget=64)  # "put" -> "down", then a label
    assert tokens[:5] == [4, 17, 2, 18, 2] and parents[:5] == [-1, 0, 1, 0, 3]
    tokens, parents = _trie([3, 4], drafts, limit=8, budget=64)  # the phrase is complete: the labels
    assert tokens[:4] == [17, 2, 18, 2] and parents[:4] == [-1, 0, -1, 2]
    assert _trie([], drafts, limit=8, budget=64) == ([7, 2, 8, 2], [-1, 0, -1, 2])  # an answer's start: labels


def test_draft_tree_acceptance_follows_the_greedy_tokens_down_the_trie():
    from dygenc.model.llm import DraftTrie, _verify

    trie = DraftTrie()
    for parent, token in zip([-1, 0, 1, -1, 3, 0], [6, 7, 2, 9, 2, 8]):
        trie.add(parent, token)
    # the model's greedy token after each node: after 6 it says 8 (the third branch), after 8 it says 3
    greedy = [8, 0, 0, 0, 0, 3]
    assert trie.accept(6, greedy) == ([0, 5], [6, 8, 3])
    assert trie.accept(9, [0, 0, 0, 2, 4, 0]) == ([3, 4], [9, 2, 4])
    assert trie.accept(4, greedy) == ([], [4])  # no branch starts with the greedy token
    # the cache entries of the nodes off the accepted path are masked out (padding beyond them too)
    node_mask = torch.ones(8, dtype=torch.long)
    assert _verify(trie, 6, greedy, node_mask) == (2, [6, 8, 3])
    assert node_mask.tolist() == [1, 0, 0, 0, 0, 1, 0, 0]
