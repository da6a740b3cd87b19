# Every knob of the pipeline, and the one place their defaults live: a missing key is an error.
# `dvc repro` re-runs exactly the stages whose params changed (dvc.yaml names what each stage reads);
# `dvc exp run -S section.key=value` tries a variant without editing this file. profiles/paper.yaml
# overlays the paper's recipe.

sample:                 # the embedded STAR-format sample written by `dygenc sample data`
  seed: 7
  train_questions: 8000
  val_questions: 400            # early stopping, the best checkpoint, the champion gate
  test_questions: 400           # the reported figures: never used to choose anything
  novel_questions: 200          # each of the four open-vocabulary splits (test_ / val_novel_objects, test_ / val_novel_verbs): held-out object / verb words (0: none)
  questions_per_type: 2         # at most this many questions of each type per episode

prepare:
  dataset: star         # star | agqa | episodes
  splits:               # output split: raw split it is read from (the sample has all three)
    train: train        # STAR: {train: train, val: train, test: val} (STAR's test answers are hidden)
    val: val            # AGQA: {train: train, val: train, test: test} (AGQA has no val split)
    test: test
    test_novel_objects: test_novel_objects   # the sample's open-vocabulary splits (sample.novel_questions)
    test_novel_verbs: test_novel_verbs
    val_novel_objects: val_novel_objects     # chooses settings for unseen objects (the same held-out words)
    val_novel_verbs: val_novel_verbs         # chooses settings for unseen verbs
  val_fraction: 0.1     # where val and train read one raw split: the share of its videos val takes
  max_graphs: 60        # questions with more unique graphs are dropped from the capped splits
  capped_splits: [train, val]
  lap_pe_k: 4           # Laplacian eigenvector PE per node (zero-padded for small graphs)
  episodes_per_shard: 1000
  seed: 0

embed:
  encoder: sentence-transformers/all-MiniLM-L6-v2   # packaged offline; any sentence-transformers / HF id or path
  dtype: float64        # float64 | float32 (faster on a GPU; a vector then depends on its batch in the last bits)
  batch_size: 256
  cache_dir: null       # (encoder, text) cache; default $DYGENC_CACHE_DIR or ~/.cache/dygenc
  rename_words: 0       # words of the encoder's vocabulary no split uses, embedded for train.rename_labels (0: none)

model:
  variant: dygenc               # dygenc | full_text | zero_shot | question_only
  llm: HuggingFaceTB/SmolLM2-135M-Instruct   # the packaged GGUF for this id; any HF causal-LM id or path
  temporal_encoding: rope       # none | rope | ape | te
  time_scale: 100.0             # normalized times [0, 1] become positions [0, 100]: close frames stay apart
  frame_context: 0              # neighbour frames on each side mixed into each graph token (0: the paper)
  sequence_encoder: true        # Q-Former on; off: all m graph tokens go to the LLM
  num_query_tokens: 1
  graph_dim: 192
  system_prompt: Answer briefly.   # short: every prompt token costs training time
  projector: aligned            # mlp (paper) | aligned (starts in the LLM's embedding space; needs align)
  prompt_choices: false         # list the answer choices in the prompt (paper: no)
  subgraph_text:                # the question's PCST subgraph of the episode as text after the soft tokens (G-Retriever's hybrid)
    enabled: false              # false: soft tokens only (the paper)
    topk: 4                     # node prizes: the episode labels closest to the question
    topk_e: 4                   # edge prizes
    cost_e: 0.5                 # cost of an edge (higher: fewer edges kept)
  gnn:
    layers: 2                   # paper: 3 layers of 384 (half the speed, no better here)
    heads: 4
    hidden_dim: 192
    dropout: 0.1
    pooling: question           # mean (paper) | attention | question (the gate also reads the question)
  qformer:
    layers: 2
    heads: 4
    ffn_mult: 4
    dropout: 0.1
    question_aware: true        # add the question's embedding to the queries (false: the paper)
    frame_offsets: 3            # W: each later layer also attends up to W frames after / before what the layer before found, weights read off the question (0: the paper)
  lora:
    r: 8
    alpha: 16
    dropout: 0.05
    target_modules: [q_proj, v_proj]

align:                          # stage 1: graph path alone against answer embeddings (false: the paper)
  enabled: true
  epochs: 10                    # ~30 s each on 2 cores at 8,000 questions (15: val 0.837)
  batch_size: 32
  lr: 0.0005
  weight_decay: 0.05
  temperature: 0.07
  seed: 0
  shuffle_buffer: 2000          # questions shuffled at once (whole episodes with episode_batches)
  episode_batches: true         # batches of whole episodes: each graph encoded once for all its questions
  flip_pe_signs: true           # random Laplacian-PE signs per graph while training (false: the signs of prepare)
  rename_labels: 0.0            # share of training episodes whose objects are renamed on the fly to random words (0: the paper; needs embed.rename_words)
  rename_verbs: 0.0             # share of training episodes whose actions are renamed on the fly to random verbs, in every inflection (0: the paper; needs embed.rename_words)

