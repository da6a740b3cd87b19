# The paper's models on one GPU (DyGEnc Sec. IV-C: Llama 3.2-3B; the authors trained on one A100 80 GB),
# as an overlay of params.yaml, alone or after profiles/paper.yaml (the paper's recipe):
#   dygenc --profile paper --profile paper-gpu train ...
# Both models come from the Hugging Face hub: download them before the first run (Llama 3.2 is gated:
# accept its licence first), or point model.llm / embed.encoder at local copies. README section "The
# paper's models on a GPU" gives the memory and the expected time per epoch.
model:
  llm: meta-llama/Llama-3.2-3B-Instruct   # 28 layers of 3072, LoRA on q_proj / v_proj as the paper
embed:
  encoder: answerdotai/ModernBERT-base    # 768 wide, mean pooling over its tokens
  dtype: float32                          # a GPU computes float64 slowly; vectors then depend on their batch in the last bits
  batch_size: 512
runtime:
  accelerator: gpu
  devices: 1
  precision: bf16-mixed                   # frozen LLM weights stored in bf16 (6.4 GB), trained ones in float32
  attn_implementation: sdpa               # PyTorch SDPA: FlashAttention kernels on Ampere and later (flash_attention_2 needs flash-attn)
  gradient_checkpointing: false           # true for the full-text baseline (~1,000-token prompts) or a card under 24 GB
  num_workers: 4
train:
  batch_size: 32                          # the paper's
  micro_batch_size: 32                    # ~2,100 tokens: ~6 GB of activations, ~13 GB in all (README); 16 if a 24 GB card runs out
evaluate:
  batch_size: 64
