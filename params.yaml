# Every knob of the pipeline, each described once, here: a missing or unknown key is an error.
# `dvc repro` re-runs exactly the stages whose params changed (dvc.yaml names what each stage reads);
# `dvc exp run -S section.key=value` tries a variant without editing this file; `--profile paper`
# overlays the paper's recipe (src/dygenc/profiles/paper.yaml).

sample:                 # the embedded STAR-format sample written by `dygenc sample data`
  seed: 7
  train_questions: 8000
  val_questions: 400            # early stopping, the best checkpoint, the champion gate, every tuning choice
  test_questions: 400           # the reported figures: never used to choose anything
  novel_questions: 200          # each open-vocabulary split (test_ / val_novel_objects, test_ / val_novel_verbs; test_novel_rooms twice: in STAR's forms and in AGQA's families over episodes; 0: none)
  questions_per_type: 2         # at most this many questions of each type per episode
  agqa_train_questions: 4000    # AGQA-format questions over the same world, in data/agqa (0: none)
  agqa_test_questions: 400
  agqa_questions_per_video: 8   # also the episode-format sample's
  episode_train_questions: 2000 # AGQA's question families over episodes in the robot's format, in data/episodes (0: none)
  episode_test_questions: 200
  episode_short_share: 0.4      # the share of episodes with 2-3 actions, one frame per graph state (a robot's key frames)
  episode_perceived_share: 0.3  # the share of episodes worded as perception words a scene (blue cup, in front of, put down)
  episode_sparse_share: 0.3     # the share of the training episodes written with the person's contacts and actions alone (a terse perception's scene), without their questions about relations
  # AGQA template -> a factor on its share of the train split's questions, in data/agqa and data/episodes
  # (the test splits keep AGQA's mix; a comment here, as `dvc exp run -S` rewrites an emptied map)
  train_template_boost: {}

prepare:
  dataset: star                 # star | agqa | episodes (the raw files' format)
  # output split: the raw split it is read from (a comment here, not beside the key: `dvc exp run -S`
  # rewrites an emptied map onto the key's line)
  splits:
    train: train                # STAR: {train: train, val: train, test: val} (STAR's test answers are hidden)
    val: val                    # AGQA: {train: train, val: train, test: test} (AGQA has no val split)
    test: test
    test_novel_objects: test_novel_objects
    test_novel_verbs: test_novel_verbs
    val_novel_objects: val_novel_objects
    val_novel_verbs: val_novel_verbs
    test_novel_rooms: test_novel_rooms
  # further datasets in folders under --raw, prepared into the same splits
  also:
    agqa:
      dataset: agqa
      splits: {train: train, val: train, test_agqa: test, test_novel_phrasing: novel_phrasing}
    episodes:
      dataset: episodes
      splits: {train: train, val: train, test_episodes: test, test_novel_rooms: test_novel_rooms}
  val_fraction: 0.1             # where val and train read one raw split: the share of its videos val takes
  max_graphs: 60                # questions with more unique graphs are dropped from the capped splits (the paper's cap)
  capped_splits: [train, val]
  lap_pe_k: 4                   # Laplacian eigenvector PE width per node (zero-padded for small graphs)
  episodes_per_shard: 1000
  seed: 0

embed:
  encoder: sentence-transformers/all-MiniLM-L6-v2   # packaged offline; any sentence-transformers / HF id or path
  dtype: float64                # float64 | float32 (faster on a GPU; a vector then depends on its batch in the last bits)
  batch_size: 256
  cache_dir: null               # (encoder, text) cache; null: $DYGENC_CACHE_DIR or ~/.cache/dygenc
  rename_words: 0               # words of the encoder's vocabulary the training split never uses, for align / train.rename_objects and rename_actions (0: none)

