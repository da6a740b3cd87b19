# The paper's architecture and recipe (DyGEnc, Sec. III and IV-C), as an overlay of params.yaml:
#   dygenc grid run profiles   (the grids read it; dvc exp run -S each key to run it by hand)
# No stage 1, question-agnostic Q-Former queries without frame offsets or a null key, no anchor
# time, no edge durations, mean pooling, an MLP projector, the encoder of the authors' code (3 layers of 384), one
# learning rate of 2e-5, one warm-up epoch and 5 epochs with early stopping after 2 epochs without
# improvement, whole epochs, answers as generated (no grounding) about the episode as it is (no
# translation).
model:
  graph_dim: 384
  anchor_time: false
  edge_durations: false
  projector: mlp
  gnn:
    layers: 3
    hidden_dim: 384
    pooling: mean
    question_prize: false
  qformer:
    question_aware: false
    frame_offsets: 0
    null_key: false
align:
  enabled: false
train:
  epochs: 5
  lr: 2.0e-5
  graph_lr: 2.0e-5
  projector_lr: null
  warmup_epochs: 1.0
  patience: 2
  limit_train_batches: 1.0
grounding:
  enabled: false
translation:
  objects: false
  actions: false
