"""Benchmark of one training step: samples/s and peak memory, DyGEnc against the full-text baseline
and against a naive step, and both training stages with and without batches of whole episodes.

The settings run on batches of 32 questions of the embedded sample (SmolLM2-135M + LoRA):

- ``dygenc``: the project's stage-2 step on batches of whole episodes (``train.episode_batches``):
  each distinct graph encoded once for all questions of its episode, k soft tokens, the stage's
  precision (``runtime.precision``: bf16 autocast with the frozen LLM stored in bf16 where the CPU
  has AVX-512 BF16, else float32), eager attention on the CPU, the prompts packed several to a row,
  logits only at answer positions;
- ``dygenc_per_question``: the same step on questions shuffled across episodes (few share a graph);
- ``dygenc_whole_rows``: the same step with every row run whole through the LLM, instead of the
  rows' common prefix (the chat template and the text before the graph) once for all of them;
- ``dygenc_padded_rows``: the same step with each prompt in its own row, padded to the longest;
- ``align`` / ``align_per_question``: the stage-1 step (the graph path alone, InfoNCE) on the same two
  kinds of batches;
- ``full_text``: the stage-2 step for the full-text fine-tuning baseline (graphs textualized in the
  prompt), to show what the soft tokens save; micro-batches of 4 accumulated into the batch of 32;
- ``naive``: DyGEnc's inputs through the textbook step: float32, SDPA attention, padded rows, and the
  LLM's own loss over full-vocabulary logits at every position.

Each setting runs in its own process, so that the peak resident memory (ru_maxrss) is its own.
The figures are printed and written as JSON to ``--out``.

Run from the repository root (it prepares a small sample in a temporary folder unless given one):

    .venv/bin/python benchmarks/bench_train.py [--steps 5] [--full-text-steps 1] [--settings dygenc naive]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from provenance import provenance

SETTINGS = (
    "dygenc",
    "dygenc_per_question",
    "dygenc_whole_rows",
    "dygenc_padded_rows",
    "align",
    "align_per_question",
    "full_text",
    "naive",
)
BATCH = 32


def prepare_sample(root: Path) -> tuple[Path, Path]:
    from dygenc.cli import main

    main(
        [
            "sample",
            str(root / "data"),
            "-S",
            "sample.train_questions=320",
            "-S",
            "sample.val_questions=40",
            "-S",
            "sample.test_questions=40",
            "-S",
            "sample.agqa_train_questions=0",
            "-S",
            "sample.agqa_test_questions=0",
        ]
    )
    star = ["-S", "prepare.dataset=star", "-S", "prepare.also={}"]  # the STAR-format sample alone
    main(["prepare", *star, "--raw", str(root / "data"), "--out", str(root / "shards")])
    main(["embed", "--shards", str(root / "shards"), "--out", str(root / "embeddings")])
    return root / "shards", root / "embeddings"


def worker(setting: str, shards: str, embeddings: str, steps: int) -> dict:
    import itertools

    import torch
    import torch.nn.functional as F

    from dygenc.ablation import GRIDS, variant_params
    from dygenc.data.batch import Collator
    from dygenc.data.datamodule import batches
    from dygenc.data.embeddings import LabelTable
    from dygenc.data.prompts import PromptBuilder, PromptLayouts
    from dygenc.data.shards import QuestionStream, shard_info
    from dygenc.model.checkpoint import build_model
    from dygenc.model.dygenc import GraphPath
    from dygenc.model.llm import takes_custom_masks
    from dygenc.params import load_params
    from dygenc.precision import resolve_precision
    from dygenc.training import GraphAlignmentModule

    params = load_params("params.yaml")
    micro = BATCH
    stage1 = setting.startswith("align")
    if setting == "full_text":  # the components grid's variant, micro-batches included
        params = variant_params(params, GRIDS["components"]["full_text"])
        micro = params.train.micro_batch_size
    cfg = params.model
    table = LabelTable.load(embeddings)
    feature_dim = table.dim + shard_info(shards)["lap_pe_k"]
    torch.manual_seed(0)
    if stage1:
        graph_path = GraphPath(cfg, feature_dim=feature_dim, question_dim=table.dim)
        model = GraphAlignmentModule(graph_path, graph_dim=cfg.graph_dim, text_dim=table.dim, params=params.align)
        collate = Collator(table, cfg, params.runtime.max_graphs)
    else:
        model, tokenizer = build_model(
            cfg,
            feature_dim=feature_dim,
            question_dim=table.dim,
            attn_implementation="sdpa" if setting == "naive" else "auto",
        )
        prompts = PromptBuilder(tokenizer, cfg.system_prompt)
        pack = takes_custom_masks(model.llm) and setting not in ("dygenc_padded_rows", "naive")  # as the stage
        layouts = PromptLayouts(prompts, ["answer"], pack_answers=pack)
        collate = Collator(table, cfg, params.runtime.max_graphs, layouts)
    model.train()
    # the training order: shuffled whole episodes, or questions shuffled across episodes
    by_episode = not setting.endswith("per_question")
    stream = QuestionStream(f"{shards}/train", shuffle=2000, seed=0, by_episode=by_episode)
    samples = list(itertools.islice(stream, BATCH * (steps + 1)))
    groups = [samples[i : i + BATCH] for i in range(0, len(samples), BATCH)]
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def align_loss(batch):
        return F.cross_entropy(model.scores(batch), batch.answer_index, ignore_index=-1)

    def project_loss(batch):
        logits = model(batch, batch.answer_tokens, share_prefix=setting != "dygenc_whole_rows")
        return F.cross_entropy(logits.float(), batch.answer_tokens.targets)

    def naive_loss(batch):
        """The textbook step: the LLM's own loss over full-vocabulary logits at every position."""
        tokens = batch.answer_tokens
        embeds = model.input_embeddings(tokens, model.soft_tokens(batch))
        labels = torch.full_like(tokens.input_ids, -100).flatten()
        labels[tokens.target_pos + 1] = tokens.targets  # the LLM's loss shifts the labels itself
        return model.llm(
            inputs_embeds=embeds, attention_mask=tokens.attention_mask, labels=labels.view_as(tokens.input_ids)
        ).loss

    if stage1:  # stage 1 trains in full precision
        autocast, loss_fn = torch.autocast("cpu", enabled=False), align_loss
    elif setting == "naive":
        autocast, loss_fn = torch.autocast("cpu", enabled=False), naive_loss
    elif resolve_precision(params.runtime.precision) == "bf16-mixed":  # as the stage
        model.cast_frozen(torch.bfloat16)
        autocast, loss_fn = torch.autocast("cpu", dtype=torch.bfloat16), project_loss
    else:
        autocast, loss_fn = torch.autocast("cpu", enabled=False), project_loss

    def step(group) -> None:  # the collation is part of the step: prompts are built there
        micro_batches = batches(group, collate, micro)
        for batch in micro_batches:
            with autocast:
                loss = loss_fn(batch) / len(micro_batches)
            loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    step(groups[0])  # warm-up: allocations, kernels
    timed = [b for g in groups[1:] for b in batches(g, collate, micro)]
    # the tokens a sample feeds the LLM, and the positions its rows take (padding included)
    tokens = [int(b.answer_tokens.attention_mask.sum()) / b.size for b in timed if b.answer_tokens is not None]
    positions = [b.answer_tokens.input_ids.numel() / b.size for b in timed if b.answer_tokens is not None]
    graphs = [(b.graphs.num_graphs, int((b.graphs.sequence >= 0).sum())) for b in timed if b.graphs is not None]
    start = time.perf_counter()
    for group in groups[1:]:
        step(group)
    seconds = time.perf_counter() - start
    return {
        "setting": setting,
        "micro_batch": micro,
        "samples_per_s": BATCH * steps / seconds,
        "seconds_per_step": seconds / steps,
        "tokens_per_sample": sum(tokens) / len(tokens) if tokens else None,
        "positions_per_sample": sum(positions) / len(positions) if positions else None,
        "precision": "32-true" if stage1 or setting == "naive" else resolve_precision(params.runtime.precision),
        # graphs encoded per batch, and the key frames its questions read (what per-question encoding costs)
        "graphs_encoded_per_batch": sum(g for g, _ in graphs) / len(graphs) if graphs else None,
        "question_graphs_per_batch": sum(q for _, q in graphs) / len(graphs) if graphs else None,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "threads": torch.get_num_threads(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5, help="timed steps per setting (after one warm-up)")
    parser.add_argument("--full-text-steps", type=int, default=1, help="timed steps of the full-text setting")
    parser.add_argument("--shards")
    parser.add_argument("--embeddings")
    parser.add_argument("--settings", nargs="+", choices=SETTINGS, default=list(SETTINGS))
    parser.add_argument("--out", default="benchmarks/results/train.json")
    parser.add_argument("--worker", choices=SETTINGS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.shards, args.embeddings, args.steps)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("DYGENC_CACHE_DIR", str(Path(tmp) / "cache"))
        shards, embeddings = (args.shards, args.embeddings) if args.shards else prepare_sample(Path(tmp))
        results = {}
        for setting in args.settings:
            command = [
                sys.executable,
                __file__,
                "--worker",
                setting,
                "--shards",
                str(shards),
                "--embeddings",
                str(embeddings),
                "--steps",
                str(args.full_text_steps if setting == "full_text" else args.steps),
            ]
            out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
            results[setting] = json.loads(out.strip().splitlines()[-1])
    report = {
        **provenance(),
        "batch_size": BATCH,
        "results": results,
    }
    ratios = {
        "speedup_over_naive": ("dygenc", "naive"),
        "dygenc_over_full_text": ("dygenc", "full_text"),
        "episode_batches_stage2": ("dygenc", "dygenc_per_question"),
        "shared_prefix": ("dygenc", "dygenc_whole_rows"),
        "packed_rows": ("dygenc", "dygenc_padded_rows"),
        "episode_batches_stage1": ("align", "align_per_question"),
    }
    for name, (one, other) in ratios.items():
        if one in results and other in results:
            report[name] = results[one]["samples_per_s"] / results[other]["samples_per_s"]
    print(
        f"{'setting':<20} {'samples/s':>10} {'s/step':>8} {'tokens/positions':>17} {'graphs/batch':>13} {'peak MiB':>9}"
    )
    for r in results.values():
        tokens = f"{r['tokens_per_sample']:.1f}/{r['positions_per_sample']:.1f}" if r["tokens_per_sample"] else "-"
        graphs = (
            f"{r['graphs_encoded_per_batch']:.0f}/{r['question_graphs_per_batch']:.0f}"
            if r["graphs_encoded_per_batch"]
            else "-"
        )
        print(
            f"{r['setting']:<20} {r['samples_per_s']:>10.2f} {r['seconds_per_step']:>8.2f} "
            f"{tokens:>17} {graphs:>13} {r['peak_rss_mib']:>9.0f}"
        )
    for name in ratios:
        if name in report:
            print(f"{name.replace('_', ' ')}: {report[name]:.2f}x")
    from dygenc.io import write_json

    write_json(args.out, report)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