model:
  variant: dygenc               # dygenc | full_text | zero_shot | question_only
  llm: HuggingFaceTB/SmolLM2-135M-Instruct   # the packaged GGUF for this id; any HF causal-LM id or path
  temporal_encoding: rope       # none | rope | ape | te
  time_scale: 100.0             # normalized times [0, 1] become positions [0, time_scale]
  anchor_time: true             # each frame's token also says where the event after the question's "before / after / while ..." lies (false: the paper)
  edge_durations: false         # each edge also carries how long its action and its pair last in the question's frames, the anchor time how long the anchor lasts (false: the paper)
  sequence_encoder: true        # the Q-Former; false: every graph token goes to the LLM
  num_query_tokens: 1           # k, the Q-Former's queries: soft tokens per question
  graph_dim: 192
  system_prompt: Answer briefly.
  projector: aligned            # mlp (the paper) | aligned (starts in the LLM's embedding space; needs align)
  gnn:
    layers: 2
    heads: 4
    hidden_dim: 192
    dropout: 0.1
    pooling: question           # mean (the paper) | attention (a learned gate over a graph's nodes) | question (the gate reads the question too)
    question_prize: true        # each node's text cosine to the question (G-Retriever's prize) steers question pooling and rides in the frame's token (false: the paper)
  qformer:
    layers: 2
    heads: 4
    ffn_mult: 4
    dropout: 0.1
    question_aware: true        # the question's embedding added to the queries (false: the paper)
    frame_offsets: 3            # W: later layers also attend up to W frames after / before what the layer before found (0: the paper)
    null_key: true              # a learned key / value beside the frames: a query that finds nothing attends to it (false: the paper)
  lora:
    r: 8
    alpha: 16
    dropout: 0.05
    target_modules: [q_proj, v_proj]

align:                          # stage 1: the graph path alone, against the answers' text embeddings
  enabled: true                 # false: stage 2 starts from fresh graph modules (the paper)
  epochs: 10
  batch_size: 32
  lr: 0.0005
  weight_decay: 0.05
  temperature: 0.07             # InfoNCE temperature
  seed: 0
  shuffle_buffer: 2000          # questions (whole episodes with episode_batches) shuffled at once
  episode_batches: true         # batches of whole episodes: each graph encoded once for all its questions (false: questions one by one)
  flip_pe_signs: true           # random Laplacian-PE signs per graph while training (false: the signs prepare stored)
  closed_answers: 8             # the training split's N most frequent binary answers join every batch's candidates, so a yes / no or before / after question always meets its alternative (0: the batch's answers alone)
  rename_objects: 0.0           # the share of training episodes whose objects are renamed on the fly to random words of embed.rename_words (0: none, the paper)
  rename_actions: 0.0           # the share whose actions are renamed to random verbs among those words, in every inflection (0: none, the paper)

train:                          # stage 2: the whole model
  epochs: 4                     # each limit_train_batches of the training split, validated after it
  batch_size: 32
  micro_batch_size: 32          # batch_size by gradient accumulation when smaller
  lr: 0.001                     # LoRA and the graph special tokens
  graph_lr: 0.0001              # the graph path (GNN, temporal encoding, Q-Former)
  projector_lr: null            # the projector (null: graph_lr)
  weight_decay: 0.05
  betas: [0.9, 0.95]
  warmup_epochs: 0.1            # linear warm-up, then half-cycle cosine decay
  grad_clip: 0.1
  patience: 1                   # early stopping on the validation loss
  seed: 0
  shuffle_buffer: 2000
  episode_batches: true
  flip_pe_signs: true
  rename_objects: 0.0
  rename_actions: 0.0
  val_accuracy_questions: 64    # greedy accuracy on the first N validation questions at each validation
  val_max_new_tokens: 12
  limit_train_batches: 0.3      # the share of the training split an epoch takes

runtime:                        # how and where the model stages run (align, train, evaluate, answering)
  accelerator: auto
  devices: auto
  num_nodes: 1
  strategy: auto                # any Lightning strategy: ddp, fsdp, deepspeed_stage_2, ...
  precision: auto               # auto: bf16-mixed where the CPU / GPU supports it
  num_workers: 0                # DataLoader workers
  max_graphs: 256               # the longest graph sequence accepted; a longer one is refused, naming it
  attn_implementation: auto     # auto: eager on a CPU, sdpa on a GPU and for graphs as text
  gradient_checkpointing: false # train: the LLM recomputes its activations in backward (less memory, more compute)
  deterministic: warn           # align, train: PyTorch's deterministic kernels, so a run repeats bit for bit (warn: a warning where an op has none; true: an error there; false: the fastest kernels)

grounding:                      # answering: the answer mapped onto its episode's own graph
  enabled: true                 # an answer naming no label of its episode takes the nearest one (false: as generated, the paper)
  min_similarity: 0.3           # text cosine a label needs to replace an answer's object
  pointer_weight: 3.0           # the graph path's node attention beside text similarity in choosing that label (0: text alone)
  actions: true                 # an answer's verb that no action of the episode has takes the action on its node's edge (false: the object alone)
  absent_labels: true           # an answer naming a training label that neither its episode nor its question has takes an episode label however unlike (false: only above min_similarity)
  copy_weight: 0.0              # decoding: each next token's probability mixed with a copy of the episode's labels, weighted by the graph path's node attention, with this weight (0: the LLM's alone)

