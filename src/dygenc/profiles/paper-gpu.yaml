# The paper's models on one GPU (DyGEnc Sec. IV-C: Llama 3.2-3B and ModernBERT), as an overlay of
# params.yaml, alone or after profiles/paper.yaml (the paper's recipe):
#   dygenc --profile paper --profile paper-gpu train ...
# Both models come from the Hugging Face hub: download them before the first run (Llama 3.2 is gated:
# accept its licence first), or point model.llm / embed.encoder at local copies. docs/gpu.md gives the
# memory and time this takes.
model:
  llm: meta-llama/Llama-3.2-3B-Instruct   # LoRA on q_proj / v_proj, as the paper
embed:
  encoder: answerdotai/ModernBERT-base    # mean pooling over its tokens
  dtype: float32                          # a GPU computes float64 slowly
  batch_size: 512
runtime:
  accelerator: gpu
  devices: 1
  precision: bf16-mixed                   # frozen LLM weights stored in bf16, trained ones in float32
  attn_implementation: sdpa               # FlashAttention kernels on Ampere and later (flash_attention_2 needs flash-attn)
  gradient_checkpointing: false           # true for the full-text baseline or a card with little memory
  num_workers: 4
  deterministic: false                    # CUDA's scatter-add, which the graph layers use, has no deterministic kernel
train:
  batch_size: 32                          # the paper's
  micro_batch_size: 32                    # 16 where a card runs out of memory
evaluate:
  batch_size: 64