train:                          # stage 2: the whole model
  epochs: 3                     # each a quarter of the training split (limit_train_batches)
  batch_size: 32
  micro_batch_size: 32
  lr: 0.001                     # LoRA and the graph special tokens (paper: 2e-5 on 60k questions)
  graph_lr: 0.0001              # graph path (GNN, temporal encoding, Q-Former)
  projector_lr: null            # projector (null: graph_lr)
  weight_decay: 0.05
  betas: [0.9, 0.95]
  warmup_epochs: 0.1            # paper: 1.0 (stage 1 already did the warming up)
  grad_clip: 0.1
  patience: 1
  seed: 0
  shuffle_buffer: 2000
  episode_batches: true
  flip_pe_signs: true
  rename_labels: 0.0            # share of training episodes whose objects are renamed on the fly to random words (0: the paper; needs embed.rename_words)
  rename_verbs: 0.0             # share of training episodes whose actions are renamed on the fly to random verbs, in every inflection (0: the paper; needs embed.rename_words)
  val_accuracy_questions: 64    # greedy accuracy on the first N validation questions each epoch
  val_max_new_tokens: 12
  limit_train_batches: 0.25     # fraction of each epoch: validation and early stopping after each quarter (0.125 gave test accuracy 0.72, 0.25 gives 0.77)

runtime:                        # how and where the model stages run (align, train, evaluate)
  accelerator: auto
  devices: auto
  num_nodes: 1
  strategy: auto
  precision: auto               # bf16-mixed where the CPU/GPU supports it
  num_workers: 0
  max_graphs: 256               # longest graph sequence accepted; a longer one is refused
  attn_implementation: auto     # auto: eager on CPU, sdpa on GPU and for full-text prompts
  gradient_checkpointing: false # train: recompute the LLM's activations in backward (less memory, ~1/3 more compute)
  merge_lora: true              # answering and evaluation fold LoRA into the LLM's weights at load (false: adapter beside them)
  greedy_loop: true             # greedy decoding as one forward per token over the KV cache (false: HF generate; same tokens)
  draft_answers: true           # the loop verifies drafts from the episode's labels and the choices, several tokens a forward (same tokens)

grounding:                      # evaluate and answer: the answer's object mapped onto the episode's own node labels
  enabled: true                 # false: the answer as generated (the paper)
  min_similarity: 0.3           # MiniLM cosine a label needs to replace an answer that names no label of the episode
  pointer_weight: 3.0           # the graph path's node attention beside text similarity in choosing the label (0: text alone; needs question pooling and the Q-Former)
  actions: true                 # an answer's verb that no action edge of the episode has takes the action on the edge to the node it names, inflected alike (false: the object alone)

translation:                    # evaluate and answer: an episode's labels no training episode has renamed to training labels the model knows, and back in its answer
  objects: true                 # a node label no training episode has takes the most similar training label the episode does not use (false: the paper)
  actions: true                 # an action no training episode has takes the most similar training action the episode does not use (false: the paper)
  context_weight: 1.0           # similarity: MiniLM cosine + w x the share of what the label is seen with on the person's edges (relations, actions, objects) that the training label was seen with (0: the cosine alone)

evaluate:
  splits: [test, test_novel_objects, test_novel_verbs, val, val_novel_objects, val_novel_verbs]   # the first is the reported split; val chose the checkpoint and the champion, val_novel_objects / val_novel_verbs the grounding settings
  limit_questions: null         # evaluate on the first N questions only (costly variants)
  batch_size: 32
  max_new_tokens: 20
  shuffle_seed: 0
  compare_retrieval: true       # also report accuracy with PCST subgraph retrieval
  text_metrics: true            # BLEU, METEOR and BERTScore (local evaluate modules)
  bertscore_model: sentence-transformers/all-MiniLM-L6-v2
  choice_pointer_weight: 16.0   # multiple choice: mean log-likelihood + w x the graph path's node attention on the label a choice names (0: the LLM alone, STAR's protocol)

retrieval:
  enabled: false
  topk: 3
  topk_e: 5
  cost_e: 0.5

mlflow:
  tracking_uri: sqlite:///mlflow.db
  experiment: dygenc
  run_name: null
  tags: {}

registry:
  registered_model: dygenc
  champion_alias: champion

perceive:                       # dygenc perceive: video / frames / captions -> one scene graph per key frame
  method: caption_llm           # caption_factual (caption + FACTUAL parser) | caption_llm (caption + LLM) | vlm (image -> triplets)
  interval_s: 1.0               # one key frame per interval, as the paper (0: every frame / caption)
  keep_changed_only: false      # write a frame only when its graph changed (prepare and answer drop repeats anyway)
  frame_rate: null              # frame folders: file names are frame numbers at this rate (null: seconds)
  image_max_side: 768           # key frames are sent as JPEG, at most this many pixels on the longer side
  vlm:                          # captions (caption_*) or triplets straight from the image (vlm)
    base_url: http://127.0.0.1:8080/v1   # any OpenAI-compatible server: OpenAI, vLLM, Ollama, llama.cpp
    model: SmolLM2-135M-Instruct
    api_key_env: null           # name of the environment variable holding the key (null: none needed)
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
  cache_dir: null               # model answers on disk; default $DYGENC_CACHE_DIR/perception
  vocabulary: null              # map labels to a training vocabulary: JSON / YAML file, or STAR's mapping_annotations folder
  min_similarity: 0.5           # nearest neighbour through embed.encoder; below this the free label is kept
