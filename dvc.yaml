stages:
  prepare:
    cmd: dygenc prepare --raw data --out artifacts/shards --metrics metrics/prepare.json
    deps:
      - data
      - src/dygenc/data
    params:
      - prepare
    outs:
      - artifacts/shards
    metrics:
      - metrics/prepare.json:
          cache: false

  embed:
    cmd: dygenc embed --shards artifacts/shards --out artifacts/embeddings --metrics metrics/embed.json
    deps:
      - artifacts/shards
      - src/dygenc/data/embeddings.py
      - src/dygenc/data/pipeline.py
    params:
      - embed.encoder
    outs:
      - artifacts/embeddings
    metrics:
      - metrics/embed.json:
          cache: false