translation:                    # answering: labels no training episode has renamed to training labels, and back in the answer
  inflected_actions: true       # an edge written as an inflected verb (opening, picks up) read as that action in its base form, unless a training relation (false: as written, a relation)
  objects: true                 # unseen node labels (false: the paper)
  actions: true                 # unseen actions (false: the paper)
  context_weight: 1.0           # a pair's score: text cosine + w x the share of the label's edge context the training label shares (0: cosine alone)
  choices: true                 # a choice naming an object or verb its episode lacks is renamed to a free training label too (false: the episode's labels alone)

evaluate:
  splits: [test, test_agqa, test_episodes, test_novel_phrasing, test_novel_rooms, test_novel_objects, test_novel_verbs, val, val_novel_objects, val_novel_verbs]   # the first is reported; the val splits chose settings
  limit_questions: null         # the first N questions of each split only (costly variants)
  batch_size: 32
  max_new_tokens: 20
  shuffle_seed: 0               # the shuffled-graph counterfactual's pairing
  compare_retrieval: true       # also report accuracy with PCST subgraph retrieval on the reported split
  text_metrics: true            # BLEU, METEOR and BERTScore on the reported split
  bertscore_model: sentence-transformers/all-MiniLM-L6-v2
  choice_pointer_weight: 16.0   # multiple choice: mean log-likelihood + w x the graph path's attention on the label a choice names (0: STAR's protocol)

retrieval:                      # G-Retriever's PCST subgraph of each graph for the question
  enabled: false                # answer with the retrieved subgraphs (false: the whole graphs)
  topk: 3                       # node prizes: the labels closest to the question
  topk_e: 5                     # edge prizes
  cost_e: 0.5                   # cost of an edge (higher: fewer edges kept)

mlflow:
  tracking_uri: sqlite:///mlflow.db
  experiment: dygenc
  run_name: null                # null: {stage}-{variant}
  tags: {}                      # extra run tags (the ablation grids set ablation / variant)

registry:
  registered_model: dygenc
  champion_alias: champion      # moves to a new version only when it beats the champion on the same val questions

perceive:                       # dygenc perceive: video / frames / captions -> one scene graph per key frame
  method: caption_llm           # caption_factual (caption + FACTUAL parser) | caption_llm (caption + LLM) | vlm (image -> triplets)
  interval_s: 1.0               # one key frame per interval (0: every frame / caption)
  keep_changed_only: false      # write a frame only when its graph changed (prepare and answer drop repeats anyway)
  frame_rate: null              # frame folders: file names are frame numbers at this rate (null: seconds)
  image_max_side: 768           # key frames are sent as JPEG, at most this many pixels on the longer side
  vlm:                          # captions (caption_*) or triplets straight from the image (vlm)
    base_url: http://127.0.0.1:8080/v1   # any OpenAI-compatible server: OpenAI, vLLM, Ollama, llama.cpp
    model: SmolLM2-135M-Instruct
    api_key_env: null           # the name of the environment variable holding the key (null: none needed)
  llm:                          # triplets from captions (caption_llm)
    base_url: http://127.0.0.1:8080/v1
    model: SmolLM2-135M-Instruct
    api_key_env: null
  factual_model: lizhuang144/flan-t5-base-VG-factual-sg   # caption_factual: seq2seq model id or local path
  structured_output: auto       # auto (json_schema, else json_object + schema, else text) | json_schema | json_object | text
  temperature: 0.0
  max_tokens: 512
  max_triplets: 20              # per frame
  concurrency: 4                # requests in flight at once
  timeout_s: 60.0               # per request
  retries: 3                    # further attempts after timeouts, connection errors, 408 / 429 / 5xx
  backoff_s: 1.0                # first wait between attempts, doubled each time (Retry-After wins)
  cache_dir: null               # model answers on disk; null: $DYGENC_CACHE_DIR/perception
  vocabulary: null              # map labels to a training vocabulary: a JSON / YAML file, or STAR's mapping_annotations folder
  min_similarity: 0.5           # nearest neighbour through embed.encoder; below this the free label is kept
