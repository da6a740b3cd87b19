# One stage per `dygenc` subcommand. Each lists exactly the params keys its code reads and the source
# files it imports (tests/test_stage_deps.py runs every stage and checks both ways), so that
# `dvc repro` re-runs a stage exactly when something it reads changed.
stages:
  prepare:
    cmd: dygenc prepare --raw data --out artifacts/shards --metrics metrics/prepare.json
    deps:
      - data
      - src/dygenc/cli.py
      - src/dygenc/data/agqa.py
      - src/dygenc/data/clauses.py
      - src/dygenc/data/embeddings.py   # Laplacian PE
      - src/dygenc/data/episodes.py
      - src/dygenc/data/graphs.py
      - src/dygenc/data/readers.py
      - src/dygenc/data/shards.py
      - src/dygenc/data/star.py
      - src/dygenc/errors.py
      - src/dygenc/io.py
      - src/dygenc/model/config.py
      - src/dygenc/params.py
      - src/dygenc/stages/prepare.py
    params:
      - prepare
    outs:
      - artifacts/shards
      - metrics/prepare.json:
          cache: false

  embed:
    cmd: dygenc embed --shards artifacts/shards --out artifacts/embeddings --metrics metrics/embed.json
    deps:
      - artifacts/shards
      - src/dygenc/cli.py
      - src/dygenc/data/clauses.py
      - src/dygenc/data/embeddings.py
      - src/dygenc/data/graphs.py
      - src/dygenc/data/renaming.py
      - src/dygenc/data/shards.py
      - src/dygenc/errors.py
      - src/dygenc/io.py
      - src/dygenc/model/config.py
      - src/dygenc/params.py
      - src/dygenc/stages/embed.py
    params:
      - embed
    outs:
      - artifacts/embeddings
      - metrics/embed.json:
          cache: false

  align:
    cmd: dygenc align --shards artifacts/shards --embeddings artifacts/embeddings --out artifacts/align --metrics metrics/align.json
    deps:
      - artifacts/shards
      - artifacts/embeddings
      - src/dygenc/cli.py
      - src/dygenc/data/batch.py
      - src/dygenc/data/clauses.py
      - src/dygenc/data/datamodule.py
      - src/dygenc/data/embeddings.py
      - src/dygenc/data/graphs.py
      - src/dygenc/data/prompts.py
      - src/dygenc/data/renaming.py
      - src/dygenc/data/shards.py
      - src/dygenc/errors.py
      - src/dygenc/fitting.py
      - src/dygenc/io.py
      - src/dygenc/model/checkpoint.py
      - src/dygenc/model/config.py
      - src/dygenc/model/dygenc.py
      - src/dygenc/model/graph_encoder.py
      - src/dygenc/model/llm.py
      - src/dygenc/model/projector.py
      - src/dygenc/model/qformer.py
      - src/dygenc/model/temporal.py
      - src/dygenc/params.py
      - src/dygenc/precision.py
      - src/dygenc/stages/align.py
      - src/dygenc/tracking.py
      - src/dygenc/training.py
    params:
      - align
      - model.variant
      - model.temporal_encoding
      - model.time_scale
      - model.anchor_time
      - model.edge_durations
      - model.sequence_encoder
      - model.num_query_tokens
      - model.graph_dim
      - model.gnn
      - model.qformer
      - runtime.accelerator
      - runtime.devices
      - runtime.num_nodes
      - runtime.strategy
      - runtime.num_workers
      - runtime.max_graphs
      - runtime.deterministic
      # not mlflow.tracking_uri / experiment: where its run is logged changes nothing it computes, and a
      # grid variant that logs to the store by its absolute path reuses stage 1 from DVC's run cache
    outs:
      - artifacts/align
      - metrics/align.json:
          cache: false

  train:
    cmd: dygenc train --shards artifacts/shards --embeddings artifacts/embeddings --align artifacts/align --out artifacts/model --metrics metrics/train.json
    deps:
      - artifacts/shards
      - artifacts/embeddings
      - artifacts/align
      - src/dygenc/cli.py
      - src/dygenc/data/batch.py
      - src/dygenc/data/clauses.py
      - src/dygenc/data/datamodule.py
      - src/dygenc/data/embeddings.py
      - src/dygenc/data/graphs.py
      - src/dygenc/data/prompts.py
      - src/dygenc/data/renaming.py
      - src/dygenc/data/shards.py
      - src/dygenc/errors.py
      - src/dygenc/fitting.py
      - src/dygenc/io.py
      - src/dygenc/model/checkpoint.py
      - src/dygenc/model/config.py
      - src/dygenc/model/dygenc.py
      - src/dygenc/model/graph_encoder.py
      - src/dygenc/model/llm.py
      - src/dygenc/model/projector.py
      - src/dygenc/model/qformer.py
      - src/dygenc/model/temporal.py
      - src/dygenc/params.py
      - src/dygenc/precision.py
      - src/dygenc/stages/train.py
      - src/dygenc/tracking.py
      - src/dygenc/training.py
    params:
      - model
      - train
      - runtime
      - mlflow   # a tagged run (an ablation variant) is a new run, even with unchanged params
    outs:
      - artifacts/model
      - metrics/train.json:
          cache: false

  evaluate:
    cmd: dygenc evaluate --model artifacts/model --shards artifacts/shards --embeddings artifacts/embeddings --out artifacts/eval --metrics metrics/eval.json --summary metrics/summary.json --plots plots
    deps:
      - artifacts/model
      - artifacts/shards
      - artifacts/embeddings
      - src/dygenc/answering.py
      - src/dygenc/cli.py
      - src/dygenc/data/batch.py
      - src/dygenc/data/clauses.py
      - src/dygenc/data/embeddings.py
      - src/dygenc/data/episodes.py
      - src/dygenc/data/graphs.py
      - src/dygenc/data/prompts.py
      - src/dygenc/data/renaming.py
      - src/dygenc/data/shards.py
      - src/dygenc/errors.py
      - src/dygenc/evaluation/metrics.py
      - src/dygenc/evaluation/passes.py
      - src/dygenc/evaluation/report.py
      - src/dygenc/grounding.py
      - src/dygenc/io.py
      - src/dygenc/model/checkpoint.py
      - src/dygenc/model/config.py
      - src/dygenc/model/dygenc.py
      - src/dygenc/model/graph_encoder.py
      - src/dygenc/model/llm.py
      - src/dygenc/model/projector.py
      - src/dygenc/model/qformer.py
      - src/dygenc/model/temporal.py
      - src/dygenc/params.py
      - src/dygenc/precision.py
      - src/dygenc/retrieval.py
      - src/dygenc/stages/evaluate.py
      - src/dygenc/tracking.py
      - src/dygenc/translation.py
      - src/dygenc/evaluation/metrics   # BLEU / METEOR / BERTScore, loaded as local evaluate modules
    params:
      - evaluate
      - retrieval
      - grounding
      - translation
      - runtime.precision
      - runtime.attn_implementation
      - runtime.max_graphs
      - mlflow.tracking_uri
    outs:
      - artifacts/eval
      - metrics/eval.json:   # every figure; `dvc metrics show metrics/eval.json` or the file itself
          cache: false
    metrics:
      - metrics/summary.json:   # the short table of `dvc metrics show`
          cache: false
    plots:
      - plots/accuracy_by_type.json:
          cache: false
          x: type
          y: accuracy
          template: bar_horizontal
      - plots/train_loss.csv:
          cache: false
          x: step
          y: loss
      - plots/val_loss.csv:
          cache: false
          x: step
          y: loss
      - plots/val_accuracy.csv:
          cache: false
          x: step
          y: accuracy_subset

  register:
    cmd: dygenc register --model artifacts/model --eval-metrics metrics/eval.json --out metrics/register.json
    deps:
      - artifacts/model
      - metrics/eval.json
      - src/dygenc/answering.py
      - src/dygenc/cli.py
      - src/dygenc/data/batch.py
      - src/dygenc/data/clauses.py
      - src/dygenc/data/embeddings.py
      - src/dygenc/data/episodes.py
      - src/dygenc/data/graphs.py
      - src/dygenc/data/prompts.py
      - src/dygenc/data/renaming.py
      - src/dygenc/data/shards.py
      - src/dygenc/errors.py
      - src/dygenc/grounding.py
      - src/dygenc/io.py
      - src/dygenc/model/checkpoint.py
      - src/dygenc/model/config.py
      - src/dygenc/model/dygenc.py
      - src/dygenc/model/graph_encoder.py
      - src/dygenc/model/llm.py
      - src/dygenc/model/projector.py
      - src/dygenc/model/qformer.py
      - src/dygenc/model/temporal.py
      - src/dygenc/params.py
      - src/dygenc/precision.py
      - src/dygenc/registry.py
      - src/dygenc/retrieval.py
      - src/dygenc/stages/register.py
      - src/dygenc/tracking.py
      - src/dygenc/translation.py
    params:
      - registry
      - retrieval
      - grounding
      - translation
      - evaluate.max_new_tokens
      - runtime.precision
      - runtime.attn_implementation
      - runtime.max_graphs
      - mlflow.tracking_uri
    outs:
      - metrics/register.json:
          cache: false
