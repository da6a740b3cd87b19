# Every knob of the pipeline. `dvc repro` re-runs exactly the stages whose params changed;
# `dvc exp run -S section.key=value` tries a variant without editing this file.

sample:                 # the embedded STAR-format sample written by `dygenc sample data`
  seed: 7
  train_questions: 2000
  val_questions: 400

prepare:
  dataset: star         # star | agqa | episodes
  splits: [train, val]
  max_graphs: 60        # questions with more unique graphs are dropped from the capped splits
  capped_splits: [train]
  lap_pe_k: 4           # Laplacian eigenvector PE per node (zero-padded for small graphs)
  episodes_per_shard: 1000
  seed: 0

embed:
  encoder: sentence-transformers/all-MiniLM-L6-v2   # packaged offline; any sentence-transformers / HF id or path
  batch_size: 256
  cache_dir: null       # (encoder, text) cache; default $DYGENC_CACHE_DIR or ~/.cache/dygenc
