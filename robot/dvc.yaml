# The robot's own recordings -> episodes -> shards. Off by default: `dvc repro` (and `dvc exp run`)
# at the project root run ../dvc.yaml only; this pipeline runs when named:
#   dvc repro robot/dvc.yaml
# Inputs: data/robot/*.mp4 (one episode each) and data/robot/questions.jsonl (qa lines with episode_id).
stages:
  robot_episodes:
    wdir: ..
    cmd: dygenc perceive data/robot/*.mp4 --questions data/robot/questions.jsonl --out artifacts/robot/episodes.jsonl
    deps:
      - data/robot
      - src/dygenc/perception
      - src/dygenc/commands/perceive.py
    params:
      - perceive
    outs:
      - artifacts/robot/episodes.jsonl
      - artifacts/robot/episodes.provenance.json:
          cache: false

  robot_prepare:
    wdir: ..
    cmd: dygenc prepare -S prepare.dataset=episodes -S 'prepare.splits={"val":"val"}' -S prepare.max_graphs=null --raw artifacts/robot/episodes.jsonl --out artifacts/robot/shards --metrics metrics/robot_prepare.json
    deps:
      - artifacts/robot/episodes.jsonl
      - src/dygenc/cli.py
      - src/dygenc/errors.py
      - src/dygenc/io.py
      - src/dygenc/params.py
      - src/dygenc/model/config.py
      - src/dygenc/stages/prepare.py
      - src/dygenc/data/readers.py
      - src/dygenc/data/star.py
      - src/dygenc/data/agqa.py
      - src/dygenc/data/episodes.py
      - src/dygenc/data/graphs.py
      - src/dygenc/data/shards.py
      - src/dygenc/data/embeddings.py
    params:
      - prepare.capped_splits
      - prepare.lap_pe_k
      - prepare.episodes_per_shard
      - prepare.seed
    outs:
      - artifacts/robot/shards
    metrics:
      - metrics/robot_prepare.json:
          cache: false
