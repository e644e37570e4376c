# The recipe of the shipped checkpoint palm/assets/checkpoints/fruit-tiny (v1), as run at commit c5536d4; the
# code has moved on (history stride, per-step instructions, conditioned resampler): configs/fruit-tiny.yaml is the new recipe.
data: data/fruit200
out: runs/fruit-tiny
preset: tiny
stage: finetune
instruction_mode: subtask
steps: 1200
batch_size: 32
lr: 1.0e-3
weight_decay: 1.0e-4
warmup_steps: 100
grad_clip: 1.0
bf16: auto
cache_features: true
workers: 1
save_every: 200
seed: 0
mae:
  steps: 800
  batch_size: 64
  lr: 1.5e-3
  max_frames: 20000
