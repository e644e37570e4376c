# The tiny preset with a one-step window (model.history=1), fine-tuned from the step-3,000 model
# (training/fruit-tiny-next, a 7-step window) on the expert + recovery mix (configs/fruit-tiny-recovery.yaml
# says how the data is made). Why one step: a 7-step window costs 7x the backbone and resampler work
# per window (37 against 289 windows/s in one forward+backward of 64 windows, 2 threads), and in
# closed loop the history is the policy's own motion, which the 7-step models continue (README,
# "the copycat finding"). The window keeps the newest position's step embedding.
# The DiT learns from 4 noise draws per target (dit.train_draws) and samples from zero noise
# (dit.sample_noise_scale: 0, also what the checkpoint serves with). docs/training-history.md, "The one-step window".
# Then: palm-train policy --config configs/fruit-tiny-h1.yaml
data: data/fruit-mixed
out: runs/fruit-tiny-h1
cache_dir: runs/cache
init_from: training/fruit-tiny-next
model:
  history: 1
  dit:
    train_draws: 4
    sample_noise_scale: 0.0
preset: tiny
stage: finetune
instruction_mode: subtask
steps: 3600
batch_size: 256
lr: 5.0e-4
weight_decay: 1.0e-4
warmup_steps: 100
grad_clip: 1.0
bf16: auto
cache_features: true
workers: 2
heads_every: 8
val_episodes: 40
val_every: 500
val_windows: 512
closed_loop_every: 1000
closed_loop_episodes: 3
save_every: 200
seed: 1
