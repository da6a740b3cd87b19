# The robot's own recordings -> episodes -> shards: a DVC project of its own inside this one
# (`dvc init --subdir`), so that the main pipeline's `dvc repro` and `dvc status` never see it.
# From the project root: .venv/bin/dvc --cd robot repro
# Inputs: ../data/robot/*.mp4 (one episode each) and ../data/robot/questions.jsonl (qa lines with
# episode_id); outputs here, in robot/.
stages:
  robot_episodes:
    cmd: dygenc --params ../params.yaml perceive ../data/robot/*.mp4 --questions ../data/robot/questions.jsonl --out episodes.jsonl
    deps:
      - ../data/robot
      - ../src/dygenc/perception
      - ../src/dygenc/commands/perceive.py
    params:
      - ../params.yaml:
          - perceive
    outs:
      - episodes.jsonl
      - episodes.provenance.json:
          cache: false

  robot_prepare:
    cmd: dygenc --params ../params.yaml prepare -S prepare.dataset=episodes -S 'prepare.splits={"val":"val"}' -S 'prepare.also={}' -S prepare.max_graphs=null --raw episodes.jsonl --out shards --metrics prepare.json
    deps:
      - episodes.jsonl
      - ../src/dygenc/cli.py
      - ../src/dygenc/errors.py
      - ../src/dygenc/io.py
      - ../src/dygenc/params.py
      - ../src/dygenc/model/config.py
      - ../src/dygenc/stages/prepare.py
      - ../src/dygenc/data/readers.py
      - ../src/dygenc/data/star.py
      - ../src/dygenc/data/agqa.py
      - ../src/dygenc/data/episodes.py
      - ../src/dygenc/data/graphs.py
      - ../src/dygenc/data/shards.py
      - ../src/dygenc/data/embeddings.py
    params:
      - ../params.yaml:
          - prepare.capped_splits
          - prepare.lap_pe_k
          - prepare.episodes_per_shard
          - prepare.seed
    outs:
      - shards
    metrics:
      - prepare.json:
          cache: false
